"""An auto fit on one torch thread against the same fit on several, side by side in one process.

    python bench/bench_fit_threads.py SCENE.blend --frame 21 [--threads 1,2] [--seconds 120]
                                      [--target 0.03] [--repeats 2] [--out results.json]
    python bench/bench_fit_threads.py VOLUME.npz ...

The fitter trains a round's brick batches side by side, one per torch thread
(``qnet_addon.fitting.train._parallel``).  This runs ``fit(vol, neurons="auto",
bricks="auto", target_rmse=target x peak, seconds)`` with ``torch.set_num_threads(n)``
for each n in ``--threads``, round robin ``--repeats`` times, and prints per run the wall
and CPU time, the reached RMSE (% of peak), the rounds and the stop rule; then the
speed-up of each thread count against the first (min wall over the repeats).  A fit
that meets its target early is the clean case: the same search, only faster.  Where
the float cap binds, the search stops on a pace test, so more threads can also buy a
lower error in the same budget.
"""
import argparse
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from qnet_addon.fitting.train import _import_torch, fit  # noqa: E402
from qnet_addon.io.volume import atomic_write  # noqa: E402

sys.path.insert(0, HERE)
import report  # noqa: E402  (the commit and the machine the results name)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("input")
    ap.add_argument("--frame", type=int)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--target", type=float, default=0.03, help="target RMSE as a fraction of the peak")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    from qnet_addon.cli import load_input
    vol, _, _ = load_input(a.input, a.frame)
    threads = [int(t) for t in a.threads.split(",")]
    torch = _import_torch()
    saved = torch.get_num_threads()
    peak = float(np.max(vol.density))
    runs = []
    try:
        for rep in range(a.repeats):
            for n in threads:
                torch.set_num_threads(n)
                t, c = time.perf_counter(), time.process_time()
                p = fit(vol, neurons="auto", bricks="auto", seconds=a.seconds, target_rmse=a.target * peak,
                        seed=a.seed)
                s = p.meta["auto_search"]
                r = dict(threads=n, repeat=rep, wall_s=time.perf_counter() - t, cpu_s=time.process_time() - c,
                         rmse_pct_peak=100 * p.meta["training"]["rmse_rel"], target_met=p.meta["target_met"],
                         stopped=s["stopped"], rounds=len(s["rounds"]), floats=p.n_floats(),
                         render_cost=p.meta["render_cost"], load=os.getloadavg()[0])
                runs.append(r)
                print(f"{n} thread(s), run {rep + 1}: {r['wall_s']:.1f} s wall, {r['cpu_s']:.1f} s CPU, "
                      f"{r['rmse_pct_peak']:.2f} % ({r['stopped']}), {r['rounds']} rounds, load {r['load']:.1f}",
                      flush=True)
    finally:
        torch.set_num_threads(saved)
    best = {n: min(r["wall_s"] for r in runs if r["threads"] == n) for n in threads}
    speedup = {str(n): best[threads[0]] / best[n] for n in threads}
    for n in threads:
        print(f"{n} thread(s): best {best[n]:.1f} s, {speedup[str(n)]:.2f}x the {threads[0]}-thread fit")
    if a.out:
        doc = dict(input=a.input, frame=a.frame, seconds_budget=a.seconds, target=a.target, seed=a.seed,
                   runs=runs, best_wall_s={str(k): v for k, v in best.items()}, speedup=speedup,
                   commit=report.commit(), machine=report.machine_info())
        text = json.dumps(doc, indent=1)
        atomic_write(a.out, lambda f: f.write(text.encode("utf-8")))


if __name__ == "__main__":
    main()
