"""The committed samples are complete and self-consistent (no bpy, no qnet_addon).

samples/make_samples.py baked them with Blender 3.4.1 and samples/render_reference.py
rendered them; these tests check what was committed: the cache layout Blender reads, the
JSON summaries against the cache's own config files, Blender's density grids against the
JSON, and the Cycles references against an independent trilinear integration of Blender's
density grid (samples/check_reference.py) on a subset of pixels.
"""
import glob
import gzip
import importlib.util
import json
import os
import struct

import numpy as np
import pytest

from conftest import SAMPLES

NAMES = ["plume", "cloud", "adaptive", "smoke64", "smoke128", "smoke256"]
#: The production-resolution ladder keeps two frames at 256 voxels across, one on the lower rungs,
#: and its density grids as half floats (what the cache stores), to stay within its 40 MB.
LADDER = {"smoke64": 1, "smoke128": 1, "smoke256": 2}


def load(name, fn):
    with open(os.path.join(SAMPLES, name, fn)) as fh:
        return json.load(fh)


def check_module():
    spec = importlib.util.spec_from_file_location("check_reference",
                                                  os.path.join(SAMPLES, "check_reference.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("name", NAMES)
def test_cache_layout_and_config_match_the_json(name):
    sc = load(name, "scene.json")
    tr = load(name, "blender_truth.json")
    d = os.path.join(SAMPLES, name)
    assert os.path.isfile(os.path.join(d, name + ".blend"))
    assert not glob.glob(os.path.join(d, "*.blend1"))
    assert sc["cache_directory"] == "//" + name + "_cache"
    cache = os.path.join(d, name + "_cache")
    kept = sc["frames_kept"]
    assert len(kept) >= LADDER.get(name, 4)
    assert sorted(os.listdir(os.path.join(cache, "data"))) == [
        "fluid_data_%04d.vdb" % f for f in kept]
    assert sorted(os.listdir(os.path.join(cache, "config"))) == [
        "config_%04d.uni" % f for f in kept]
    if sc["use_noise"]:
        assert sorted(os.listdir(os.path.join(cache, "noise"))) == [
            "fluid_noise_%04d.vdb" % f for f in kept]
    else:
        assert not os.path.exists(os.path.join(cache, "noise"))
    for f in kept:
        with gzip.open(os.path.join(cache, "config", "config_%04d.uni" % f), "rb") as fh:
            raw = fh.read()
        res = struct.unpack_from("<3i", raw, 4)
        assert list(res) == tr["frames"][str(f)]["domain_resolution"]
        assert raw[-4:-1] == b"C01"
        fr = tr["frames"][str(f)]
        assert fr["density_grid_sum"] > 0
        # Cycles maps texture space [loc - size, loc + size] onto the evaluated mesh box.
        lo, hi = (np.array(v) for v in fr["evaluated_mesh_bbox_object"])
        np.testing.assert_allclose((lo + hi) / 2, fr["texspace_location"], atol=1e-6)
        np.testing.assert_allclose((hi - lo) / 2, fr["texspace_size"], atol=1e-6)
        # Adaptive or not, a cell is (box size) / resolution in object space.
        np.testing.assert_allclose((hi - lo) / np.array(fr["domain_resolution"]),
                                   fr["cell_size"], rtol=1e-5)
    if sc["use_adaptive_domain"]:
        boxes = {json.dumps(tr["frames"][str(f)]["evaluated_mesh_bbox_object"]) for f in kept}
        assert len(boxes) > 1, "the adaptive box should move between the kept frames"
        lo, hi = tr["frames"][str(kept[-1])]["evaluated_mesh_bbox_object"]
        assert np.any(np.array(lo) > -1 + 1e-6) and np.any(np.array(hi) < 1 - 1e-6)


@pytest.mark.parametrize("path", sorted(glob.glob(os.path.join(SAMPLES, "*", "blender_density_f*.npz"))))
def test_blender_density_grid_matches_the_truth_json(path):
    name = os.path.basename(os.path.dirname(path))
    frame = os.path.basename(path)[len("blender_density_f"):-4]
    sc = load(name, "scene.json")
    fr = load(name, "blender_truth.json")["frames"][str(int(frame))]
    z = np.load(path)
    g = z["density"]
    amp = sc["noise_scale"] if sc["use_noise"] else 1
    assert g.dtype == (np.float16 if name in LADDER else np.float32) and g.shape == tuple(r * amp for r in fr["domain_resolution"])
    assert abs(float(g.sum(dtype=np.float64)) - fr["density_grid_sum"]) <= 1e-5 * fr["density_grid_sum"]
    assert float(g.max()) == pytest.approx(fr["density_grid_max"], rel=1e-6)
    np.testing.assert_allclose(z["matrix_world"], fr["domain_matrix_world"], atol=1e-6)
    np.testing.assert_allclose(z["texspace_size"], fr["texspace_size"], atol=1e-7)


REFS = sorted(p for p in glob.glob(os.path.join(SAMPLES, "*", "cycles_T_f*.npy")) if "_test" not in p)


@pytest.mark.parametrize("path", REFS, ids=[os.path.relpath(p, SAMPLES) for p in REFS])
def test_cycles_reference_agrees_with_independent_integration(path):
    cr = check_module()
    name = os.path.basename(os.path.dirname(path))
    meta = json.load(open(path[:-4] + ".json"))
    truth = load(name, "blender_truth.json")
    T = np.load(path)
    assert T.dtype == np.float32
    assert T.shape == (truth["render"]["resolution_y"], truth["render"]["resolution_x"])
    assert meta["frame"] in load(name, "scene.json")["frames_kept"]
    assert 0.0 < T.min() < 0.9 and T.max() <= 1.0 + 1e-6
    z = np.load(os.path.join(SAMPLES, name, "blender_density_f%04d.npz" % meta["frame"]))
    rng = np.random.default_rng(7)
    smoke = np.argwhere(T < 0.999)
    px = smoke[rng.choice(len(smoke), size=min(150, len(smoke)), replace=False)]
    px = np.concatenate([px, [[0, 0], [T.shape[0] - 1, T.shape[1] - 1]]])  # two corners
    tau = cr.tau_image(z, truth["camera"], truth["render"], steps_per_voxel=4, pixels=px)
    err = np.abs(np.exp(-tau) - T[px[:, 0], px[:, 1]])
    # Measured on all pixels: mean |dT| <= 6e-4 and max <= 6.5e-3 (see samples/README.md).
    assert err.mean() < 1.5e-3 and err.max() < 1.5e-2, (err.mean(), err.max())
    # The image is not flipped: its top-left pixel is the top-left of the camera's view.
    flipped = np.exp(-cr.tau_image(z, truth["camera"], truth["render"], steps_per_voxel=4,
                                   pixels=np.stack([T.shape[0] - 1 - px[:, 0], px[:, 1]], 1)))
    assert np.abs(flipped - T[px[:, 0], px[:, 1]]).mean() > 3 * err.mean()
