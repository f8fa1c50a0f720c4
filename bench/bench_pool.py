"""Benchmark of the multiprocessing render pool (qnet_addon.pool) on the plume sample.

    .venv/bin/python bench/bench_pool.py [--out bench/results/pool.json] [--resolution 1280x960]
                                          [--repeats 3] [--quick]

Measured in ONE process run, configurations interleaved repeat by repeat, medians reported:

1. workers: 1 vs 2 (dynamic schedule, spawn, trilinear DDA), plus the in-process
   ``render_dda`` (numba, all threads) as a reference; ``wall_s`` includes process
   start-up (spawn: a fresh interpreter, numpy, numba and kernel load per worker) and
   teardown.  The ``_sync`` runs make the workers wait at their first chunk until all
   are there (``worker_init``: bench/pool_sync.py), so their ``render_s`` is the pure
   parallel phase.
2. static vs dynamic with the volume in a corner of a wider frame (shorter lens and
   shift), so that the static split leaves one worker almost idle.
   ``dda_pool_reusedN``: a :class:`RenderPool` of N workers started once and reused
   (no start-up in ``wall_s``), the way an interactive caller would use it.
3. chunk sizes (dynamic, 2 workers, corner camera).
4. Q-Net closed form through the pool (a random-weight H=32 proxy on the plume's box:
   a timing stand-in, not a fit), 1 vs 2 workers.

``cpu_bound_speedup_estimate_*`` divides the CPU seconds of the 1-worker run by the
largest per-worker CPU seconds of the 2-worker run: the speedup two free cores would
give.  On a machine shared with other jobs ``cpu/busy`` (CPU time over wall time
inside the workers) falls below 1 and the wall-clock speedups shrink accordingly;
``machine_parallelism_numba_threads`` (in-process numba, 1 thread vs all) shows how
much parallelism the machine offered during the run.

Every image is also checked bit for bit against the single-process result.
Timings on a shared machine are noisy; compare figures from the same run only.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import statistics
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

from qnet_addon import pool  # noqa: E402
from qnet_addon.io.camera import CameraSpec  # noqa: E402
from qnet_addon.cli import load_input  # noqa: E402
from qnet_addon.proxy import Net, Proxy  # noqa: E402
from qnet_addon.render import render_dda  # noqa: E402

SAMPLE = os.path.join(ROOT, "samples", "plume", "plume.blend")


def _res(text):
    w, h = text.lower().split("x")
    return int(w), int(h)


def med(xs):
    return float(statistics.median(xs))


def corner_camera(camera: CameraSpec) -> CameraSpec:
    """The sample camera with a wider view and the volume shifted towards the top-left corner."""
    d = camera.to_dict()
    d.update(lens=camera.lens * 0.45, shift_x=0.3, shift_y=-0.22)
    return CameraSpec.from_dict(d)


def random_proxy(volume, hidden=32, seed=0):
    rng = np.random.default_rng(seed)
    n = np.array(volume.shape, float)
    net = Net(rng.normal(size=(hidden, 3)) * 2.0, rng.normal(size=hidden), rng.normal(size=hidden) * 0.1, 0.1,
              np.full(3, -0.5), n - 0.5)
    return Proxy(volume.index_to_world, volume.shape, [net], meta={"note": "random weights, timing only"})


def run(label, rows, fn=pool.render, **kw):
    r = fn(**kw)
    row = {"config": label, "wall_s": r.timings["wall_s"], "setup_s": r.timings["setup_s"],
           "worker_cpu_s": r.timings["worker_cpu_s"],
           "render_s": r.timings["render_s"], "workers": r.workers, "schedule": r.schedule, "chunk": r.chunk,
           "method_s": r.timings["method_s"], "worker_busy_s": r.timings["worker_busy_s"],
           "chunks_per_worker": r.stats["chunks_per_worker"], "pixels_per_worker": r.stats["pixels_per_worker"]}
    rows.setdefault(label, []).append(row)
    return r


def summarise(rows):
    out = {}
    for label, rs in rows.items():
        out[label] = {
            "repeats": len(rs),
            "wall_s_median": med([r["wall_s"] for r in rs]),
            "render_s_median": med([r["render_s"] for r in rs]),
            "setup_s_median": med([r["setup_s"] for r in rs]),
            "wall_s_all": [r["wall_s"] for r in rs],
            "render_s_all": [r["render_s"] for r in rs],
            "workers": rs[0]["workers"], "schedule": rs[0]["schedule"], "chunk": rs[0]["chunk"],
            "worker_busy_s_last": rs[-1]["worker_busy_s"],
            "worker_cpu_s_last": rs[-1]["worker_cpu_s"],
            "cpu_share_median": med([sum(r["worker_cpu_s"]) / max(1e-9, sum(r["worker_busy_s"])) for r in rs]),
            "cpu_total_s_median": med([sum(r["worker_cpu_s"]) for r in rs]),
            "cpu_max_worker_s_median": med([max(r["worker_cpu_s"]) for r in rs]),
            "chunks_per_worker_last": rs[-1]["chunks_per_worker"],
            "pixels_per_worker_last": rs[-1]["pixels_per_worker"],
        }
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(ROOT, "bench", "results", "pool.json"))
    ap.add_argument("--resolution", type=_res, default=(1280, 960))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="small image, one repeat (smoke test)")
    args = ap.parse_args(argv)
    if args.quick:
        args.resolution, args.repeats = (160, 120), 1
    W, H = args.resolution
    t0 = time.perf_counter()
    volume, cam_dict, info = load_input(SAMPLE, frame=40)
    camera = CameraSpec.from_dict(cam_dict).with_resolution(W, H)
    corner = corner_camera(camera)
    proxy = random_proxy(volume)
    print(f"plume frame 40: grid {volume.shape}, {W}x{H} = {W * H} rays, cpu_count {os.cpu_count()}, "
          f"loaded in {time.perf_counter() - t0:.1f} s", flush=True)

    # References (single process) and warm numba caches.
    t = time.perf_counter()
    ref, ref_info = render_dda(volume, camera, "trilinear")
    ref_s = time.perf_counter() - t
    ref_corner, corner_info = render_dda(volume, corner, "trilinear")
    qref = pool.qnet_reference(proxy, camera.with_resolution(max(1, W // 2), max(1, H // 2)))
    hit = ref_corner > 0
    top, left = hit[: H // 2].sum() / max(1, hit.sum()), hit[:, : W // 2].sum() / max(1, hit.sum())
    print(f"frame coverage: default camera {ref_info['rays_hit'] / (W * H):.1%} of rays hit the volume, "
          f"corner camera {corner_info['rays_hit'] / (W * H):.1%} (of those {top:.0%} in the top half, "
          f"{left:.0%} in the left half)", flush=True)

    rows, inproc, inproc1 = {}, [], []
    load_start = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    try:
        import numba
    except ImportError:
        numba = None
    mismatches = []

    def check(label, got, want):
        if not np.array_equal(got, want):
            mismatches.append(label)

    base = dict(methods="dda", volume=volume, interpolation="trilinear")
    qcam = camera.with_resolution(max(1, W // 2), max(1, H // 2))
    # Persistent pools: start-up paid once (warmed by one render each), then reused.
    pools = {nw: pool.RenderPool(workers=nw) for nw in (1, 2)}
    for rp in pools.values():
        rp.render(camera, "dda", volume=volume, resolution=(64, 48), chunk=64)  # every worker warm
    for rep in range(args.repeats):
        print(f"repeat {rep + 1}/{args.repeats}", flush=True)
        t = time.perf_counter()
        render_dda(volume, camera, "trilinear")
        inproc.append(time.perf_counter() - t)
        if numba is not None:  # the machine's parallelism right now: numba on 1 thread vs all
            numba.set_num_threads(1)
            t = time.perf_counter()
            render_dda(volume, camera, "trilinear")
            inproc1.append(time.perf_counter() - t)
            numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        for nw in (1, 2):
            r = run(f"dda_workers{nw}", rows, camera=camera, workers=nw, **base)
            check(f"dda_workers{nw}", r.images["dda"], ref)
        for nw in (1, 2):
            r = run(f"dda_pool_reused{nw}", rows, fn=pools[nw].render, camera=camera, **base)
            check(f"dda_pool_reused{nw}", r.images["dda"], ref)
        for nw in (1, 2):  # workers wait until all are up: render_s is the pure parallel phase
            together = multiprocessing.get_context("spawn").Barrier(nw)
            r = run(f"dda_workers{nw}_sync", rows, camera=camera, workers=nw,
                    worker_init="bench.pool_sync:start_together", worker_init_args=(together,), **base)
            check(f"dda_workers{nw}_sync", r.images["dda"], ref)
        for sched in ("static", "dynamic"):
            r = run(f"corner_{sched}", rows, camera=corner, workers=2, schedule=sched, **base)
            check(f"corner_{sched}", r.images["dda"], ref_corner)
        for ch in (256, 1024, 4096, 16384, 65536):
            r = run(f"corner_chunk{ch}", rows, camera=corner, workers=2, chunk=ch, **base)
            check(f"corner_chunk{ch}", r.images["dda"], ref_corner)
        for nw in (1, 2):
            r = run(f"qnet_workers{nw}", rows, camera=qcam, methods="qnet", proxy=proxy, workers=nw)
            check(f"qnet_workers{nw}", r.images["qnet"], qref)

    for rp in pools.values():
        rp.close()
    summary = summarise(rows)

    def ratio(a, b, key):
        return summary[a][key] / summary[b][key]

    def cpu_estimate(one, two):
        """Speedup if every worker had a core of its own: 1-worker CPU s / slowest 2-worker CPU s."""
        a = med([sum(r["worker_cpu_s"]) for r in rows[one]])
        b = med([max(r["worker_cpu_s"]) for r in rows[two]])
        return a / b if b > 0 else None

    figures = {
        "speedup_2_workers_wall": ratio("dda_workers1", "dda_workers2", "wall_s_median"),
        "speedup_2_workers_pool_reused_wall": ratio("dda_pool_reused1", "dda_pool_reused2", "wall_s_median"),
        "speedup_2_workers_render_sync_start": ratio("dda_workers1_sync", "dda_workers2_sync",
                                                     "render_s_median"),
        "speedup_2_workers_wall_sync_start": ratio("dda_workers1_sync", "dda_workers2_sync", "wall_s_median"),
        "corner_static_over_dynamic_wall": ratio("corner_static", "corner_dynamic", "wall_s_median"),
        "corner_static_over_dynamic_render": ratio("corner_static", "corner_dynamic", "render_s_median"),
        "qnet_speedup_2_workers_wall": ratio("qnet_workers1", "qnet_workers2", "wall_s_median"),
        "qnet_speedup_2_workers_render": ratio("qnet_workers1", "qnet_workers2", "render_s_median"),
        "cpu_bound_speedup_estimate_dda": cpu_estimate("dda_pool_reused1", "dda_pool_reused2"),
        "cpu_bound_speedup_estimate_qnet": cpu_estimate("qnet_workers1", "qnet_workers2"),
        # Load balance without the machine's contention: the slowest worker's CPU seconds.
        "cpu_bound_static_over_dynamic_estimate": summary["corner_static"]["cpu_max_worker_s_median"]
        / summary["corner_dynamic"]["cpu_max_worker_s_median"],
        "inprocess_render_dda_s_median": med(inproc),
        "inprocess_render_dda_1thread_s_median": med(inproc1) if inproc1 else None,
        "machine_parallelism_numba_threads": med(inproc1) / med(inproc) if inproc1 else None,
    }
    result = {
        "benchmark": "pool", "sample": "plume frame 40", "resolution": [W, H], "rays": W * H,
        "grid": list(volume.shape), "repeats": args.repeats, "start_method": "spawn",
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                    "python": platform.python_version(),
                    "loadavg_at_start": load_start,
                    "loadavg_at_end": list(os.getloadavg()) if hasattr(os, "getloadavg") else None},
        "coverage": {"default_hit_fraction": ref_info["rays_hit"] / (W * H),
                     "corner_hit_fraction": corner_info["rays_hit"] / (W * H),
                     "corner_hits_in_top_half": float(top), "corner_hits_in_left_half": float(left)},
        "qnet": {"resolution": [qcam.image_size()[0], qcam.image_size()[1]], "hidden": 32,
                 "note": "random-weight proxy on the plume box, for timing only"},
        "first_render_dda_s": ref_s,
        "bitwise_equal_to_single_process": not mismatches, "mismatches": mismatches,
        "figures": figures, "configs": summary, "runs": rows,
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(result, fh, indent=1)
        fh.write("\n")

    print(f"\n{'config':22s} {'workers':>7s} {'chunk':>6s} {'wall s':>8s} {'render s':>9s} {'setup s':>8s} "
          f"{'cpu/busy':>8s} {'cpu sum':>8s} {'cpu max':>8s}  chunks/worker")
    for label, s in summary.items():
        print(f"{label:22s} {s['workers']:7d} {s['chunk']:6d} {s['wall_s_median']:8.3f} "
              f"{s['render_s_median']:9.3f} {s['setup_s_median']:8.3f} {s['cpu_share_median']:8.2f} "
              f"{s['cpu_total_s_median']:8.3f} {s['cpu_max_worker_s_median']:8.3f}  "
              f"{s['chunks_per_worker_last']}")
    print(f"{'in-process render_dda':22s} {'-':>7s} {'-':>6s} {med(inproc):8.3f}  (numba, all threads)")
    if inproc1:
        print(f"{'in-process, 1 thread':22s} {'-':>7s} {'-':>6s} {med(inproc1):8.3f}")
    for k, v in figures.items():
        print(f"{k:38s} {v:.3f}" if isinstance(v, float) else f"{k:38s} {v}")
    print(f"load average at start {load_start}, at end {result['machine']['loadavg_at_end']}")
    print(f"bit-for-bit equal to single-process images: {not mismatches} {mismatches or ''}")
    print(f"wrote {args.out}")
    return 0 if not mismatches else 1


if __name__ == "__main__":
    sys.exit(main())
