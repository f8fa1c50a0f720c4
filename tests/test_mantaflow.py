"""Reading Mantaflow smoke caches exactly as Blender renders them.

Ground truth comes from Blender 3.4.1 itself (samples/*/blender_truth.json and
blender_density_f####.npz, written by samples/make_samples.py while baking):
the evaluated domain mesh (the box Blender renders into, resized every frame
for an adaptive domain) and Blender's own density grid of the frame.
"""
import glob
import gzip
import json
import os
import shutil

import numpy as np
import pytest

from qnet_addon import Volume, march
from qnet_addon.io import blender_domain
from qnet_addon.errors import CacheError, QNetError, VolumeError
from qnet_addon.io.mantaflow import DomainSpec, MantaConfig, domain_box, load_domain_volume
from qnet_addon.io.vdb import openvdb_module

from conftest import SAMPLES

SAMPLE_NAMES = ["plume", "cloud", "adaptive", "smoke64", "smoke128", "smoke256"]


def scene_json(name):
    with open(os.path.join(SAMPLES, name, "scene.json")) as f:
        return json.load(f)


def truth_json(name):
    with open(os.path.join(SAMPLES, name, "blender_truth.json")) as f:
        return json.load(f)


def spec_for(name, frame, **over):
    sc = scene_json(name)
    tr = truth_json(name)["frames"][str(frame)]
    d = dict(name=sc["domain_object"], cache_directory=sc["cache_directory"], blend_dir=os.path.join(SAMPLES, name),
             use_noise=sc["use_noise"], noise_scale=sc.get("noise_scale", 2),
             use_adaptive_domain=sc["use_adaptive_domain"], matrix_world=tr["domain_matrix_world"])
    d.update(over)
    return DomainSpec(**d)


def sample_frames():
    out = []
    for name in SAMPLE_NAMES:
        for fr in scene_json(name)["frames_kept"]:
            out.append((name, fr))
    return out


@pytest.mark.parametrize("name,frame", sample_frames())
def test_box_matches_blenders_evaluated_domain_mesh(name, frame):
    """Adaptive domains change their box every frame; the config, not the VDB, says where."""
    tr = truth_json(name)["frames"][str(frame)]
    spec = spec_for(name, frame)
    cfg = MantaConfig.read(os.path.join(spec.resolved_cache_dir(), "config", f"config_{frame:04d}.uni"))
    lo, hi = domain_box(spec, cfg)
    np.testing.assert_allclose(lo, tr["evaluated_mesh_bbox_object"][0], atol=2e-6)
    np.testing.assert_allclose(hi, tr["evaluated_mesh_bbox_object"][1], atol=2e-6)
    # And in the world, through rotation, non-uniform scale and parenting:
    vol = load_domain_volume(spec, frame, crop=False)
    off = np.array(vol.meta["vdb_offset"], dtype=float)
    res = np.array(vol.meta["resolution"], dtype=float)
    lo_i, hi_i = -0.5 - off, res - 0.5 - off  # the whole cell grid, in the array's index space
    corners = np.array([vol.index_to_world @ [x, y, z, 1.0] for x in (lo_i[0], hi_i[0])
                        for y in (lo_i[1], hi_i[1]) for z in (lo_i[2], hi_i[2])])[:, :3]
    np.testing.assert_allclose(corners.min(axis=0), tr["evaluated_mesh_bbox_world"][0], atol=2e-5)
    np.testing.assert_allclose(corners.max(axis=0), tr["evaluated_mesh_bbox_world"][1], atol=2e-5)


@pytest.mark.parametrize("path", sorted(glob.glob(os.path.join(SAMPLES, "*", "blender_density_f*.npz"))))
def test_density_equals_blenders_own_grid(path):
    """Voxel for voxel the grid Blender renders (the noise grid when noise is on)."""
    name = os.path.basename(os.path.dirname(path))
    frame = int(os.path.basename(path)[len("blender_density_f"):-4])
    z = np.load(path)
    key = "density" if "density" in z.files else z.files[0]
    ref = np.asarray(z[key], dtype=np.float32)
    vol = load_domain_volume(spec_for(name, frame), frame, crop=False)
    res = tuple(vol.meta["resolution"])
    if ref.ndim == 1:  # Blender's flat order: x fastest (manta_get_index)
        ref = ref.reshape(res[::-1]).transpose(2, 1, 0)
    full = np.zeros(res, dtype=np.float32)
    o = vol.meta["vdb_offset"]
    s = vol.density.shape
    full[o[0]:o[0] + s[0], o[1]:o[1] + s[1], o[2]:o[2] + s[2]] = vol.density
    assert full.shape == ref.shape
    # The cache stores half floats; Blender's grid at bake time was float32.
    np.testing.assert_allclose(full, ref, atol=2e-3 * max(1.0, float(ref.max())))
    assert abs(full.sum() - ref.sum()) <= 1e-3 * ref.sum() + 1e-3


