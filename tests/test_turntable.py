"""Turntable experiments: orbit geometry, a small end-to-end run, cancellation and failures."""
import csv
import math
import os
import threading

import numpy as np
import pytest

from qnet_addon import turntable as tt
from qnet_addon.io.camera import CameraSpec
from qnet_addon.errors import QNetError
from qnet_addon.metrics import SLACKS, summary
from qnet_addon.render import render_dda
from qnet_addon.io.volume import Volume

from tests.images import read_exr, read_rgb

CENTRE = np.array([0.5, -1.0, 2.0])
E = {"X": np.array([1.0, 0, 0]), "Y": np.array([0, 1.0, 0]), "Z": np.array([0, 0, 1.0])}


def base_camera(w=25, h=19, **kw):
    return CameraSpec(resolution_x=w, resolution_y=h, **kw)


def project(cam, p):
    """Camera-space coordinates of world point p."""
    return (np.linalg.inv(cam.matrix_world) @ np.append(p, 1.0))[:3]


# --------------------------------------------------------------------------
# geometry
# --------------------------------------------------------------------------

@pytest.mark.parametrize("axis", tt.AXES)
def test_every_view_looks_at_the_centre_from_the_distance(axis):
    base = base_camera(lens=35.0, clip_end=500.0)
    views = tt.orbit_cameras(base, CENTRE, 7.25, axis)
    assert len(views) == 144                                   # 360 / 2.5
    angles = [a for a, _ in views]
    assert angles[0] == 0.0 and angles[-1] == 357.5 and 360.0 not in angles
    assert np.allclose(np.diff(angles), 2.5)
    for ang, cam in views:
        m = cam.matrix_world
        pos = m[:3, 3]
        assert abs(np.linalg.norm(pos - CENTRE) - 7.25) < 1e-12
        rot = m[:3, :3]
        assert np.allclose(rot.T @ rot, np.eye(3), atol=1e-12) and abs(np.linalg.det(rot) - 1) < 1e-12
        # the centre is straight ahead (camera -Z) at the distance: the image centre
        assert np.allclose(project(cam, CENTRE), [0.0, 0.0, -7.25], atol=1e-9)
        # and the middle pixel's ray (odd resolution) passes through it
        o, d, _, _ = cam.rays()
        assert np.allclose(o[9, 12] + 7.25 * d[9, 12], CENTRE, atol=1e-9)
        # same intrinsics as the base
        a, b = cam.to_dict(), base.to_dict()
        a.pop("matrix_world"), b.pop("matrix_world")
        assert a == b
        # image up never flips: the rotation axis (world Z for ZSIN) is up, not down
        up = E["Z"] if axis == "ZSIN" else E[axis]
        assert rot[:, 1] @ up > 0.7 - 1e-12
        if axis != "ZSIN":
            assert np.allclose(rot[:, 1], up, atol=1e-12)


@pytest.mark.parametrize("axis, start, quarter", [
    ("X", "Z", "Y"),    # positive ZY plane: from +Z anti-clockwise towards +Y
    ("Y", "Z", "X"),    # positive ZX plane
    ("Z", "Y", "X"),    # positive YX plane
    ("ZSIN", "Y", None),
])
def test_start_planes_and_direction(axis, start, quarter):
    views = dict(tt.orbit_cameras(base_camera(), CENTRE, 2.0, axis, step_deg=90))
    assert sorted(views) == [0.0, 90.0, 180.0, 270.0]
    off0 = views[0.0].matrix_world[:3, 3] - CENTRE
    assert np.allclose(off0, 2.0 * E[start], atol=1e-12)
    assert np.allclose(views[180.0].matrix_world[:3, 3] - CENTRE, -2.0 * E[start], atol=1e-12)
    if quarter:
        assert np.allclose(views[90.0].matrix_world[:3, 3] - CENTRE, 2.0 * E[quarter], atol=1e-12)
        # every orbit stays in its plane
        for _, cam in tt.orbit_cameras(base_camera(), CENTRE, 2.0, axis, step_deg=7.5):
            assert abs((cam.matrix_world[:3, 3] - CENTRE) @ E[axis]) < 1e-12


