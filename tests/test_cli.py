"""``python -m qnet_addon``: the headless entry point, its outputs and its error sentences."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, SAMPLES
from qnet_addon.io.imageio import exr_bytes, png_bytes, write_exr
from qnet_addon.io.vdb import _bundled_site_packages

PLUME = os.path.join(SAMPLES, "plume", "plume.blend")
FRAME = 40


def cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "qnet_addon", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def read_image(path):
    """Read an image with OpenImageIO (bundled with the bpy module): an independent reader."""
    for p in _bundled_site_packages():
        if p not in sys.path:
            sys.path.append(p)
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(str(path))
    assert not buf.has_error, buf.geterror()
    return buf.spec(), buf.get_pixels(oiio.FLOAT)


def assert_one_sentence_error(proc, pattern):
    assert proc.returncode == 2, proc.stdout + proc.stderr
    err = proc.stderr.strip()
    assert err.startswith("error: ") and "\n" not in err, err  # one line, no traceback
    assert "Traceback" not in proc.stderr
    import re
    assert re.search(pattern, err), err


@pytest.fixture(scope="module")
def plume_render(tmp_path_factory):
    out = tmp_path_factory.mktemp("render")
    proc = cli("render", PLUME, "--frame", FRAME, "-o", out / "tau.exr", "--preview", out / "tau.png", "--json")
    assert proc.returncode == 0, proc.stderr
    return out, json.loads(proc.stdout)


def test_render_blend_writes_exr_png_and_summary(plume_render):
    out, summary = plume_render
    spec, px = read_image(out / "tau.exr")
    r = summary["render"]
    assert (spec.width, spec.height) == (r["width"], r["height"])
    assert list(spec.channelnames) == ["Y"]
    tau = px[..., 0]
    assert tau.max() == pytest.approx(r["tau_max"], rel=1e-6)
    assert r["rays_hit"] > 0 and r["voxel_steps"] > r["rays_hit"]
    assert summary["frame"] == FRAME and summary["volume"]["active_voxels"] > 0
    for key in ("load_s", "render_s", "write_s", "total_s"):
        assert summary["timings"][key] >= 0
    pspec, prev = read_image(out / "tau.png")
    assert (pspec.width, pspec.height) == (spec.width, spec.height)
    # Preview = display-encoded transmittance: dark where tau is large, white where it is 0.
    assert prev[..., 0][tau == 0].min() == pytest.approx(1.0)
    assert prev[..., 0].flat[np.argmax(tau)] < 0.99


def test_export_volume_and_camera_then_render_the_same_image(plume_render, tmp_path):
    out, summary = plume_render
    assert cli("export-volume", PLUME, "--frame", FRAME, "-o", tmp_path / "v.npz").returncode == 0
    assert cli("export-camera", PLUME, "--frame", FRAME, "-o", tmp_path / "cam.json").returncode == 0
    with np.load(tmp_path / "v.npz") as z:
        assert sorted(z.files) == ["density", "index_to_world"]
    proc = cli("render", tmp_path / "v.npz", "--camera-json", tmp_path / "cam.json", "-o", tmp_path / "tau.npy")
    assert proc.returncode == 0, proc.stderr
    a = np.load(tmp_path / "tau.npy")
    _, px = read_image(out / "tau.exr")
    np.testing.assert_array_equal(a, px[..., 0])


def test_resolution_override_and_vdb_input(tmp_path):
    vdb = os.path.join(SAMPLES, "plume", "plume_cache", "data", f"fluid_data_{FRAME:04d}.vdb")
    assert cli("export-camera", PLUME, "-o", tmp_path / "cam.json").returncode == 0
    proc = cli("render", vdb, "--grid", "density", "--camera-json", tmp_path / "cam.json", "--resolution", "40x30",
               "--interpolation", "nearest", "-o", tmp_path / "t.npy", "--json")
    assert proc.returncode == 0, proc.stderr
    assert np.load(tmp_path / "t.npy").shape == (30, 40)
    summary = json.loads(proc.stdout)
    assert summary["render"]["interpolation"] == "nearest"
    # The .vdb holds no domain placement and the camera came from the .blend: said on stderr and in the JSON.
    (warning,) = summary["warnings"]
    assert "has no smoke domain's placement" in warning and "plume.blend" in warning
    assert proc.stderr.count("warning: ") == 1 and "render the .blend itself" in proc.stderr
    # A camera that names no .blend (hand-written, or from an older export) and a .blend input: no warning.
    cam = json.loads((tmp_path / "cam.json").read_text())
    assert cam.pop("source")["blend"] == os.path.abspath(PLUME)
    (tmp_path / "plain.json").write_text(json.dumps(cam))
    proc = cli("render", vdb, "--camera-json", tmp_path / "plain.json", "--resolution", "40x30", "-o", tmp_path / "t.npy")
    assert proc.returncode == 0 and "warning" not in proc.stderr, proc.stderr
    proc = cli("render", PLUME, "--frame", FRAME, "--camera-json", tmp_path / "cam.json", "--resolution", "40x30",
               "-o", tmp_path / "t.npy")
    assert proc.returncode == 0 and "warning" not in proc.stderr, proc.stderr


def test_method_both_times_loaded_kernels(tmp_path):
    """speedup_qnet_vs_dda compares frame times: each method's first call (kernel load) is reported apart."""
    assert cli("fit", PLUME, "--frame", FRAME, "--neurons", 4, "--bricks", 2, "--seconds", 2, "--quiet",
               "-o", tmp_path / "m.npz").returncode == 0
    proc = cli("render", PLUME, "--frame", FRAME, "--method", "both", "--model", tmp_path / "m.npz",
               "--resolution", "64x48", "-o", tmp_path / "tau.exr", "--json")
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout)["render"]
    assert set(r["kernel_load_s"]) == {"dda", "qnet"}
    for m in ("dda", "qnet"):
        assert r["kernel_load_s"][m] == r[m]["warmup_s"] > 0 and r[m]["integrate_s"] > 0
    assert r["speedup_qnet_vs_dda"] == pytest.approx(r["dda"]["integrate_s"] / r["qnet"]["integrate_s"])
    assert sorted(os.listdir(tmp_path)) == ["m.npz", "tau_Terr.exr", "tau_dda.exr", "tau_qnet.exr", "tau_relerr.exr"]