def test_noise_grid_is_the_high_resolution_one():
    frame = scene_json("adaptive")["frames_kept"][-1]
    hi = load_domain_volume(spec_for("adaptive", frame), frame, crop=False)
    lo = load_domain_volume(spec_for("adaptive", frame, use_noise=False), frame, crop=False)
    assert hi.meta["grid"] == "density_noise" and lo.meta["grid"] == "density"
    assert np.all(np.array(hi.meta["resolution"]) == 2 * np.array(lo.meta["resolution"]))
    # Same box, half the voxel size: the cell grids' outer corners coincide.
    np.testing.assert_allclose(hi.voxel_size * 2, lo.voxel_size, rtol=1e-9)
    for v in (hi, lo):
        v.corner0 = v.index_to_world @ np.append(-0.5 - np.array(v.meta["vdb_offset"], float), 1.0)
    np.testing.assert_allclose(hi.corner0, lo.corner0, atol=1e-9)


def test_crop_is_exact_and_tight():
    frame = scene_json("plume")["frames_kept"][-1]
    vdb_box = load_domain_volume(spec_for("plume", frame), frame, crop=False)
    # The whole cell grid, zero outside the VDB's active box:
    res = vdb_box.meta["resolution"]
    off = np.array(vdb_box.meta["vdb_offset"])
    arr = np.zeros(res, np.float32)
    s = vdb_box.density.shape
    arr[off[0]:off[0] + s[0], off[1]:off[1] + s[1], off[2]:off[2] + s[2]] = vdb_box.density
    shift = np.eye(4)
    shift[:3, 3] = -off
    full = Volume(arr, vdb_box.index_to_world @ shift)
    crop = load_domain_volume(spec_for("plume", frame), frame)
    assert crop.density.size < 0.6 * full.density.size  # 47x47x62 of 64^3 for the plume
    for axis in range(3):  # every face of the crop touches smoke
        assert np.any(np.take(crop.density, 0, axis=axis)) and np.any(np.take(crop.density, -1, axis=axis))
    rng = np.random.default_rng(1)
    c = full.world_corners().mean(0)
    o = c + rng.normal(size=(300, 3)) * 5
    d = c + rng.normal(size=(300, 3)) * 0.5 - o
    for interp in ("nearest", "trilinear"):
        np.testing.assert_allclose(march(crop, o, d, interp), march(full, o, d, interp), rtol=1e-12, atol=1e-14)


def test_config_fields_read_back():
    frame = scene_json("adaptive")["frames_kept"][0]
    spec = spec_for("adaptive", frame)
    cfg = MantaConfig.read(os.path.join(spec.resolved_cache_dir(), "config", f"config_{frame:04d}.uni"))
    sc = scene_json("adaptive")
    assert list(cfg.res) == sc["domain_resolution_per_frame"][str(frame)]
    assert cfg.cache_id.startswith("C")
    assert np.all(np.array(cfg.res_max) - np.array(cfg.res_min) == np.array(cfg.res))
    np.testing.assert_allclose(cfg.obmat, truth_json("adaptive")["frames"][str(frame)]["domain_matrix_world"], atol=1e-6)


# ------------------------------------------------------------------ bad input

def copy_cache(tmp_path, name="plume"):
    sc = scene_json(name)
    src = spec_for(name, sc["frames_kept"][0]).resolved_cache_dir()
    dst = tmp_path / "cache"
    shutil.copytree(src, dst)
    return dst, sc


def test_missing_cache_directory(tmp_path):
    spec = spec_for("plume", scene_json("plume")["frames_kept"][0], cache_directory=str(tmp_path / "nope"))
    with pytest.raises(CacheError, match="does not exist; bake the simulation"):
        load_domain_volume(spec, 40)