def test_zsin_elevation_is_a_sinusoid_within_45_degrees():
    views = tt.orbit_cameras(base_camera(), CENTRE, 3.0, "ZSIN", step_deg=2.5)
    el, az = [], []
    for ang, cam in views:
        off = cam.matrix_world[:3, 3] - CENTRE
        el.append(math.degrees(math.asin(off[2] / 3.0)))
        az.append(math.degrees(math.atan2(off[0], off[1])) % 360.0)   # from +Y towards +X
        assert np.allclose(project(cam, CENTRE), [0, 0, -3.0], atol=1e-9)
        # the horizon stays level: camera X has no world-Z component
        assert abs(cam.matrix_world[2, 0]) < 1e-12
    ang = np.array([a for a, _ in views])
    assert np.allclose(el, 45.0 * np.sin(np.radians(ang)), atol=1e-9)
    assert max(el) == pytest.approx(45.0) and min(el) == pytest.approx(-45.0)
    assert el[ang.tolist().index(90.0)] == pytest.approx(45.0)
    assert el[ang.tolist().index(270.0)] == pytest.approx(-45.0)
    assert np.allclose(az, ang, atol=1e-9)                              # azimuth is the angle


def test_angles():
    assert len(tt.orbit_angles()) == 144
    assert tt.orbit_angles(90) == [0.0, 90.0, 180.0, 270.0]
    assert tt.orbit_angles(90, 0, 90) == [0.0, 90.0]                    # a partial arc keeps its end
    assert len(tt.orbit_angles(2.5, 0, 720)) == 144                    # no angle twice
    assert tt.orbit_angles(30, -90, 90) == [-90.0, -60.0, -30.0, 0.0, 30.0, 60.0, 90.0]
    a = tt.orbit_angles(0.1)
    assert len(a) == 3600 and a[-1] == 359.9


@pytest.mark.parametrize("kw, match", [
    (dict(axis="W"), "axis"),
    (dict(distance=0.0), "distance"),
    (dict(distance=float("nan")), "distance"),
    (dict(step_deg=0), "step_deg"),
    (dict(step_deg=-2.5), "step_deg"),
    (dict(start_deg=10, stop_deg=5), "before it starts"),
    (dict(centre=(0, 1)), "centre"),
    (dict(step_deg=1e-6), "larger step"),
])
def test_bad_orbits_are_one_sentence(kw, match):
    args = dict(base=base_camera(), centre=CENTRE, distance=4.0, axis="Z")
    args.update(kw)
    with pytest.raises(QNetError, match=match) as e:
        tt.orbit_cameras(**args)
    msg = str(e.value)
    assert "\n" not in msg and msg.endswith(".") and msg[0].isupper()


def test_axis_is_case_insensitive_and_view_stems():
    assert len(tt.orbit_cameras(base_camera(), CENTRE, 4.0, "zsin", step_deg=90)) == 4
    assert tt.view_stem(12.5) == "view_012.5deg"
    assert tt.view_stem(0) == "view_000.0deg"
    assert tt.view_stem(357.5) == "view_357.5deg"
    assert tt.view_stem(7.25, 2) == "view_007.25deg"
    assert tt.view_stem(-30) == "view_-030.0deg"


# --------------------------------------------------------------------------
# a small run on a synthetic volume
# --------------------------------------------------------------------------

def blob(scale=1.0, noise=0.0):
    n = 12
    i = np.arange(n) - (n - 1) / 2
    x, y, z = np.meshgrid(i, i, i, indexing="ij")
    d = np.exp(-(x * x + 0.7 * y * y + 1.3 * z * z) / 8.0) * 3.0 * scale
    if noise:
        d = d * (1.0 + noise * np.random.default_rng(1).standard_normal(d.shape))
    h = 1.0 / 6.0                                  # 12 voxels -> 2 world units
    m = np.diag([h, h, h, 1.0])
    m[:3, 3] = CENTRE - (n - 1) / 2 * h
    return Volume(d.astype(np.float32), m)


REF = blob()
APPROX = blob(1.05, 0.05)


def render_view(camera):
    tau, info = render_dda(REF, camera, backend="numpy")
    tau_q, info_q = render_dda(APPROX, camera, backend="numpy")
    return {"dda": tau, "qnet": tau_q, "dda_s": info["march_s"], "qnet_s": info_q["march_s"]}


