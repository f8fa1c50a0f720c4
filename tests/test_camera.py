"""CameraSpec: JSON, validation, ray geometry, and agreement with real Blender.

The Blender checks use the bpy module: Blender's own ``Camera.view_frame`` and
``bpy_extras.object_utils.world_to_camera_view`` and, for the image size and
pixel orientation, real Cycles renders.
"""

import importlib.util
import json
import math
import pathlib

import numpy as np
import pytest

from qnet_addon.io.camera import CameraError, CameraSpec

ROOT = pathlib.Path(__file__).resolve().parents[1]
EPS32 = float(np.finfo(np.float32).eps)


def _load_scene_state():
    from qnet_addon.io import blender_camera

    return blender_camera


def identity_spec(**kw):
    d = {"matrix_world": np.eye(4).tolist()}
    d.update(kw)
    return CameraSpec.from_dict(d)


# =============================================================== pure numpy
def test_json_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(3)
    m = np.eye(4)
    m[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0] * [1.5, 0.7, 2.0]
    m[:3, 3] = rng.normal(size=3) * 10
    spec = CameraSpec(matrix_world=m, type="ORTHO", lens=23.456789, sensor_width=35.1,
                      sensor_height=19.7, sensor_fit="VERTICAL", shift_x=0.1 / 3,
                      shift_y=-0.27, clip_start=0.013, clip_end=123.4, ortho_scale=7.77,
                      resolution_x=641, resolution_y=479, resolution_percentage=37,
                      pixel_aspect_x=1.3, pixel_aspect_y=2.9)
    path = tmp_path / "cam.json"
    spec.to_json(path)
    back = CameraSpec.from_json(path)
    assert back == spec
    assert back.to_dict() == spec.to_dict()
    assert np.array_equal(back.matrix_world, m)          # bit-exact floats
    assert json.loads(path.read_text())["kind"] == "qnet_camera"
    for a, b in zip(spec.rays(), back.rays()):
        assert np.array_equal(a, b)



def test_to_json_is_atomic(tmp_path, monkeypatch):
    """A failed write keeps the old file whole and leaves no temp file (it used to truncate it first)."""
    path = tmp_path / "cam.json"
    CameraSpec().to_json(path)
    before = path.read_bytes()
    monkeypatch.setattr(CameraSpec, "to_dict", lambda self: {"kind": "qnet_camera", "lens": object()})
    with pytest.raises(TypeError):
        CameraSpec(lens=35.0).to_json(path)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["cam.json"]
    assert (path.stat().st_mode & 0o777) == (0o666 & ~_umask())   # the usual permissions, not mkstemp's 0600


def _umask():
    import os
    u = os.umask(0)
    os.umask(u)
    return u

def test_defaults_are_blender_defaults():
    spec = CameraSpec()
    assert spec.image_size() == (1920, 1080)
    assert (spec.lens, spec.sensor_width, spec.sensor_fit, spec.clip_end) == \
        (50.0, 36.0, "AUTO", 1000.0)


@pytest.mark.parametrize("change, words", [
    ({"resolution_y": 0, "resolution_x": 960}, ["960x0", "at least 1x1"]),
    ({"resolution_x": 0, "resolution_y": 540}, ["0x540", "at least 1x1"]),
    ({"lens": -35.0}, ["lens", "-35", "greater than 0"]),
    ({"type": "PANO"}, ["Panoramic", "PERSP", "ORTHO"]),
    ({"type": "CUSTOM"}, ["CUSTOM", "'PERSP' or 'ORTHO'"]),
    ({"sensr_width": 36.0}, ["unknown key", "'sensr_width'", "spelling"]),
    ({"sensor_fit": "WIDTH"}, ["sensor_fit", "'WIDTH'", "AUTO"]),
    ({"resolution_x": 3, "resolution_y": 3, "resolution_percentage": 10},
     ["3x3 at 10%", "0x0", "at least 1x1"]),
    ({"clip_start": 5.0, "clip_end": 2.0}, ["clip_end", "clip_start"]),
    ({"type": "ORTHO", "ortho_scale": 0.0}, ["ortho_scale", "greater than 0"]),
    ({"pixel_aspect_y": -1.0}, ["pixel_aspect_y", "greater than 0"]),
    ({"resolution_x": 12.5}, ["resolution_x", "whole number"]),
    ({"lens": "50"}, ["lens", "number"]),
    ({"fov": 0.5}, ["both 'lens' and 'fov'"]),
    ({"kind": "volume"}, ["kind 'volume'", "qnet_camera"]),
    ({"matrix_world": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}, ["shape (3, 3)", "4x4"]),
    ({"matrix_world": np.diag([1.0, 0.0, 1.0, 1.0]).tolist()}, ["degenerate"]),
])
def test_bad_specs_give_one_clear_sentence(change, words):
    d = CameraSpec().to_dict()
    d.update(change)
    with pytest.raises(CameraError) as exc:
        CameraSpec.from_dict(d)
    msg = str(exc.value)
    assert isinstance(exc.value, ValueError)
    for w in words:
        assert w in msg, (w, msg)
    assert msg.endswith(".") and msg.count(". ") == 0 and ";" in msg   # problem; what to do.