@pytest.mark.parametrize("args,pattern", [
    (["render", "missing.blend", "-o", "x.exr"], r"does not exist; check the path"),
    (["render", PLUME, "--frame", 7, "-o", "x.exr"], r"Frame 7 is not in the cache .*cached frames: 36-40\); bake it or pick a cached frame"),
    (["render", PLUME, "--frame", FRAME, "--resolution", "0x10", "-o", "x.exr"], r"resolution is 0x10; use at least 1x1 pixels"),
    (["render", PLUME, "--frame", FRAME, "--domain", "Cube", "-o", "x.exr"], r"no object named 'Cube'"),
    (["render", PLUME, "--frame", FRAME, "-o", "x.png"], r"must end in \.exr or \.npy"),
    (["export-volume", PLUME, "--frame", FRAME, "-o", "x.vdb"], r"must end in \.npz"),
])
def test_bad_input_is_one_sentence_and_writes_nothing(tmp_path, args, pattern):
    args = [str(tmp_path / a) if a in ("x.exr", "x.png", "x.vdb", "missing.blend") else a for a in args]
    proc = cli(*args)
    assert_one_sentence_error(proc, pattern)
    assert os.listdir(tmp_path) == []


def test_camera_inside_the_volume(tmp_path):
    assert cli("export-volume", PLUME, "--frame", FRAME, "-o", tmp_path / "v.npz").returncode == 0
    assert cli("export-camera", PLUME, "-o", tmp_path / "cam.json").returncode == 0
    cam = json.loads((tmp_path / "cam.json").read_text())
    with np.load(tmp_path / "v.npz") as z:
        centre = z["index_to_world"] @ np.append((np.array(z["density"].shape) - 1) / 2, 1.0)
    for row in range(3):
        cam["matrix_world"][row][3] = float(centre[row])
    (tmp_path / "inside.json").write_text(json.dumps(cam))
    proc = cli("render", tmp_path / "v.npz", "--camera-json", tmp_path / "inside.json", "-o", tmp_path / "t.npy")
    assert_one_sentence_error(proc, r"camera is inside the smoke volume's bounds; move it outside")
    assert not (tmp_path / "t.npy").exists()
    proc = cli("render", tmp_path / "v.npz", "--camera-json", tmp_path / "inside.json", "--allow-inside",
               "--resolution", "16x12", "-o", tmp_path / "t.npy")
    assert proc.returncode == 0 and np.load(tmp_path / "t.npy").max() > 0