def small_base():
    return base_camera(24, 18, lens=35.0)


def read_rows(path):
    with open(path, newline="") as f:
        r = list(csv.reader(f))
    return r[0], r[1:]


def test_run_writes_csv_images_and_plots(tmp_path):
    seen = []
    res = tt.run_turntable(small_base(), CENTRE, 4.0, "Z", render_view, tmp_path, step_deg=90,
                           progress=lambda done, total, rec: seen.append((done, total, rec["angle_deg"])))
    assert not res.cancelled and res.total_views == 4
    assert seen == [(1, 4, 0.0), (2, 4, 90.0), (3, 4, 180.0), (4, 4, 270.0)]
    assert res.csv_path == os.path.join(str(tmp_path), "turntable_Z.csv")
    header, rows = read_rows(res.csv_path)
    assert header == list(tt.CSV_COLUMNS)
    for col in ["angle_deg", "qnet_s", "dda_s", "T_err_mean", "T_err_p99", "T_err_max"] + \
            [f"mre_{s:g}" for s in SLACKS] + [f"mre_std_{s:g}" for s in SLACKS]:
        assert col in header
    assert len(rows) == 4 and [float(r[1]) for r in rows] == [0.0, 90.0, 180.0, 270.0]
    back = tt.read_csv(res.csv_path)
    assert back[0]["n_pixels"] == 24 * 18
    # the figures are metrics.summary of this view, and the CSV holds them exactly
    cams = dict(tt.orbit_cameras(small_base(), CENTRE, 4.0, "Z", step_deg=90))
    out = render_view(cams[90.0])
    want = summary(out["qnet"], out["dda"])
    rec = res.records[1]
    for k in ("mre_0.01", "mre_std_0.01", "mre_0.1", "mre_std_0.15", "T_err_mean", "T_err_p99", "T_err_max"):
        assert rec[k] == pytest.approx(want[k], rel=1e-12)
        assert back[1][k] == rec[k]
    assert 0 < rec["mre_0.1"] < 1 and rec["T_err_max"] > 0
    assert rec["mre_0.01"] > rec["mre_0.15"]                       # a larger slack forgives more
    assert rec["speedup"] == pytest.approx(rec["dda_s"] / rec["qnet_s"])
    assert np.allclose([rec["camera_x"], rec["camera_y"], rec["camera_z"]], CENTRE + [4.0, 0, 0])
    assert res.mean()["mre_0.1"] == pytest.approx(np.mean([r["mre_0.1"] for r in res.records]))

    # per-view images with the angle in the name
    names = sorted(os.listdir(tmp_path / "views_Z"))
    assert names == sorted(f"view_{a}deg_{k}" for a in ("000.0", "090.0", "180.0", "270.0")
                           for k in ("dda.exr", "qnet.exr", "error.png"))
    assert len(res.image_paths) == 4 and res.image_paths[1]["angle_deg"] == 90.0
    # read back: one float channel each, the view's optical depth exactly (row 0 = top)
    for method in ("dda", "qnet"):
        channels = read_exr(res.image_paths[1][method])
        assert list(channels) == ["Y"]
        assert channels["Y"].shape == (18, 24)
        assert np.array_equal(channels["Y"], out[method].astype(np.float32))
    assert not np.array_equal(out["qnet"], out["qnet"][::-1])      # so the row order is checked too
    w, h, pix = read_rgb(res.image_paths[1]["error"])
    assert (w, h) == (24, 18)
    drawn = tt._error_image(out["dda"], out["qnet"], 0.1, res.error_vmax)
    assert np.array_equal(pix, (np.clip(drawn, 0, 1) * 255 + 0.5).astype(np.uint8))
    assert len(np.unique(pix.reshape(-1, 3), axis=0)) > 10           # a heat map, not a flat image

    # plots
    assert set(res.plot_paths) == {"error_vs_angle", "time_vs_angle"}
    assert os.path.basename(res.plot_paths["error_vs_angle"]) == "error_vs_angle_Z.png"
    assert os.path.basename(res.plot_paths["time_vs_angle"]) == "time_vs_angle_Z.png"
    for p in res.plot_paths.values():
        w, h, pix = read_rgb(p)
        assert (w, h) == (800, 480) and pix.min() < 50              # something dark was drawn
    # nothing else (no temp files) left behind
    assert sorted(os.listdir(tmp_path)) == ["error_vs_angle_Z.png", "time_vs_angle_Z.png", "turntable_Z.csv",
                                            "views_Z"]