def test_missing_matrix_is_an_error():
    with pytest.raises(CameraError, match="no 'matrix_world'"):
        CameraSpec.from_dict({"lens": 50.0})


def test_pixel_00_is_top_left_and_view_plane_hit_is_exact():
    # Identity camera at the origin looking down -Z; 1920x1080, 50 mm, 36 mm sensor, AUTO.
    spec = identity_spec()
    o, d, tn, tf = spec.rays()
    assert o.shape == d.shape == (1080, 1920, 3) and tn.shape == tf.shape == (1080, 1920)
    assert d.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-15)
    assert np.all(o == 0.0)
    # Pixel (0, 0): left (-x), top (+y).
    assert d[0, 0, 0] < 0 and d[0, 0, 1] > 0 and d[0, 0, 2] < 0
    assert d[0, -1, 0] > 0 and d[-1, 0, 1] < 0
    # Hand-computed: the view plane at depth 1 is 36/50 = 0.72 wide, pixel size 0.72/1920.
    pix = 0.72 / 1920
    for (r, c) in [(0, 0), (0, 1919), (1079, 0), (517, 1313)]:
        hit = d[r, c] / -d[r, c, 2]                      # where the ray meets z = -1
        want = [-0.36 + (c + 0.5) * pix, 0.2025 - (r + 0.5) * pix, -1.0]
        np.testing.assert_allclose(hit, want, rtol=0, atol=1e-14)


def test_central_ray_is_minus_z_and_clip_is_by_depth():
    spec = identity_spec(resolution_x=5, resolution_y=3, clip_start=0.5, clip_end=20.0,
                         lens=18.0)
    o, d, tn, tf = spec.rays()
    np.testing.assert_allclose(d[1, 2], [0, 0, -1], atol=1e-15)
    assert tn[1, 2] == pytest.approx(0.5) and tf[1, 2] == pytest.approx(20.0)
    depth_near = (o + tn[..., None] * d)[..., 2]
    depth_far = (o + tf[..., None] * d)[..., 2]
    np.testing.assert_allclose(depth_near, -0.5, rtol=1e-14)
    np.testing.assert_allclose(depth_far, -20.0, rtol=1e-14)
    assert tn[0, 0] > 0.5 * 1.2                           # oblique rays: t > depth


def test_rotated_translated_scaled_camera():
    # Camera at (1, 2, 3) turned to look along +X (rotate -Z onto +X), with object scale.
    # local +X -> world -Y, local +Y -> world +Z, local -Z -> world +X
    rot = np.column_stack([[0, -1, 0], [0, 0, 1], [-1, 0, 0]]).astype(float)
    m = np.eye(4)
    m[:3, :3] = rot * [2.0, 3.0, 0.5]                     # scale must be ignored
    m[:3, 3] = [1, 2, 3]
    spec = CameraSpec(matrix_world=m, resolution_x=3, resolution_y=3, clip_start=1.0)
    o, d, tn, _ = spec.rays()
    np.testing.assert_allclose(o[1, 1], [1, 2, 3])
    np.testing.assert_allclose(d[1, 1], [1, 0, 0], atol=1e-15)
    assert d[0, 0, 1] > 0 and d[0, 0, 2] > 0              # top-left = world +Y (left), +Z (up)
    np.testing.assert_allclose(((o + tn[..., None] * d) - [1, 2, 3]) @ [1, 0, 0], 1.0)