def test_uni_format_is_refused_with_the_fix():
    spec = spec_for("plume", 40, cache_data_format="UNI")
    with pytest.raises(CacheError, match="UNI format; set the domain's Cache > Format Volumes to OpenVDB"):
        load_domain_volume(spec, 40)


def test_uni_files_on_disk_are_recognised(tmp_path):
    root = tmp_path / "cache"
    (root / "data").mkdir(parents=True)
    (root / "data" / "fluid_data_0001.uni").write_bytes(b"MA01")
    spec = DomainSpec(cache_directory=str(root))
    with pytest.raises(CacheError, match="holds UNI files, not OpenVDB"):
        load_domain_volume(spec, 1)


def test_missing_frame_lists_the_cached_frames():
    sc = scene_json("plume")
    spec = spec_for("plume", sc["frames_kept"][0])
    kept = sc["frames_kept"]
    with pytest.raises(CacheError, match=rf"Frame 7 is not in the cache .*cached frames: {kept[0]}-{kept[-1]}"):
        load_domain_volume(spec, 7)


def test_liquid_domain_is_refused():
    spec = spec_for("plume", 40, domain_type="LIQUID")
    with pytest.raises(CacheError, match="liquid domain, not a gas"):
        load_domain_volume(spec, 40)


def test_missing_config_file(tmp_path):
    dst, sc = copy_cache(tmp_path)
    fr = sc["frames_kept"][0]
    os.remove(dst / "config" / f"config_{fr:04d}.uni")
    spec = spec_for("plume", fr, cache_directory=str(dst))
    with pytest.raises(CacheError, match=f"lacks config/config_{fr:04d}.uni"):
        load_domain_volume(spec, fr)


def test_truncated_config_file(tmp_path):
    dst, sc = copy_cache(tmp_path)
    fr = sc["frames_kept"][0]
    with gzip.open(dst / "config" / f"config_{fr:04d}.uni", "wb") as f:
        f.write(b"\0" * 10)
    spec = spec_for("plume", fr, cache_directory=str(dst))
    with pytest.raises(CacheError, match="truncated"):
        load_domain_volume(spec, fr)


def test_corrupt_vdb_file(tmp_path):
    dst, sc = copy_cache(tmp_path)
    fr = sc["frames_kept"][0]
    (dst / "data" / f"fluid_data_{fr:04d}.vdb").write_bytes(b"not a vdb at all")
    spec = spec_for("plume", fr, cache_directory=str(dst))
    with pytest.raises(VolumeError, match="not a readable OpenVDB file"):
        load_domain_volume(spec, fr)


def test_empty_grid_reads_as_empty_and_render_refuses(tmp_path):
    vdb = openvdb_module()
    dst, sc = copy_cache(tmp_path)
    fr = sc["frames_kept"][0]
    g = vdb.FloatGrid()
    g.name = "density"
    vdb.write(str(dst / "data" / f"fluid_data_{fr:04d}.vdb"), grids=[g])
    spec = spec_for("plume", fr, cache_directory=str(dst))
    vol = load_domain_volume(spec, fr)
    assert vol.density.size == 0
    from qnet_addon.render import check_renderable
    with pytest.raises(VolumeError, match="is empty \\(no smoke\\); pick a frame with smoke"):
        check_renderable(vol)


def test_nan_voxels_are_refused(tmp_path):
    vdb = openvdb_module()
    dst, sc = copy_cache(tmp_path)
    fr = sc["frames_kept"][0]
    g = vdb.FloatGrid()
    acc = g.getAccessor()
    acc.setValueOn((12, 12, 12), 1.0)
    acc.setValueOn((11, 12, 13), float("nan"))
    g.name = "density"
    vdb.write(str(dst / "data" / f"fluid_data_{fr:04d}.vdb"), grids=[g])
    spec = spec_for("plume", fr, cache_directory=str(dst))
    with pytest.raises(VolumeError, match="NaN or infinite voxels"):
        load_domain_volume(spec, fr)


def test_unknown_domain_setting_is_a_typo_error():
    with pytest.raises(VolumeError, match="Unknown domain settings"):
        DomainSpec.from_dict({"name": "x", "use_nosie": True})


# ------------------------------------------------------------------ bare VDB