def test_no_images_and_colour_bar_on_tall_images(tmp_path):
    res = tt.run_turntable(small_base(), CENTRE, 4.0, "X", render_view, tmp_path / "a", step_deg=180,
                           write_images=False)
    assert res.image_paths == [] and not os.path.exists(tmp_path / "a" / "views_X")
    assert len(res.records) == 2
    big = base_camera(40, 130, lens=35.0)
    res = tt.run_turntable(big, CENTRE, 6.0, "Y", render_view, tmp_path / "b", step_deg=180)
    w, h, _ = read_rgb(res.image_paths[0]["error"])
    assert h == 130 and w > 40                                     # the heat map plus its colour bar
    # one colour scale for the run: from the first view, a round number
    m = res.error_vmax / 10.0 ** math.floor(math.log10(res.error_vmax))
    assert any(abs(m - k) < 1e-9 for k in (1, 2, 5))
    res = tt.run_turntable(big, CENTRE, 6.0, "Y", render_view, tmp_path / "c", step_deg=180, error_vmax=0.25)
    assert res.error_vmax == 0.25
    with pytest.raises(QNetError, match="error_vmax"):
        tt.run_turntable(big, CENTRE, 6.0, "Y", render_view, tmp_path / "d", step_deg=180, error_vmax=0)


@pytest.mark.parametrize("kind", ["event", "callable"])
def test_cancel_keeps_finished_views(tmp_path, kind):
    ev = threading.Event()
    calls = []

    def progress(done, total, rec):
        calls.append(done)
        if done == 2:
            ev.set()

    cancel = ev if kind == "event" else ev.is_set
    res = tt.run_turntable(small_base(), CENTRE, 4.0, "ZSIN", render_view, tmp_path, step_deg=45,
                           cancel=cancel, progress=progress)
    assert res.cancelled and res.total_views == 8 and calls == [1, 2]
    assert [r["angle_deg"] for r in res.records] == [0.0, 45.0]
    header, rows = read_rows(res.csv_path)
    assert len(rows) == 2 and float(rows[1][1]) == 45.0
    assert float(rows[1][2]) == pytest.approx(45.0 * math.sin(math.radians(45.0)))   # elevation
    for p in res.plot_paths.values():
        assert read_rgb(p)[:2] == (800, 480)
    assert len(os.listdir(tmp_path / "views_ZSIN")) == 6


def test_cancel_before_the_first_view(tmp_path):
    res = tt.run_turntable(small_base(), CENTRE, 4.0, "Z", render_view, tmp_path, step_deg=90,
                           cancel=lambda: True)
    assert res.cancelled and res.records == [] and res.plot_paths == {}
    header, rows = read_rows(res.csv_path)
    assert header == list(tt.CSV_COLUMNS) and rows == []


def test_a_failing_view_keeps_the_finished_ones(tmp_path):
    n = []

    def flaky(camera):
        n.append(1)
        if len(n) == 3:
            raise RuntimeError("worker died")
        return render_view(camera)

    with pytest.raises(RuntimeError, match="worker died"):
        tt.run_turntable(small_base(), CENTRE, 4.0, "Y", flaky, tmp_path, step_deg=90)
    header, rows = read_rows(tmp_path / "turntable_Y.csv")
    assert len(rows) == 2
    assert read_rgb(tmp_path / "error_vs_angle_Y.png")[:2] == (800, 480)