def test_no_camera_and_corrupt_inputs(tmp_path):
    np.savez(tmp_path / "v.npz", density=np.ones((2, 2, 2), np.float32), index_to_world=np.eye(4))
    assert_one_sentence_error(cli("render", tmp_path / "v.npz", "-o", tmp_path / "t.npy"),
                              r"No camera: give --camera-json")
    (tmp_path / "bad.npz").write_bytes(b"garbage")
    assert_one_sentence_error(cli("render", tmp_path / "bad.npz", "-o", tmp_path / "t.npy"),
                              r"could not be read as a volume \.npz")
    cam = {"matrix_world": [[1, 0, 0, 0.5], [0, 1, 0, 0.5], [0, 0, 1, 10], [0, 0, 0, 1]],
           "resolution_x": 0, "resolution_y": 20}
    (tmp_path / "cam0.json").write_text(json.dumps(cam))
    assert_one_sentence_error(cli("render", tmp_path / "v.npz", "--camera-json", tmp_path / "cam0.json",
                                  "-o", tmp_path / "t.npy"), r"resolution is 0x20")
    cam["resolution_x"] = 20
    (tmp_path / "cam.json").write_text(json.dumps(cam))
    np.savez(tmp_path / "zero.npz", density=np.zeros((2, 2, 2), np.float32), index_to_world=np.eye(4))
    assert_one_sentence_error(cli("render", tmp_path / "zero.npz", "--camera-json", tmp_path / "cam.json",
                                  "-o", tmp_path / "t.npy"), r"is empty \(no smoke\); pick a frame with smoke")
    assert not (tmp_path / "t.npy").exists()


# --------------------------------------------------------------------- image I/O

def test_exr_round_trip_through_openimageio(tmp_path):
    rng = np.random.default_rng(0)
    a = rng.random((5, 7)).astype(np.float32) * 100
    b = -a
    write_exr(tmp_path / "x.exr", {"Y": a, "Z": b})
    spec, px = read_image(tmp_path / "x.exr")
    assert (spec.width, spec.height) == (7, 5)
    got = {n: px[..., i] for i, n in enumerate(spec.channelnames)}
    np.testing.assert_array_equal(got["Y"], a)  # bit exact: FLOAT pixels, no compression
    np.testing.assert_array_equal(got["Z"], b)


def test_png_round_trip_and_top_left_origin(tmp_path):
    img = np.zeros((4, 6))
    img[0, 0] = 1.0  # top-left pixel
    (tmp_path / "x.png").write_bytes(png_bytes(img))
    _, px = read_image(tmp_path / "x.png")
    assert px[0, 0, 0] == 1.0 and px[..., 0].sum() == 1.0


def test_png_rows_are_filtered_and_read_back_exactly(tmp_path):
    """Each scanline takes the PNG filter that suits it (smooth images shrink); an independent reader
    gets every byte back."""
    import zlib
    rng = np.random.default_rng(3)
    y, x = np.mgrid[0:60, 0:80]
    smooth = np.stack([x / 79, y / 59, (x + y) / 138], axis=-1)
    noisy = rng.random((60, 80, 3))
    img = np.where((y < 30)[..., None], smooth, noisy)
    img[40:45, :, :] = 0.5                                        # flat rows
    data = png_bytes(img)
    idat = data[data.index(b"IDAT") + 4:data.index(b"IEND") - 8]
    rows = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(60, 1 + 80 * 3)
    assert len(set(rows[:, 0].tolist())) >= 3 and rows[:, 0].max() <= 4     # several of the five filters
    (tmp_path / "x.png").write_bytes(data)
    _, px = read_image(tmp_path / "x.png")
    want = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    np.testing.assert_array_equal(np.rint(px * 255).astype(np.uint8), want)
    unfiltered = zlib.compress(np.concatenate([np.zeros((60, 1), np.uint8), (smooth * 255 + 0.5).astype(np.uint8)
                                               .reshape(60, -1)], axis=1).tobytes(), 6)
    assert len(png_bytes(smooth)) < len(unfiltered) / 2


def test_image_writers_reject_bad_shapes():
    from qnet_addon.errors import QNetError
    with pytest.raises(QNetError):
        exr_bytes({"Y": np.zeros((0, 3))})
    with pytest.raises(QNetError):
        png_bytes(np.zeros((2, 2, 5)))