def test_bare_vdb_with_grid_name_and_transform(tmp_path):
    vdb = openvdb_module()
    arr = np.zeros((5, 6, 7), np.float32)
    arr[1, 2, 3] = 2.0
    arr[3, 4, 5] = 0.5
    g = vdb.FloatGrid()
    g.copyFromArray(arr, ijk=(-2, 0, 4), tolerance=0.0)
    g.name = "smoke"
    g.transform = vdb.createLinearTransform(voxelSize=0.25)
    path = str(tmp_path / "bare.vdb")
    vdb.write(path, grids=[g])
    vol = Volume.from_vdb(path, grid="smoke")
    assert vol.density.shape == (3, 3, 3)  # cropped to the two active voxels
    world = vol.index_to_world @ np.array([0, 0, 0, 1.0])
    np.testing.assert_allclose(world[:3], 0.25 * np.array([-2 + 1, 0 + 2, 4 + 3]))
    assert vol.density[0, 0, 0] == 2.0 and vol.density[2, 2, 2] == 0.5
    with pytest.raises(VolumeError, match="has no grid named 'density' \\(it has: smoke\\)"):
        Volume.from_vdb(path)


def test_volume_npz_round_trip_and_foreign_files(tmp_path):
    rng = np.random.default_rng(0)
    m = np.eye(4)
    m[:3, :3] = rng.normal(size=(3, 3))
    v = Volume(rng.random((3, 4, 5)).astype(np.float32), m)
    p = tmp_path / "v.npz"
    v.save(p)
    with np.load(p) as z:
        assert sorted(z.files) == ["density", "index_to_world"]
    w = Volume.load(p)
    assert np.array_equal(w.density, v.density) and np.array_equal(w.index_to_world, v.index_to_world)
    np.savez(tmp_path / "other.npz", foo=np.zeros(3))
    with pytest.raises(VolumeError, match="is not a volume file \\(missing density, index_to_world\\)"):
        Volume.load(tmp_path / "other.npz")
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(VolumeError, match="could not be read as a volume .npz"):
        Volume.load(tmp_path / "junk.npz")
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".tmp-")]
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(p).st_mode & 0o777 == 0o666 & ~umask  # like a plain open(), not mkstemp's 0600


# ------------------------------------------------------------------ bpy side

def test_domain_settings_collected_in_blender_match_the_extractor(blender):
    """The operators' in-process path and the CLI's child-process path agree."""
    domain_spec_dict = blender_domain.domain_spec_dict
    from qnet_addon.io.blend import extract

    bpy = blender
    path = os.path.join(SAMPLES, "adaptive", "adaptive.blend")
    bpy.ops.wm.open_mainfile(filepath=path)
    frame = scene_json("adaptive")["frames_kept"][-1]
    bpy.context.scene.frame_set(frame)
    obj = bpy.data.objects[scene_json("adaptive")["domain_object"]]
    d_in = domain_spec_dict(obj, bpy.data.filepath)
    d_out = extract(path, frame=frame)["domain"]
    assert d_in.keys() == d_out.keys()
    for k in d_in:
        if k == "matrix_world":
            np.testing.assert_allclose(d_in[k], d_out[k], atol=1e-6)
        else:
            assert d_in[k] == d_out[k], k
    assert d_in["use_noise"] and d_in["use_adaptive_domain"] and d_in["cache_directory"].startswith("//")
    vol = load_domain_volume(DomainSpec.from_dict(d_in), frame)
    assert vol.density.size > 0


def test_not_a_domain_and_no_domain(blender):
    domain_spec_dict = blender_domain.domain_spec_dict

    bpy = blender
    mesh = bpy.data.meshes.new("m")
    obj = bpy.data.objects.new("Cube", mesh)
    bpy.context.scene.collection.objects.link(obj)
    with pytest.raises(ValueError, match="'Cube' is not a fluid domain"):
        domain_spec_dict(obj)
    with pytest.raises(ValueError, match="No smoke domain was given"):
        domain_spec_dict(None)


def test_extractor_errors_are_one_sentence(blender, tmp_path):
    from qnet_addon.io.blend import extract

    bpy = blender
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.scene.camera = cam
    path = str(tmp_path / "nodomain.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    with pytest.raises(QNetError, match="has no fluid domain object; add a smoke domain and bake it"):
        extract(path)
    with pytest.raises(QNetError, match="There is no object named 'Nope'"):
        extract(os.path.join(SAMPLES, "plume", "plume.blend"), domain="Nope")
    with pytest.raises(QNetError, match="does not exist"):
        extract(str(tmp_path / "missing.blend"))