@pytest.mark.parametrize("bad, match", [
    (lambda cam: None, "must return a dict"),
    (lambda cam: {"dda": np.zeros((18, 24)), "qnet": np.zeros((18, 24)), "dda_s": 0.1}, "no 'qnet_s'"),
    (lambda cam: {"dda": np.zeros((18, 24)), "qnet": np.zeros((9, 12)), "dda_s": 0.1, "qnet_s": 0.1},
     "same"),
    (lambda cam: {"dda": np.zeros((9, 12)), "qnet": np.zeros((9, 12)), "dda_s": 0.1, "qnet_s": 0.1},
     "camera's resolution"),
    (lambda cam: {"dda": np.zeros((18, 24)), "qnet": np.zeros((18, 24)), "dda_s": -1, "qnet_s": 0.1},
     "dda_s"),
    (lambda cam: {"dda": np.zeros((18, 24)), "qnet": np.full((18, 24), np.nan), "dda_s": 1, "qnet_s": 0.1},
     "NaN"),
])
def test_bad_render_view_results(tmp_path, bad, match):
    with pytest.raises(QNetError, match=match) as e:
        tt.run_turntable(small_base(), CENTRE, 4.0, "Z", bad, tmp_path, step_deg=90)
    msg = str(e.value)
    assert "\n" not in msg and msg.endswith(".")
    with pytest.raises(QNetError, match="render_view"):
        tt.run_turntable(small_base(), CENTRE, 4.0, "Z", None, tmp_path, step_deg=90)


# --------------------------------------------------------------------------
# one view at a time, and framing
# --------------------------------------------------------------------------

def test_stepwise_run_matches_run_turntable(tmp_path):
    run = tt.TurntableRun(small_base(), CENTRE, 4.0, "X", render_view, tmp_path / "s", step_deg=120)
    assert run.result.total_views == 3 and not run.done
    assert read_rows(run.result.csv_path)[1] == []               # header written up front
    recs = []
    while True:
        rec = run.step()
        if rec is None:
            break
        recs.append(rec)
        assert len(read_rows(run.result.csv_path)[1]) == len(recs)
    assert run.done and [r["angle_deg"] for r in recs] == [0.0, 120.0, 240.0]
    res = run.finish(cancelled=True)                              # nothing left: not a cancellation
    assert not res.cancelled and set(res.plot_paths) == {"error_vs_angle", "time_vs_angle"}
    assert run.finish() is res
    with pytest.raises(QNetError, match="finished"):
        run.step()
    ref = tt.run_turntable(small_base(), CENTRE, 4.0, "X", render_view, tmp_path / "r", step_deg=120)
    for a, b in zip(ref.records, res.records):
        for k in tt.CSV_COLUMNS:
            if not k.endswith("_s") and k != "speedup":
                assert a[k] == b[k]


def test_stepwise_cancel(tmp_path):
    run = tt.TurntableRun(small_base(), CENTRE, 4.0, "Z", render_view, tmp_path, step_deg=90, write_images=False)
    run.step()
    res = run.finish(cancelled=True)
    assert res.cancelled and len(res.records) == 1 and os.path.exists(res.plot_paths["time_vs_angle"])


def test_fit_distance_frames_the_volume_from_every_angle():
    cam = base_camera(24, 18, lens=35.0)
    corners = REF.world_corners()
    centre, dist = tt.fit_distance(corners, cam, margin=1.0)
    assert np.allclose(centre, CENTRE)
    r = np.max(np.linalg.norm(corners - CENTRE, axis=1))
    for axis in tt.AXES:
        for _, c in tt.orbit_cameras(cam, centre, dist, axis, step_deg=30):
            # every corner projects inside the image
            xmin, xmax, ymin, ymax = c.view_plane()
            for p in corners:
                q = project(c, p)
                assert q[2] < 0
                x, y = q[0] / -q[2], q[1] / -q[2]
                assert xmin - 1e-9 <= x <= xmax + 1e-9 and ymin - 1e-9 <= y <= ymax + 1e-9
    # the bounding sphere touches the narrower (vertical) half field of view at margin 1
    xmin, xmax, ymin, ymax = cam.view_plane()
    assert dist == pytest.approx(r / math.sin(math.atan(ymax)))
    assert tt.fit_distance(corners, cam, margin=1.5)[1] == pytest.approx(1.5 * dist)
    ortho = base_camera(type="ORTHO", ortho_scale=4.0, clip_start=0.1)
    assert tt.fit_distance(corners, ortho)[1] > r
    with pytest.raises(QNetError, match="CameraSpec"):
        tt.fit_distance(corners, None)
    with pytest.raises(QNetError, match="corners"):
        tt.fit_distance(np.full((8, 3), np.nan), cam)