def test_whole_budget_flag_reaches_the_fit():
    from qnet_addon import cli as cli_mod
    parse = cli_mod.build_parser().parse_args
    assert cli_mod._fit_kwargs(parse(["fit", "v.npz", "-o", "m.npz"]))["whole_budget"] is False
    assert cli_mod._fit_kwargs(parse(["fit", "v.npz", "-o", "m.npz", "--whole-budget"]))["whole_budget"] is True


def _blob_volume(tmp_path):
    """A 20^3 Gaussian blob as a volume .npz: (its path, the density)."""
    x = np.stack(np.meshgrid(*[np.arange(20.0)] * 3, indexing="ij"), axis=-1)
    d = np.exp(-((x - 9.5) ** 2).sum(-1) / 12.0).astype(np.float32)
    d[d < 1e-3] = 0
    vol = tmp_path / "v.npz"
    np.savez(vol, density=d, index_to_world=np.eye(4))
    return vol, d


def test_fit_defaults_to_auto_and_never_hides_a_shortfall(tmp_path):
    # no --neurons/--bricks: auto mode, target 3 % of the peak, the float cap
    vol, d = _blob_volume(tmp_path)
    r = cli("fit", vol, "-o", tmp_path / "m.npz", "--seconds", 20, "--json", "--quiet")
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)["model"]
    assert m["target_rmse"] == pytest.approx(0.03 * float(d.max()))
    assert m["target_met"] is True and m["training"]["rmse"] <= m["target_rmse"]
    assert m["floats"] <= d.size // 10 and m["render_cost"] > 0
    assert "met" in json.loads(r.stdout)["closing"]
    assert "bricks of" in json.loads(r.stdout)["closing"]       # the lattice the auto mode chose
    # an unreachable target in a tiny budget: exit 0, but said on stderr and in the JSON
    r = cli("fit", vol, "-o", tmp_path / "m2.npz", "--seconds", 2, "--target-rmse", 1e-7, "--json", "--quiet")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["model"]["target_met"] is False and "TARGET MISSED" in out["closing"]
    assert "TARGET MISSED" in r.stderr and "1e-07" in r.stderr
    # the closing says why it stopped and which flags would meet it
    assert "budget ran out" in out["closing"] or "float cap" in out["closing"]
    assert "a larger target error (--target-rmse)" in out["closing"]


def test_fit_with_given_units_on_auto_bricks(tmp_path):
    # --neurons N --bricks auto: every net has N units (this once trained nothing and failed with
    # "A proxy needs at least one Net")
    vol, d = _blob_volume(tmp_path)
    r = cli("fit", vol, "-o", tmp_path / "m.npz", "--neurons", 3, "--bricks", "auto", "--seconds", 5, "--json", "--quiet")
    assert r.returncode == 0, r.stderr
    from qnet_addon.proxy import load_proxy
    p = load_proxy(tmp_path / "m.npz")
    assert len(p.nets) > 1 and {n.hidden for n in p.nets} == {3}
    assert json.loads(r.stdout)["model"]["training"]["rmse"] < 0.1 * float(d.max())


