"""Benchmark the proxy fit: optimiser/dtype comparison and the "done means" fits.

    python bench/bench_fit.py --volume samples/plume/plume.blend --out results.json
    python bench/bench_fit.py --volume vol.npz --cloud samples/cloud/cloud.blend --compare-seconds 30

--volume takes a .blend (smoke domain, at the frame with the most smoke from
the sample's scene.json unless --frame is given), a .vdb or a volume .npz
(keys density + index_to_world, or density + matrix_world as in samples/*/).

1. Method comparison: every method in qnet_addon.fitting.train.METHODS with the SAME
   time budget, seed and volume, in single-net mode (--single-neurons) and in
   bricked mode (--bricks, --brick-neurons), float32; then float32 vs float64
   for the two best methods of each mode.
2. Cancel latency: a fit is cancelled from another thread after --cancel-after s.
3. Done means: a single net with --done-neurons (<= 512) neurons, and a bricked
   proxy, each with --fit-seconds, on --volume and on --cloud.
4. With --auto: neurons="auto", bricks="auto" at --auto-target x max density.
Errors are over every voxel centre of the tight bounds, in density units,
evaluated in float64 (proxy.meta["training"]).
"""
import argparse
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from qnet_addon import Volume  # noqa: E402
from qnet_addon.fitting.train import METHODS, fit  # noqa: E402


def load(path, frame=None):
    ext = os.path.splitext(path)[1].lower()
    if ext == ".npz":
        with np.load(path) as z:
            if "index_to_world" in z.files:
                return Volume(z["density"], z["index_to_world"]), {"path": path}
            return Volume(z["density"], np.eye(4)), {"path": path, "note": "identity matrix (fit is index-space)"}
    if ext == ".blend" and frame is None:
        scene = os.path.join(os.path.dirname(path), "scene.json")
        if os.path.exists(scene):
            with open(scene) as f:
                frame = json.load(f).get("frame_most_smoke")
    from qnet_addon.cli import load_input
    vol, _, info = load_input(path, frame=frame)
    return vol, dict(info, path=path)


def row(tag, proxy, wall):
    m = proxy.meta
    t = m["training"]
    return dict(tag=tag, method=m["method"], dtype=m["dtype"], neurons=m["neurons"], bricks=m["bricks"],
                nets=len(proxy.nets), rmse=t["rmse"], mse=t["mse"], max_abs=t["max_abs"], rmse_rel=t["rmse_rel"],
                floats=proxy.n_floats(), voxel_floats=m["voxel_floats"],
                compression=m["voxel_floats"] / proxy.n_floats(), iterations=m["iterations"],
                seconds=m["seconds"], wall=wall, samples=m["train_samples"],
                mse_dissertation_units=t["mse"] * (0.8 / t["max_density"]) ** 2)


def show(r):
    print(f"{r['tag']:<22} {r['method']:<9} {r['dtype']:<8} H={r['neurons']:<4} bricks={'x'.join(map(str, r['bricks'])):<6} "
          f"nets={r['nets']:<3} rmse={r['rmse']:.4f} ({100 * r['rmse_rel']:.2f}% of max) mse={r['mse']:.5f} "
          f"max={r['max_abs']:.3f} floats={r['floats']} ({r['compression']:.1f}x fewer) it={r['iterations']} "
          f"t={r['wall']:.1f}s", flush=True)


