"""The variable-projection LM step with one of its switches off and on, side by side.

    python bench/bench_lm_step.py SCENE.blend --frame 21 [--iters 25] [--seconds 120]
                                  [--target 0.03] [--repeats 2] [--threads N] [--switch reuse|tiles]
                                  [--out results.json]
    python bench/bench_lm_step.py VOLUME.npz ...

``--switch reuse`` (the default): reusing the last projection (below).  ``--switch tiles``:
the trainer's products and steps in cache-sized tiles of bricks (``train.BLOCK_ELEMS``, on)
against one tile for the whole batch (off: batch-wide temporaries, as before the tiles), with
each run's user and system CPU time, since what the tiles save is page faults.

Every vp-lm step solves the output layer for its trial hidden layer (``_Trainer.project``):
the features S, the fit and the Gram matrix's Cholesky factor.  An accepted step's next
Gauss-Newton system needs exactly those, so with ``_Trainer.reuse_projection`` it takes
them instead of computing them again.  Round robin, ``--repeats`` times, in one process:

1. the LM steps alone: one trainer over auto's own grid (4-voxel bricks, corner samples) at
   ``--neurons`` units, ``--iters`` steps and no target, timed around ``_Trainer.run`` on
   one torch thread (as each batch of an auto round runs, side by side with the others): the
   time per step, and the two paths' error after the same number of steps;
2. an auto fit at ``--target`` x peak within ``--seconds``: time, reached RMSE, rounds and
   the stop rule.

It prints each run and the speed-ups (best wall time off / on).  On a shared machine the
steps are best compared over many short runs: ``--kinds steps --iters 8 --repeats 6``.
"""
import argparse
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from qnet_addon.fitting import train  # noqa: E402
from qnet_addon.io.volume import atomic_write  # noqa: E402

sys.path.insert(0, HERE)
import report  # noqa: E402  (the commit and the machine the results name)


def _problem(vol, target_rmse, seed):
    # the auto search's own problem for this target and the default float cap (its grid coarsened as there)
    return train._auto_problem(vol, "auto", target_rmse, train._float_cap(vol.density.size), train._net_floats(1),
                               True, None, seed)


