"""The issue-9 "done means" fit: auto mode with only a target and a budget, on
volumes that are not in samples/, measured the way a user would see it.

    python bench/bench_auto.py SCENE.blend --frame 30 [--seconds 120] [--target 0.03]
                               [--resolution WxH] [--no-coarse-trial] [--out results.json]
    python bench/bench_auto.py VOLUME.npz --camera-json camera.json ...

Bake a fresh volume with Blender's Mantaflow first (noise on):
``blender -b --python tools/bake_smoke.py -- --out /tmp/s41 --seed 41 --noise 2``.

For the fit ``fit(vol, neurons="auto", bricks="auto", target_rmse=target x peak,
seconds)`` it prints: density RMSE over every voxel of the tight bounds as %
of the peak; floats against the grid's voxels; wall and CPU time of the fit
(and the machine's load average, since CPU time is what a loaded machine
cannot hide); render cost = the mean hidden units evaluated per camera ray
that crosses a brick (units summed over the bricks the ray crosses); and tau
over the scene camera against the exact trilinear DDA: MRE(0.1) and the
99th percentile of |exp(-tau) - exp(-tau_ref)| (qnet_addon.metrics.summary).
"""
import argparse
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from qnet_addon import metrics  # noqa: E402
from qnet_addon.fitting.train import _import_torch, fit  # noqa: E402
from qnet_addon.io.camera import CameraSpec  # noqa: E402
from qnet_addon.render import camera_rays, render_dda, render_qnet  # noqa: E402

sys.path.insert(0, HERE)
from bench_kernels import run_round_robin, sampled_work_units  # noqa: E402  (units per ray; round-robin timing)
import report  # noqa: E402  (the commit the results name)


def measure(proxy, vol, camera, resolution, fit_wall, fit_cpu):
    o, d, tn, tf = camera_rays(camera, resolution)
    u, every = sampled_work_units(proxy, o, d, tn, tf)
    # Frame times side by side on one core (round robin, min of 5 after a warm-up): the exact
    # trilinear DDA, the nearest DDA and the proxy's default (compiled) backend.
    import numba
    numba.set_num_threads(1)
    cases = [{"name": name, "fn": fn} for name, fn in (
        ("dda_trilinear", lambda: render_dda(vol, camera, "trilinear", resolution=resolution)),
        ("dda_nearest", lambda: render_dda(vol, camera, "nearest", resolution=resolution)),
        ("qnet", lambda: render_qnet(proxy, camera, resolution=resolution)))]
    run_round_robin(cases, 5)
    frame_s = {c["name"]: c["wall_min"] for c in cases}
    tau_ref, _ = render_dda(vol, camera, "trilinear", resolution=resolution)
    tau_near, _ = render_dda(vol, camera, "nearest", resolution=resolution)
    tau_q, qinfo = render_qnet(proxy, camera, resolution=resolution)
    m = metrics.summary(tau_q, tau_ref)
    m_near = metrics.summary(tau_near, tau_ref)   # the nearest DDA's own distance from the exact one
    t = proxy.meta["training"]
    peak = float(t["max_density"])
    return dict(rmse_pct_peak=100 * t["rmse"] / peak, target_pct_peak=100 * proxy.meta["target_rmse"] / peak,
                target_met=proxy.meta["target_met"], floats=proxy.n_floats(), voxels=int(vol.density.size),
                compression=vol.density.size / proxy.n_floats(), nets=len(proxy.nets),
                render_cost_camera=float(u[u > 0].mean()) if (u > 0).any() else 0.0, units_counted_on_every=every,
                render_cost_axis=proxy.meta.get("render_cost"), fit_wall_s=fit_wall, fit_cpu_s=fit_cpu,
                loadavg_1min=os.getloadavg()[0], mre_0_1=m["mre_0.1"], T_err_p99=m["T_err_p99"],
                qnet_render_s=qinfo["qnet_s"], qnet_backend=qinfo["backend"], frame_s_1core=frame_s,
                speedup_vs_exact_dda=frame_s["dda_trilinear"] / frame_s["qnet"],
                speedup_vs_nearest_dda=frame_s["dda_nearest"] / frame_s["qnet"],
                nearest_mre_0_1=m_near["mre_0.1"], nearest_T_err_p99=m_near["T_err_p99"], units_hist={str(k): int(v) for k, v in
                                                           zip(*np.unique(proxy.hidden, return_counts=True))})


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("input")
    ap.add_argument("--frame", type=int)
    ap.add_argument("--camera-json")
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--target", type=float, default=0.03, help="target RMSE as a fraction of the peak")
    ap.add_argument("--resolution", default=None, help="WxH (default: the camera's own size)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-coarse-trial", action="store_true",
                    help="keep the first search's lattice (fit(coarse_trial=False)), for a side-by-side")
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    from qnet_addon.cli import load_input
    vol, cam, _ = load_input(a.input, a.frame)
    camera = CameraSpec.from_json(a.camera_json) if a.camera_json else CameraSpec.from_dict(cam)
    res = tuple(int(v) for v in a.resolution.split("x")) if a.resolution else tuple(camera.image_size())
    _import_torch()
    peak = float(np.max(vol.density))
    load0 = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), time.process_time()
    p = fit(vol, neurons="auto", bricks="auto", seconds=a.seconds, target_rmse=a.target * peak, seed=a.seed,
            coarse_trial=not a.no_coarse_trial)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    r = measure(p, vol, camera, res, wall, cpu)
    r.update(input=a.input, frame=a.frame, resolution=list(res), commit=report.commit(), seconds_budget=a.seconds,
             loadavg_at_start=load0, coarse_trial_allowed=not a.no_coarse_trial,
             **{k: p.meta["auto_search"].get(k) for k in ("brick_edge", "kernel_cost", "stopped", "coarse_trial")},
             rounds=p.meta["auto_search"]["rounds"])
    print(json.dumps({k: v for k, v in r.items() if k != "rounds"}, indent=1))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(r, f, indent=1)


if __name__ == "__main__":
    main()