def run(tag, vol, results, out, **kw):
    t = time.perf_counter()
    p = fit(vol, **kw)
    r = row(tag, p, time.perf_counter() - t)
    r["kwargs"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in kw.items()}
    results["runs"].append(r)
    show(r)
    if out:
        with open(out, "w") as f:
            json.dump(results, f, indent=1)
    return r


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--volume", default=os.path.join(os.path.dirname(HERE), "samples", "plume", "plume.blend"))
    ap.add_argument("--frame", type=int, default=None)
    ap.add_argument("--cloud", default=os.path.join(os.path.dirname(HERE), "samples", "cloud", "cloud.blend"))
    ap.add_argument("--out", default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2,
                    help="torch intra-op threads (on the shared 2-core box 1 measured faster than 2)")
    ap.add_argument("--compare-seconds", type=float, default=30.0)
    ap.add_argument("--single-neurons", type=int, default=256)
    ap.add_argument("--bricks", type=int, nargs=3, default=(4, 4, 4))
    ap.add_argument("--brick-neurons", type=int, default=24)
    ap.add_argument("--fit-seconds", type=float, default=110.0)
    ap.add_argument("--done-neurons", type=int, default=512)
    ap.add_argument("--skip-compare", action="store_true")
    ap.add_argument("--skip-done", action="store_true")
    ap.add_argument("--skip-cancel", action="store_true")
    ap.add_argument("--auto", action="store_true", help="also run neurons='auto', bricks='auto'")
    ap.add_argument("--auto-target", type=float, default=0.03, help="auto target RMSE as a fraction of the max")
    ap.add_argument("--cancel-after", type=float, default=5.0)
    ap.add_argument("--methods", nargs="*", default=list(METHODS))
    a = ap.parse_args(argv)

    import torch
    torch.set_num_threads(a.threads)
    vol, info = load(a.volume, a.frame)
    tight = vol.cropped()
    results = dict(volume=info, shape=list(vol.shape), tight_shape=list(tight.shape),
                   max_density=float(vol.density.max()), torch=torch.__version__, threads=a.threads,
                   seed=a.seed, runs=[])
    print(f"volume {info} shape {vol.shape} tight {tight.shape} ({tight.density.size} voxels) max {vol.density.max():.4f}")
    bricks = tuple(a.bricks)
    if not a.skip_compare:
        print(f"\n== method comparison, {a.compare_seconds:.0f} s each, seed {a.seed}, float32 ==")
        for mode, nk in (("single", dict(neurons=a.single_neurons, bricks=None)),
                         ("bricked", dict(neurons=a.brick_neurons, bricks=bricks))):
            rows = []
            for m in a.methods:
                rows.append(run(f"compare-{mode}", vol, results, a.out, method=m, dtype="float32",
                                seconds=a.compare_seconds, seed=a.seed, **nk))
            best = sorted(rows, key=lambda r: r["rmse"])[:2]
            for r in best:
                run(f"dtype-{mode}", vol, results, a.out, method=r["method"], dtype="float64",
                    seconds=a.compare_seconds, seed=a.seed, **nk)
    if not a.skip_cancel:
        import threading
        from qnet_addon.fitting.train import FitCancelled
        print("\n== cancel latency (single net, done-neurons, default method) ==")
        ev = threading.Event()
        stamp = {}

        def set_later():
            time.sleep(a.cancel_after)
            stamp["set"] = time.perf_counter()
            ev.set()

        threading.Thread(target=set_later, daemon=True).start()
        try:
            fit(vol, neurons=a.done_neurons, seconds=60, seed=a.seed, cancel=ev)
            lat = None
        except FitCancelled:
            lat = time.perf_counter() - stamp["set"]
        results["cancel_latency_s"] = lat
        print(f"cancel set after {a.cancel_after:.1f} s; FitCancelled raised {lat:.3f} s later" if lat is not None
              else "fit finished before the cancel")
    if not a.skip_done:
        print(f"\n== done means, {a.fit_seconds:.0f} s budget each (default method/dtype) ==")
        cloud = None
        if a.cloud and os.path.exists(a.cloud):
            cloud, cinfo = load(a.cloud)
            results["cloud"] = dict(cinfo, shape=list(cloud.shape), tight_shape=list(cloud.cropped().shape),
                                    max_density=float(cloud.density.max()))
        for name, v in (("plume", vol), ("cloud", cloud)):
            if v is None:
                continue
            run(f"done-{name}-single", v, results, a.out, neurons=a.done_neurons, seconds=a.fit_seconds, seed=a.seed)
            run(f"done-{name}-bricked", v, results, a.out, neurons=a.brick_neurons, bricks=bricks,
                seconds=a.fit_seconds, seed=a.seed)
    if a.auto:
        print(f"\n== auto search: target RMSE {100 * a.auto_target:.1f}% of max, {a.fit_seconds:.0f} s budget ==")
        vols = [("plume", vol)]
        if a.cloud and os.path.exists(a.cloud):
            vols.append(("cloud", load(a.cloud)[0]))
        for name, v in vols:
            target = a.auto_target * float(v.density.max())
            t = time.perf_counter()
            p = fit(v, neurons="auto", bricks="auto", target_rmse=target, seconds=a.fit_seconds, seed=a.seed)
            r = row(f"auto-{name}", p, time.perf_counter() - t)
            r["auto_search"] = p.meta["auto_search"]
            r["target_met"] = p.meta["target_met"]
            results["runs"].append(r)
            show(r)
            for c in p.meta["auto_search"]["tried"]:
                print(f"    tried bricks={'x'.join(map(str, c['bricks']))} H={c['neurons']:<4} cost={c['render_cost']:.1f} "
                      f"floats={c['floats']} rmse={c['rmse']:.4f} met={c['met']} ({c['seconds']:.1f} s)")
    print("\n== summary ==")
    for r in results["runs"]:
        show(r)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(results, f, indent=1)
        print("wrote", a.out)


if __name__ == "__main__":
    main()
