"""The README's Python API example, as a script that runs (tests/test_readme.py runs it).

    python docs/example_api.py [OUT_DIR]     # from a clone, with .venv active (or after `pip install -e .`)

Reads the bundled plume (frame 40) and its camera from the .blend, renders the exact
optical depth, fits a small proxy, renders its closed form, compares the two and
renders both again with the process pool.  Everything it writes goes to OUT_DIR
(default out/api_example/).
"""
import os
import sys

import numpy as np

import qnet_addon as q
from qnet_addon import integrators, metrics
from qnet_addon.io.blend import extract                          # a .blend's domain and camera (child process)
from qnet_addon.io.camera import CameraSpec                      # a bpy-free pinhole/ortho camera
from qnet_addon.io.mantaflow import DomainSpec, load_domain_volume
from qnet_addon.pool import render                               # multiprocessing, shared memory

HERE = os.path.dirname(os.path.abspath(__file__))
PLUME = os.path.join(HERE, os.pardir, "samples", "plume")


def main(out):
    os.makedirs(out, exist_ok=True)

    # 1. A smoke domain as Blender renders it: the cache, noise, adaptive box and the
    #    domain object's world matrix. extract() reads the .blend in a child process that
    #    has the bpy module; DomainSpec is plain data (its fields can also be set by hand:
    #    DomainSpec(cache_directory=..., matrix_world=..., mesh_bounds=...)).
    scene = extract(os.path.join(PLUME, "plume.blend"), frame=40)
    spec = DomainSpec.from_dict(scene["domain"])
    vol = load_domain_volume(spec, 40)                           # a q.Volume, cropped to the smoke
    vol.save(os.path.join(out, "plume.npz"))                     # keys: density, index_to_world
    vol = q.Volume.load(os.path.join(out, "plume.npz"))
    print("volume", vol.density.shape, "voxels", vol.density.size)

    # A grid of your own is a Volume too: float32 density[i, j, k] and a 4x4 index_to_world.
    blob = np.zeros((8, 8, 8), np.float32)
    blob[2:6, 2:6, 2:6] = 1.0
    small = q.Volume(blob, np.diag([0.1, 0.1, 0.1, 1.0]))

    # 2. Rays: from the .blend's camera (or CameraSpec.from_json("camera.json")), at 160x120.
    camera = CameraSpec.from_dict(scene["camera"]).with_resolution(160, 120)
    origins, directions, t_near, t_far = camera.rays()           # (H, W, 3), (H, W, 3), (H, W), (H, W)

    # 3. Exact optical depth (trilinear, what Blender renders; or interpolation="nearest").
    tau = q.march(vol, origins, directions, interpolation="trilinear", density_multiplier=1.0,
                  t_min=t_near, t_max=t_far)
    print("DDA tau max", round(float(tau.max()), 4))
    tau_small = q.march(small, np.array([[0.35, 0.35, -1.0]]), np.array([[0.0, 0.0, 1.0]]))
    print("through the blob", round(float(tau_small[0]), 4))     # 0.4 voxels of 0.1 m at density 1 (+ the ramps)

    # 4. A proxy: auto mode (bricks with their own unit counts, target 3 % of the peak), here
    #    capped at 10 s. Fixed sizes: q.fit(vol, neurons=512) (one net) or
    #    q.fit(vol, neurons=24, bricks=(4, 4, 4)).
    proxy = q.fit(vol, neurons="auto", bricks="auto", seconds=10, seed=0)
    tau_q = proxy.optical_depth(origins, directions, t_min=t_near, t_max=t_far)   # closed form
    proxy.save(os.path.join(out, "model.npz"))
    proxy = q.load_proxy(os.path.join(out, "model.npz"))
    print("proxy floats", proxy.n_floats(), "MRE(0.1)", round(metrics.mre(tau_q, tau, 0.1)[0], 4))
    print("T err p99", round(metrics.summary(tau_q, tau)["T_err_p99"], 4))

    # 5. The same through the integrator registry (method x backend) ...
    entry = integrators.get("dda")                               # the best backend here: numba, else numpy
    tau_r = entry.integrate(vol, origins, directions, t_min=t_near, t_max=t_far, interpolation="nearest")
    print("registry", entry.method, entry.backend, "nearest tau max", round(float(tau_r.max()), 4))

    # 6. ... and with the process pool (workers never import bpy).
    res = render(camera, {"dda", "qnet"}, volume=vol, proxy=proxy, workers=2, schedule="dynamic")
    assert np.array_equal(res.images["dda"], tau)                # the pool's DDA equals q.march bit for bit
    print("pool", sorted(res.images), f"{res.timings['wall_s']:.2f} s")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else os.path.join("out", "api_example"))