def test_fit_frames_writes_one_sequence_and_render_picks_the_frame(tmp_path):
    seq = tmp_path / "seq.npz"
    # 41 is not in the cache (36-40): said on stderr and in the JSON; the other frames are fitted
    r = cli("fit", PLUME, "--frames", "39-41", "--seconds", 6, "-o", seq, "--json", "--quiet")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert [f["frame"] for f in out["frames"]] == [39, 40, 41]
    assert [f["frame"] for f in out["frames_failed"]] == [41]
    assert "Frame 41 is not in the cache of 'Domain' (cached frames: 36-40)" in out["frames_failed"][0]["error"]
    assert "fit frame 41: NOT FITTED: Frame 41 is not in the cache" in r.stderr
    from qnet_addon.proxy import ProxySequence, load_model
    model = load_model(seq)
    assert isinstance(model, ProxySequence) and model.frames == [39, 40]
    assert model.proxy_for(40).meta["warm_started"] is True and model.proxy_for(39).meta["warm_started"] is False
    # whether frame 40 grew from frame 39's nets or was fitted cold, the JSON and the line say which
    kept = out["frames"][1]["warm_start_kept"]
    assert out["frames"][0]["warm_start_kept"] is None and isinstance(kept, bool)
    assert ("fitted cold" in out["frames"][1]["closing"].lower()) is (not kept)
    # each frame's proxy carries its own bounds and metadata
    assert model.proxy_for(39).meta["frame"] == 39 and model.proxy_for(40).meta["frame"] == 40
    r = cli("render", PLUME, "--frame", 40, "--method", "qnet", "--model", seq, "--resolution", "32x24",
            "-o", tmp_path / "t.npy", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["frame"] == 40
    r = cli("render", PLUME, "--frame", 38, "--method", "qnet", "--model", seq, "--resolution", "32x24",
            "-o", tmp_path / "t.npy")
    assert_one_sentence_error(r, r"Frame 38 was not fitted; this proxy sequence holds frames 39-40")
    r = cli("fit", PLUME, "--frames", "40-39", "-o", tmp_path / "x.npz")
    assert_one_sentence_error(r, r"--frames takes FIRST-LAST")


def test_demo_size_is_the_cameras_aspect_at_least_640x480():
    from qnet_addon.demo import demo_size
    assert demo_size((160, 120)) == (640, 480)
    assert demo_size((1920, 1080)) == (1920, 1080)
    assert demo_size((100, 50)) == (1000, 500)


def test_demo_fits_renders_both_and_reuses_the_model(tmp_path):
    out = tmp_path / "out"
    args = ["demo", "--out", out, "--resolution", "96x72", "--repeats", 1, "--json", "--seconds", 20]
    first = cli(*args)
    assert first.returncode == 0, first.stderr
    r = json.loads(first.stdout)
    names = ["plume_f0040_demo.png", "plume_f0040_model.npz", "plume_f0040_tau_dda.exr", "plume_f0040_tau_qnet.exr"]
    assert sorted(os.listdir(out)) == names and r["frame"] == FRAME and r["resolution"] == [96, 72]
    assert not r["model"]["reused"] and "fitting a proxy in auto mode" in first.stderr
    for m in ("dda", "qnet"):
        spec, px = read_image(out / f"plume_f0040_tau_{m}.exr")
        assert (spec.width, spec.height) == (96, 72) and px.max() > 0
        assert r["render_ms"][m] > 0 and r["kernel_load_ms"][m] > 0
    _, dda = read_image(out / "plume_f0040_tau_dda.exr")
    _, q = read_image(out / "plume_f0040_tau_qnet.exr")
    from qnet_addon import metrics
    assert r["metrics"]["mre_0.1"] == pytest.approx(metrics.summary(q[..., 0], dda[..., 0])["mre_0.1"], rel=1e-5)
    spec, png = read_image(out / "plume_f0040_demo.png")
    assert spec.width > 3 * 96 and spec.height > 72 and spec.nchannels == 3
    for head in ("fit s", "render ms", "MRE(0.1)", "T err p99", "floats", "vs voxels"):
        assert head in r["table"]
    assert r["model"]["floats"] < r["model"]["voxels"]
    # Unchanged input and settings: the model is reused, not rewritten.
    stamp = os.stat(out / "plume_f0040_model.npz").st_mtime_ns
    again = cli(*args)
    assert again.returncode == 0, again.stderr
    r2 = json.loads(again.stdout)
    assert r2["model"]["reused"] and r2["model"]["key"] == r["model"]["key"] and "reusing" in again.stderr
    assert r2["model"]["fit_seconds"] == r["model"]["fit_seconds"] and r2["metrics"] == r["metrics"]
    assert os.stat(out / "plume_f0040_model.npz").st_mtime_ns == stamp
    # Another fit setting: fitted again.
    other = cli(*args[:-1], 21)
    assert other.returncode == 0 and not json.loads(other.stdout)["model"]["reused"], other.stderr
    assert "fit settings changed" in other.stderr


def test_demo_table_and_refusals(tmp_path):
    assert_one_sentence_error(cli("demo", "--out", tmp_path, "--resolution", "48x36"),
                              r"at least 40 pixels high .* give a larger --resolution")
    assert os.listdir(tmp_path) == []                 # refused before the fit
    proc = cli("demo", "--out", tmp_path, "--resolution", "64x48", "--repeats", 1, "--seconds", 20)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("method"))
    assert lines[head + 2].startswith("exact trilinear DDA") and lines[head + 3].startswith("Q-Net (auto)")
    assert_one_sentence_error(cli("demo", tmp_path / "nope.blend", "--out", tmp_path / "o"), r"does not exist")
    np.savez(tmp_path / "v.npz", density=np.ones((2, 2, 2), np.float32), index_to_world=np.eye(4))
    assert_one_sentence_error(cli("demo", tmp_path / "v.npz", "--out", tmp_path / "o"), r"give a \.blend")
    assert not (tmp_path / "o").exists()