def test_shift_units_and_fit_rules_by_hand():
    # AUTO portrait: sensor_width spans the HEIGHT, and shifts are in units of the height.
    s = identity_spec(resolution_x=100, resolution_y=200, shift_x=0.1, shift_y=-0.2)
    xmin, xmax, ymin, ymax = s.view_plane()
    assert ymax - ymin == pytest.approx(0.72) and xmax - xmin == pytest.approx(0.36)
    assert (xmin + xmax) / 2 == pytest.approx(0.1 * 0.72)
    assert (ymin + ymax) / 2 == pytest.approx(-0.2 * 0.72)
    # HORIZONTAL on the same portrait image: the width is fitted, shift in units of WIDTH.
    s = identity_spec(resolution_x=100, resolution_y=200, shift_x=0.1, sensor_fit="HORIZONTAL")
    xmin, xmax, ymin, ymax = s.view_plane()
    assert xmax - xmin == pytest.approx(0.72) and (xmin + xmax) / 2 == pytest.approx(0.072)
    # VERTICAL on a landscape image: sensor_HEIGHT spans the height.
    s = identity_spec(resolution_x=300, resolution_y=100, sensor_fit="VERTICAL", shift_x=0.5)
    xmin, xmax, ymin, ymax = s.view_plane()
    assert ymax - ymin == pytest.approx(24 / 50) and xmax - xmin == pytest.approx(3 * 24 / 50)
    assert (xmin + xmax) / 2 == pytest.approx(0.5 * 24 / 50)
    # AUTO decided by pixel aspect: 100x80 with pixels twice as tall -> vertical fit.
    s = identity_spec(resolution_x=100, resolution_y=80, pixel_aspect_y=2.0)
    xmin, xmax, ymin, ymax = s.view_plane()
    assert ymax - ymin == pytest.approx(0.72) and xmax - xmin == pytest.approx(0.72 * 100 / 160)
    # ORTHO: ortho_scale spans the fitted dimension; rays start on the near plane.
    s = identity_spec(type="ORTHO", ortho_scale=4.0, resolution_x=4, resolution_y=2,
                      clip_start=0.25, clip_end=10.0)
    o, d, tn, tf = s.rays()
    np.testing.assert_allclose(o[0, 0], [-1.5, 0.5, -0.25])
    np.testing.assert_allclose(d, np.broadcast_to([0, 0, -1.0], d.shape))
    assert np.all(tn == 0) and np.allclose(tf, 9.75)


def test_image_size_with_resolution_and_ray_overrides():
    s = identity_spec(resolution_x=101, resolution_y=37, resolution_percentage=33)
    assert s.image_size() == (33, 12)                     # floor, verified by render below
    assert identity_spec(resolution_x=30, resolution_y=20,
                         resolution_percentage=150).image_size() == (45, 30)
    w = s.with_resolution(8, 6)
    assert w.image_size() == (8, 6) and s.image_size() == (33, 12)
    for a, b in zip(s.rays(8, 6), w.rays()):
        assert np.array_equal(a, b)
    assert s.rays(width=66)[0].shape == (24, 66, 3)       # other side follows the aspect
    with pytest.raises(CameraError, match="height"):
        s.rays(4, 0)


def test_fov_is_blenders_angle_for_the_fitted_sensor():
    d = CameraSpec().to_dict()
    del d["lens"]
    d["fov"] = 2 * math.atan(18 / 35)                     # sensor 36 wide -> 35 mm
    assert CameraSpec.from_dict(d).lens == pytest.approx(35.0, rel=1e-12)
    d["sensor_fit"] = "VERTICAL"
    d["fov"] = 2 * math.atan(12 / 35)                     # sensor 24 high -> 35 mm
    assert CameraSpec.from_dict(d).lens == pytest.approx(35.0, rel=1e-12)
    d["fov"] = 4.0
    with pytest.raises(CameraError, match="radians between 0 and pi"):
        CameraSpec.from_dict(d)