def _cpu_split(t0):
    # user and system CPU seconds since os.times() t0
    t1 = os.times()
    return dict(user_s=t1.user - t0.user, sys_s=t1.system - t0.system)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("input")
    ap.add_argument("--frame", type=int)
    ap.add_argument("--iters", type=int, default=25)
    ap.add_argument("--neurons", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--target", type=float, default=0.03, help="auto fit: target RMSE as a fraction of the peak")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--threads", type=int, help="torch threads (default: torch's own)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kinds", default="steps,auto", help="which of the two to run (steps, auto)")
    ap.add_argument("--switch", default="reuse", choices=("reuse", "tiles"),
                    help="what is off and on: the projection's reuse, or the tiles")
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    from qnet_addon.cli import load_input
    kinds = [k for k in ("steps", "auto") if k in a.kinds.split(",")]
    if not kinds:
        ap.error("--kinds takes steps, auto or both, e.g. --kinds steps")
    vol, _, _ = load_input(a.input, a.frame)
    torch = train._import_torch()
    saved_threads, saved_reuse, saved_elems = torch.get_num_threads(), train._Trainer.reuse_projection, train.BLOCK_ELEMS
    if a.threads:
        torch.set_num_threads(a.threads)
    peak = float(np.max(vol.density))
    prob = _problem(vol, a.target * peak, a.seed)
    dev = torch.device("cpu")
    runs = []
    try:
        for rep in range(a.repeats):
            for kind in kinds:
                for reuse in (False, True):
                    if a.switch == "reuse":
                        train._Trainer.reuse_projection = reuse
                    else:           # off: one tile per batch (no batch is this big)
                        train.BLOCK_ELEMS = saved_elems if reuse else 1 << 50
                    t0 = os.times()
                    if kind == "steps":
                        threads = torch.get_num_threads()
                        torch.set_num_threads(1)
                        tr = train._Trainer(torch, prob, a.neurons, torch.float32, dev, a.seed,
                                            train._Clock(a.seconds, None, None))
                        t, c = time.perf_counter(), time.process_time()
                        tr.run("vp-lm", None, max_iter=a.iters)
                        wall, cpu = time.perf_counter() - t, time.process_time() - c
                        torch.set_num_threads(threads)
                        r = dict(kind=kind, reuse=reuse, repeat=rep, wall_s=wall, cpu_s=cpu, **_cpu_split(t0),
                                 ms_per_step=1e3 * wall / max(1, tr.iterations), bricks=tr.B,
                                 rmse_pct_peak=100 * tr.full_rmse(), iterations=int(tr.iterations),
                                 load=os.getloadavg()[0])
                        runs.append(r)
                        print(f"steps {a.switch} {'on ' if reuse else 'off'} run {rep + 1}: {wall:.2f} s wall, "
                              f"{cpu:.2f} s CPU ({r['sys_s']:.2f} s system), {r['ms_per_step']:.1f} ms per step over {tr.B} bricks, "
                              f"{r['rmse_pct_peak']:.3f} % after {tr.iterations} steps, load {r['load']:.1f}",
                              flush=True)
                        continue
                    t, c = time.perf_counter(), time.process_time()
                    p = train.fit(vol, neurons="auto", bricks="auto", seconds=a.seconds,
                                  target_rmse=a.target * peak, seed=a.seed)
                    r = dict(kind=kind, reuse=reuse, repeat=rep, wall_s=time.perf_counter() - t,
                             cpu_s=time.process_time() - c, **_cpu_split(t0), rmse_pct_peak=100 * p.meta["training"]["rmse_rel"],
                             iterations=int(p.meta["iterations"]), floats=p.n_floats(),
                             render_cost=p.meta["render_cost"], load=os.getloadavg()[0])
                    s = p.meta["auto_search"]
                    r.update(stopped=s["stopped"], rounds=len(s["rounds"]), target_met=p.meta["target_met"])
                    runs.append(r)
                    print(f"auto  {a.switch} {'on ' if reuse else 'off'} run {rep + 1}: {r['wall_s']:.2f} s wall, "
                          f"{r['cpu_s']:.2f} s CPU ({r['sys_s']:.2f} s system), {r['rmse_pct_peak']:.3f} %, {r['iterations']} LM steps "
                          f"({r['iterations'] / r['wall_s']:.0f} a second), {r['rounds']} rounds ({r['stopped']}), "
                          f"load {r['load']:.1f}", flush=True)
    finally:
        train._Trainer.reuse_projection = saved_reuse
        train.BLOCK_ELEMS = saved_elems
        torch.set_num_threads(saved_threads)
    best = {f"{k}/{'on' if u else 'off'}": min(r["wall_s"] for r in runs if r["kind"] == k and r["reuse"] == u)
            for k in kinds for u in (False, True)}
    speedup = {k: best[f"{k}/off"] / best[f"{k}/on"] for k in kinds}
    for k in kinds:
        print(f"{k}: best {best[k + '/off']:.2f} s off, {best[k + '/on']:.2f} s on: {speedup[k]:.2f}x")
    if a.out:
        doc = dict(input=a.input, frame=a.frame, switch=a.switch, iters=a.iters, neurons=a.neurons, bricks=len(prob.bricks),
                   seconds_budget=a.seconds, target=a.target, seed=a.seed, kinds=kinds, threads=torch.get_num_threads()
                   if not a.threads else a.threads, runs=runs, best_wall_s=best, speedup=speedup,
                   commit=report.commit(), machine=report.machine_info())
        text = json.dumps(doc, indent=1)
        atomic_write(a.out, lambda f: f.write(text.encode("utf-8")))


if __name__ == "__main__":
    main()
