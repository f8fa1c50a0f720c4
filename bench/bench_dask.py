"""Frame sequences on Dask: wall time against workers and chunk length, measured and modelled.

    python bench/bench_dask.py [--blend samples/seq64/seq64.blend --frames 19-30] [--seconds 20]
                               [--target 0.03] [--chunks 12,6,4,3,2,1] [--out bench/results/dask_seq64.json]

What it runs, on this machine, each a fresh output folder (no resume), auto fits at the target
(a fraction of each frame's peak) within ``--seconds`` per frame, renders at the camera's size:

1. ``serial, 2 threads``: the same tasks in this process with 2 torch/numba threads (no Dask);
2. a local cluster of 1 worker process, one chain of all frames (the best chunk for one worker);
3. a local cluster of 2 worker processes, for every ``--chunks`` length.

From the runs it reads each frame's task times: the fit cold (the chunk-of-1 run) and warm from
the frame before (the one-chain run), and the render.  A list-scheduling model of Dask's
execution (fit chains per chunk, a render per frame after its fit, tasks started in submission
order on the first free worker, plus a per-task overhead fitted to the measured runs, plus the
client's serial writing and the bytes it receives at an assumed network speed) predicts the
measured runs, which checks it, and then the wall time for 4, 8 and more workers and machines at
every chunk length, and the chunk that minimises it.  Machines this model did not run on are
extrapolations: they assume the per-task times of this machine and a network of ``--gbps``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from qnet_addon.distributed import make_job, run_sequence  # noqa: E402
from qnet_addon.distributed.plan import chunks  # noqa: E402


def _frames(text):
    a, b = (int(v) for v in text.split("-"))
    return list(range(a, b + 1))


def _run(job, frames, chunk, workers=None, serial=False, cluster=None):
    import distributed

    out = tempfile.mkdtemp(prefix="qnet-bench-dask-")
    try:
        t0 = time.perf_counter()
        if serial:
            doc = run_sequence(job, frames, out, chunk=chunk, serial=True, quiet=True, resume=False)
        else:
            with distributed.Client(cluster) as client:
                doc = run_sequence(job, frames, out, chunk=chunk, client=client, quiet=True, resume=False)
        wall = time.perf_counter() - t0
    finally:
        shutil.rmtree(out, ignore_errors=True)
    rows = doc["frames"]
    ok = [r for r in rows if r["status"] == "fitted"]
    return {"workers": 1 if serial else workers, "serial": serial, "chunk": chunk, "wall_s": wall,
            "frames_met": sum(1 for r in ok if r.get("target_met")), "frames": len(rows),
            "worst_rmse_rel": max(r["rmse_rel"] for r in ok) if ok else None,
            "worst_tau_mre_0.1": max(r["render"]["tau_mre_0.1"] for r in ok) if ok else None,
            "worst_T_err_p99": max(r["render"]["T_err_p99"] for r in ok) if ok else None,
            "mean_units_per_ray": sum(r.get("render_cost") or 0 for r in ok) / max(len(ok), 1),
            "rows": [{k: r.get(k) for k in ("frame", "warm_started", "fit_seconds", "fit_task_s", "rmse_rel",
                                            "target_met", "floats", "voxels", "render_cost", "bytes", "worker")}
                     | {"render_task_s": r["render"]["task_s"], "qnet_ms": r["render"]["qnet_ms"],
                        "dda_ms": r["render"]["dda_ms"], "kernel_load_s": r["render"]["kernel_load_s"]}
                     for r in ok]}


def simulate(frames, chunk, workers, cold, warm, render, overhead, client_s, result_bytes, gbps):
    """Predicted wall seconds of a run (see the module docstring).  cold/warm/render: {frame: s}."""
    tasks = []                            # (priority, name, duration, deps)
    prio = 0
    for c in chunks(frames, chunk):
        prev = None
        for i, f in enumerate(c):
            tasks.append((prio, ("fit", f), (cold if i == 0 else warm)[f] + overhead, [prev] if prev else []))
            prio += 1
            tasks.append((prio, ("render", f), render[f] + overhead, [("fit", f)]))
            prio += 1
            prev = ("fit", f)
    done = {}
    free = [0.0] * int(workers)
    pending = sorted(tasks)
    while pending:
        w = min(range(len(free)), key=free.__getitem__)
        t = free[w]
        ready = [x for x in pending if all(d in done for d in x[3])]
        start_of = {x[1]: max([t] + [done[d] for d in x[3]]) for x in ready}
        soonest = min(start_of.values())
        now = [x for x in ready if start_of[x[1]] <= max(t, soonest)]
        task = min(now)                   # the first submitted among those that can start first
        s = start_of[task[1]]
        done[task[1]] = free[w] = s + task[2]
        pending.remove(task)
    # the client writes each frame as its render arrives, one at a time, and receives its bytes
    link = gbps * 1e9 / 8
    client = 0.0
    for f in sorted(frames, key=lambda f: done[("render", f)]):
        client = max(client, done[("render", f)]) + client_s + result_bytes[f] / link
    return max(client, max(done.values()))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--blend", default=os.path.join(ROOT, "samples", "seq64", "seq64.blend"))
    ap.add_argument("--frames", default="19-30")
    ap.add_argument("--seconds", type=float, default=20.0, help="fit budget per frame")
    ap.add_argument("--target", type=float, default=0.03, help="target density RMSE, fraction of each peak")
    ap.add_argument("--chunks", default="12,6,4,3,2,1")
    ap.add_argument("--resolution", default=None, help="WxH (default: the camera's)")
    ap.add_argument("--gbps", type=float, default=1.0, help="assumed network speed for the model")
    ap.add_argument("--out", default=os.path.join(ROOT, "bench", "results", "dask_seq64.json"))
    a = ap.parse_args(argv)
    import distributed

    from qnet_addon.io.blend import extract

    frames = _frames(a.frames)
    lengths = [int(v) for v in a.chunks.split(",")]
    scene = extract(a.blend, frame=frames[0])
    render = {"resolution": [int(v) for v in a.resolution.split("x")] if a.resolution else None}
    fit = dict(neurons="auto", bricks="auto", seconds=a.seconds, target_fraction=a.target, seed=0)
    job = make_job(scene["domain"], scene["camera"], fit, render, threads=1)
    job2 = make_job(scene["domain"], scene["camera"], fit, render, threads=2)
    runs = []

    def log(r):
        print(f"{'serial' if r['serial'] else str(r['workers']) + ' worker(s)'} chunk {r['chunk']}: "
              f"{r['wall_s']:.1f} s, {r['frames_met']}/{r['frames']} met, worst {100 * r['worst_rmse_rel']:.2f} %",
              file=sys.stderr, flush=True)

    runs.append(_run(job2, frames, len(frames), serial=True))
    log(runs[-1])
    starts = {}
    for workers, lens in ((1, [len(frames)]), (2, lengths)):
        t0 = time.perf_counter()
        with distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                      dashboard_address=":0", scheduler_port=0, silence_logs=50) as cluster:
            starts[workers] = time.perf_counter() - t0
            # one throw-away frame per worker loads torch and the kernels, as a long run's first minutes do
            _run(job, frames[:workers], 1, workers, cluster=cluster)
            for length in lens:
                runs.append(_run(job, frames, length, workers, cluster=cluster))
                log(runs[-1])

    def per_frame(run, key):
        return {r["frame"]: r[key] for r in run["rows"]}

    by = {(r["workers"], r["chunk"], r["serial"]): r for r in runs}
    one_chain, all_cold = by[(2, len(frames), False)], by[(2, 1, False)]
    cold = per_frame(all_cold, "fit_task_s")
    warm = per_frame(one_chain, "fit_task_s")
    warm[frames[0]] = cold[frames[0]]
    rend = {f: (per_frame(all_cold, "render_task_s")[f] + per_frame(one_chain, "render_task_s")[f]) / 2
            for f in frames}
    result_bytes = {r["frame"]: r["bytes"]["model"] + r["bytes"].get("images", 0) for r in one_chain["rows"]}
    from qnet_addon.distributed.frame_task import read_frame_files

    cache_bytes = {f: sum(len(v[2]) for k, v in read_frame_files(scene["domain"], f).items() if k != "origin")
                   for f in frames}
    measured = [r for r in runs if not r["serial"]]
    client_s = 0.01

    def fit_error(o):
        return sum((simulate(frames, r["chunk"], r["workers"], cold, warm, rend, o, client_s, result_bytes, 1e3)
                    - r["wall_s"]) ** 2 for r in measured)

    overhead = min((o / 100 for o in range(0, 101)), key=fit_error)     # 0 .. 1 s per task
    checks = [{"workers": r["workers"], "chunk": r["chunk"], "measured_s": r["wall_s"],
               "model_s": simulate(frames, r["chunk"], r["workers"], cold, warm, rend, overhead, client_s,
                                   result_bytes, 1e3)} for r in measured]
    for c in checks:
        c["model_error"] = c["model_s"] / c["measured_s"] - 1

    def best(n_frames, workers, gbps):
        fr = list(range(n_frames))
        # a longer shot: frame i costs what measured frame i mod 12 cost
        m = {i: frames[i % len(frames)] for i in fr}
        co, wa, re, rb = ({i: d[m[i]] for i in fr} for d in (cold, warm, rend, result_bytes))
        cands = sorted({1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, math.ceil(n_frames / workers)} | {n_frames})
        table = {L: simulate(fr, L, workers, co, wa, re, overhead, client_s, rb, gbps) for L in cands
                 if L <= n_frames}
        L = min(table, key=table.get)
        return {"workers": workers, "frames": n_frames, "best_chunk": L, "wall_s": table[L],
                "wall_s_by_chunk": {str(k): round(v, 2) for k, v in table.items()}}

    model = {"per_task_overhead_s": overhead, "client_write_s": client_s, "gbps": a.gbps,
             "checks_against_measured": checks,
             "chunk_12_frames": [best(len(frames), w, a.gbps) for w in (1, 2, 4, 8)],
             "shot_250_frames": [best(250, w, a.gbps) for w in (2, 4, 8, 16, 32, 64)]}
    w1 = by[(1, len(frames), False)]["wall_s"]
    w2 = min(r["wall_s"] for r in measured if r["workers"] == 2)
    w2_best = min((r for r in measured if r["workers"] == 2), key=lambda r: r["wall_s"])
    doc = {"bench": "dask sequence", "blend": os.path.relpath(a.blend, ROOT), "frames": frames,
           "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()},
           "settings": {"fit": fit, "render": render}, "cluster_start_s": starts, "runs": runs,
           "speedup_2_workers_vs_1": w1 / w2, "best_chunk_2_workers": w2_best["chunk"],
           "speedup_2_workers_vs_serial_2_threads": by[(1, len(frames), True)]["wall_s"] / w2,
           "per_frame": {"cold_fit_s": cold, "warm_fit_s": warm, "render_s": rend, "result_bytes": result_bytes,
                         "cache_bytes": cache_bytes},
           "model": model,
           "command": "python bench/bench_dask.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out, "w", encoding="utf-8") as f:
        json.dump(doc, f, indent=1)
    print(json.dumps({k: doc[k] for k in ("speedup_2_workers_vs_1", "best_chunk_2_workers",
                                          "speedup_2_workers_vs_serial_2_threads", "cluster_start_s")}, indent=1))
    for c in checks:
        print(f"model check: {c['workers']} worker(s) chunk {c['chunk']}: measured {c['measured_s']:.1f} s, "
              f"model {c['model_s']:.1f} s ({100 * c['model_error']:+.0f} %)")
    for b in model["chunk_12_frames"] + model["shot_250_frames"]:
        print(f"model: {b['frames']} frames on {b['workers']} workers: best chunk {b['best_chunk']}, "
              f"{b['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