# ============================================================ real Blender
# (the ``blender`` fixture, an empty factory scene, comes from conftest.py)


def make_camera(bpy, location=(0, 0, 0), rotation=(0, 0, 0), scale=(1, 1, 1),
                resolution=(32, 24), percentage=100, pixel_aspect=(1.0, 1.0), **cam):
    scene = bpy.context.scene
    data = bpy.data.cameras.new("Cam")
    obj = bpy.data.objects.new("Cam", data)
    scene.collection.objects.link(obj)
    scene.camera = obj
    obj.location, obj.rotation_euler, obj.scale = location, rotation, scale
    for k, v in cam.items():
        setattr(data, k, v)
    r = scene.render
    r.resolution_x, r.resolution_y = resolution
    r.resolution_percentage = percentage
    r.pixel_aspect_x, r.pixel_aspect_y = pixel_aspect
    bpy.context.view_layer.update()
    return scene, obj


def spec_of(obj, scene):
    return CameraSpec.from_dict(_load_scene_state().camera_spec_dict(obj, scene))


def _camera_local(obj, points):
    """Blender camera-local coords of world points (float64 world_to_camera_view maths)."""
    m = _normalized_matrix(obj)
    return (np.asarray(points) - m[:3, 3]) @ np.linalg.inv(m[:3, :3]).T


def _normalized_matrix(obj):
    """``obj.matrix_world.normalized()`` in float64 (mathutils would round to float32)."""
    m = np.array(obj.matrix_world, dtype=np.float64)
    m[:3, :3] /= np.linalg.norm(m[:3, :3], axis=0)
    return m


def check_against_blender(scene, obj, spec, step=1):
    """Rays of ``spec`` vs Blender's projection of the camera ``obj`` in ``scene``."""
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    cam = obj.data
    o, d, tn, tf = spec.rays()
    H, W = tn.shape
    rows, cols = np.meshgrid(np.arange(0, H, step), np.arange(0, W, step), indexing="ij")
    rows, cols = rows.ravel(), cols.ravel()
    want = np.stack([(cols + 0.5) / W, 1.0 - (rows + 0.5) / H], axis=-1)
    frame = np.array([tuple(v) for v in cam.view_frame(scene=scene)], dtype=np.float64)
    mid = 2.0 if cam.type == "PERSP" else 0.5 * (cam.clip_end - cam.clip_start)

    for name, t in (("near", tn), ("mid", None), ("far", tf)):
        if t is None:                   # a point at depth `mid` (persp) / mid-range (ortho)
            t = mid * tn / cam.clip_start if cam.type == "PERSP" else np.full_like(tn, mid)
        p = (o + t[..., None] * d)[rows, cols]
        loc = _camera_local(obj, p)
        z = -loc[:, 2]
        # 1) float64 projection onto Blender's own view_frame (its corners' maths).
        if cam.type == "PERSP":
            fr = frame * (z[:, None, None] / -frame[None, :, 2:3])
        else:
            fr = np.broadcast_to(frame, (len(z), 4, 3))
        x = (loc[:, 0] - fr[:, 2, 0]) / (fr[:, 1, 0] - fr[:, 2, 0])
        y = (loc[:, 1] - fr[:, 1, 1]) / (fr[:, 0, 1] - fr[:, 1, 1])
        np.testing.assert_allclose(np.stack([x, y], -1), want, rtol=0, atol=1e-6,
                                   err_msg=f"{name} points vs view_frame")
        # 2) the depth of the clip points is Blender's clip_start / clip_end.
        if name == "near":
            np.testing.assert_allclose(z, cam.clip_start, rtol=1e-6, atol=1e-7)
        if name == "far":
            np.testing.assert_allclose(z, cam.clip_end, rtol=1e-6)
        # 3) bpy_extras.world_to_camera_view itself (mathutils works in float32, so the
        #    tolerance is 1e-6 plus float32 rounding of the coordinates it subtracts,
        #    relative to the frame size at that depth).
        if name == "near" and cam.type == "PERSP" and cam.clip_start < 0.5:
            continue                     # float32 cannot resolve a tiny near frame
        size = np.minimum(fr[:, 1, 0] - fr[:, 2, 0], fr[:, 0, 1] - fr[:, 1, 1])
        scale = np.abs(p).max(-1) + np.abs(np.array(obj.location)).max() + np.abs(loc).max(-1)
        tol = 1e-6 + 8 * EPS32 * scale / size
        got = np.array([tuple(world_to_camera_view(scene, obj, Vector(q)))[:2] for q in p])
        err = np.abs(got - want).max(-1)
        assert np.all(err <= tol), (name, err.max(), tol[np.argmax(err - tol)])
    # 4) the four frame corners agree with view_frame (transformed to world).
    m = _normalized_matrix(obj)
    blender_world = frame @ m[:3, :3].T + m[:3, 3]
    mine = spec.frame_corners(depth=-frame[0, 2])
    np.testing.assert_allclose(mine, blender_world, rtol=0,
                               atol=1e-6 * (1 + np.abs(blender_world).max()))
    # 5) corner pixels sit half a pixel inside Blender's frame corners.
    tr, br, bl, tl = frame
    for (r, c) in [(0, 0), (0, W - 1), (H - 1, 0), (H - 1, W - 1)]:
        u, v = (c + 0.5) / W, (r + 0.5) / H
        local = tl + u * (tr - tl) + v * (bl - tl)
        q = local @ m[:3, :3].T + m[:3, 3]
        if cam.type == "PERSP":
            ray = q - o[r, c]
            np.testing.assert_allclose(ray / np.linalg.norm(ray), d[r, c], atol=1e-6)
        else:
            np.testing.assert_allclose(
                _camera_local(obj, o[r, c][None])[0, :2], local[:2], atol=1e-6)
    return H, W


HARD_CASES = {
    "persp_auto_landscape": dict(resolution=(40, 24), lens=35.0),
    "persp_auto_portrait_uses_sensor_width_vertically": dict(
        resolution=(18, 40), lens=28.0, sensor_width=30.0, sensor_height=10.0),
    "persp_auto_flipped_by_pixel_aspect": dict(
        resolution=(40, 30), pixel_aspect=(1.0, 2.0), lens=40.0),
    "persp_auto_portrait_shift_in_height_units": dict(
        resolution=(20, 36), shift_x=0.3, shift_y=-0.15, lens=30.0),
    "persp_horizontal_fit_portrait_shift_in_width_units": dict(
        resolution=(20, 36), sensor_fit="HORIZONTAL", shift_x=0.25, shift_y=0.2,
        sensor_width=24.0, sensor_height=40.0),
    "persp_vertical_fit_landscape_shift_in_height_units": dict(
        resolution=(36, 20), sensor_fit="VERTICAL", shift_x=-0.3, shift_y=0.1,
        sensor_height=18.0, lens=22.0),
    "persp_pixel_aspect_x_and_shift": dict(
        resolution=(30, 30), pixel_aspect=(2.5, 1.0), shift_x=0.1, lens=60.0),
    "persp_percentage_50": dict(resolution=(64, 36), percentage=50, lens=24.0),
    "persp_percentage_150": dict(resolution=(20, 14), percentage=150,
                                 sensor_fit="VERTICAL", shift_y=0.2),
    "persp_long_lens_far_clip": dict(resolution=(24, 20), lens=150.0,
                                     clip_start=0.7, clip_end=400.0),
    "persp_nonuniform_object_scale_ignored": dict(
        resolution=(24, 16), scale=(0.3, 2.0, 5.0), rotation=(0.4, -0.3, 1.1)),
    "ortho_auto_landscape": dict(type="ORTHO", ortho_scale=7.5, resolution=(40, 24)),
    "ortho_auto_portrait_shift": dict(type="ORTHO", ortho_scale=3.0, resolution=(16, 40),
                                      shift_x=0.4, shift_y=-0.1, clip_start=0.3),
    "ortho_horizontal_fit_portrait_pixel_aspect": dict(
        type="ORTHO", ortho_scale=5.0, resolution=(20, 30), sensor_fit="HORIZONTAL",
        pixel_aspect=(1.0, 1.7), shift_y=0.2),
    "ortho_vertical_fit_landscape_percentage": dict(
        type="ORTHO", ortho_scale=9.0, resolution=(60, 20), percentage=50,
        sensor_fit="VERTICAL", shift_x=-0.2, clip_start=2.0, clip_end=30.0),
}


@pytest.mark.parametrize("case", sorted(HARD_CASES))
def test_hard_case_matches_blender(blender, case):
    kw = dict(location=(1.5, -2.0, 0.7), rotation=(1.1, 0.2, -2.4))
    kw.update(HARD_CASES[case])
    scene, obj = make_camera(blender, **kw)
    spec = spec_of(obj, scene)
    r = scene.render
    assert spec.image_size() == (r.resolution_x * r.resolution_percentage // 100,
                                 r.resolution_y * r.resolution_percentage // 100)
    check_against_blender(scene, obj, spec)


def test_random_cameras_match_blender(blender):
    rng = np.random.default_rng(20261213)
    for i in range(24):
        fit = ("AUTO", "HORIZONTAL", "VERTICAL")[i % 3]
        kind = ("PERSP", "ORTHO")[(i // 3) % 2]
        pct = (100, 50, 200)[i % 3 if i % 4 else 0]
        scene, obj = make_camera(
            blender,
            location=rng.uniform(-4, 4, 3), rotation=rng.uniform(-np.pi, np.pi, 3),
            scale=rng.uniform(0.5, 2.0, 3),
            resolution=(int(rng.integers(2, 16)) * 2, int(rng.integers(2, 16)) * 2),
            percentage=pct, pixel_aspect=tuple(rng.uniform(1.0, 2.5, 2)),
            type=kind, sensor_fit=fit, lens=rng.uniform(15, 100),
            sensor_width=rng.uniform(15, 45), sensor_height=rng.uniform(10, 40),
            shift_x=rng.uniform(-0.4, 0.4), shift_y=rng.uniform(-0.4, 0.4),
            clip_start=rng.uniform(0.05, 1.0), clip_end=rng.uniform(10, 60),
            ortho_scale=rng.uniform(1, 10))
        spec = spec_of(obj, scene)
        check_against_blender(scene, obj, spec, step=2)
        # Each random camera lives in its own fresh scene.
        blender.ops.wm.read_factory_settings(use_empty=True)


def test_percentage_rounding_uses_the_floored_size(blender):
    # 101x37 at 33% renders 33x12 (floor), so the frame aspect is that of 33x12, not
    # 101x37; view_frame only knows the unscaled size, so compare with a 33x12 @ 100% scene.
    scene, obj = make_camera(blender, location=(0.5, 1.0, 2.0), rotation=(0.7, 0.1, 0.3),
                             resolution=(101, 37), percentage=33, shift_x=0.1, lens=30.0)
    spec = spec_of(obj, scene)
    assert spec.image_size() == (33, 12)
    scene.render.resolution_x, scene.render.resolution_y = 33, 12
    scene.render.resolution_percentage = 100
    check_against_blender(scene, obj, spec)


def test_fov_matches_blender_angle(blender):
    scene, obj = make_camera(blender, resolution=(30, 20), sensor_width=32.0,
                             sensor_height=18.0)
    state = _load_scene_state()
    for fit in ("AUTO", "HORIZONTAL", "VERTICAL"):
        obj.data.sensor_fit = fit
        obj.data.angle = 0.9
        d = state.camera_spec_dict(obj, scene)
        lens = d.pop("lens")
        d["fov"] = 0.9
        assert CameraSpec.from_dict(d).lens == pytest.approx(lens, rel=2e-6), fit


def test_scene_state_errors(blender):
    state = _load_scene_state()
    scene = blender.context.scene
    with pytest.raises(ValueError, match="No camera"):
        state.camera_spec_dict(None, scene)
    empty = blender.data.objects.new("Empty", None)
    with pytest.raises(ValueError, match="'Empty' is a EMPTY, not a camera"):
        state.camera_spec_dict(empty, scene)
    scene, obj = make_camera(blender, type="PANO")
    with pytest.raises(CameraError, match="Panoramic"):
        spec_of(obj, scene)


def _render(bpy, scene, path):
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 32
    scene.cycles.use_denoising = False
    scene.cycles.filter_width = 0.01
    scene.view_settings.view_transform = "Standard"
    scene.render.image_settings.file_format = "PNG"
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(str(path), check_existing=False)
    w, h = img.size
    px = np.empty(w * h * 4, dtype=np.float32)
    img.pixels.foreach_get(px)
    bpy.data.images.remove(img)
    return px.reshape(h, w, 4)[::-1, :, :3].max(-1)   # Blender stores rows bottom-up


def test_image_size_matches_cycles_render(blender, tmp_path):
    for res, pct in [((101, 37), 33), ((99, 67), 50), ((7, 5), 99)]:
        scene, obj = make_camera(blender, resolution=res, percentage=pct)
        img = _render(blender, scene, tmp_path / "size.png")
        assert img.shape[::-1] == spec_of(obj, scene).image_size(), (res, pct)
        blender.ops.wm.read_factory_settings(use_empty=True)


def _emitting_sphere(bpy, scene, centre, radius):
    import bmesh
    mesh = bpy.data.meshes.new("Dot")
    bm = bmesh.new()
    bmesh.ops.create_icosphere(bm, subdivisions=2, radius=radius)
    bm.to_mesh(mesh)
    bm.free()
    mat = bpy.data.materials.new("Glow")
    if mat.node_tree is None:                         # Blender < 5 needs use_nodes
        mat.use_nodes = True
    nodes = mat.node_tree.nodes
    nodes.clear()
    emit = nodes.new("ShaderNodeEmission")
    emit.inputs["Strength"].default_value = 50.0
    out = nodes.new("ShaderNodeOutputMaterial")
    mat.node_tree.links.new(emit.outputs["Emission"], out.inputs["Surface"])
    mesh.materials.append(mat)
    ob = bpy.data.objects.new("Dot", mesh)
    ob.location = centre
    scene.collection.objects.link(ob)


@pytest.mark.parametrize("case", ["persp_shift_pixel_aspect", "ortho_vertical_portrait"])
def test_rendered_pixel_is_where_the_ray_points(blender, tmp_path, case):
    """End to end: a tiny glowing sphere put on the ray of pixel (row, col) lights up
    exactly pixel (row, col) of the image Cycles renders (row 0 = top)."""
    if case == "persp_shift_pixel_aspect":
        kw = dict(resolution=(24, 16), pixel_aspect=(1.0, 1.5), shift_x=0.15, shift_y=-0.1,
                  lens=35.0)
    else:
        kw = dict(type="ORTHO", ortho_scale=4.0, resolution=(14, 22), sensor_fit="VERTICAL",
                  shift_x=-0.2)
    scene, obj = make_camera(blender, location=(0.3, -5.0, 1.0),
                             rotation=(1.3, 0.1, 0.2), **kw)
    spec = spec_of(obj, scene)
    o, d, tn, tf = spec.rays()
    H, W = tn.shape
    xmin, xmax, ymin, ymax = spec.view_plane()
    targets = [(1, 2), (H - 4, W - 3), (H // 2, 1)]
    for (r, c) in targets:
        depth = 5.0
        if spec.type == "PERSP":
            t = depth * tn[r, c] / spec.clip_start
            foot = depth * min((xmax - xmin) / W, (ymax - ymin) / H)
        else:
            t = depth
            foot = min((xmax - xmin) / W, (ymax - ymin) / H)
        _emitting_sphere(blender, scene, o[r, c] + t * d[r, c], 0.3 * foot)
    img = _render(blender, scene, tmp_path / "dots.png")
    assert img.shape == (H, W)
    lit = {tuple(map(int, rc)) for rc in np.argwhere(img > 0.05)}
    assert lit == set(targets), (sorted(lit), targets)
