"""A warm-started frame range against one cold frame (issue 9, item 5).

    python bench/bench_sequence.py SCENE.blend --frames 30-39 [--seconds 30] [--out results.json]

1. Cold: the first frame, auto mode, target 3 % of its peak, --seconds.  Its
   reached RMSE (as % of peak) is E.
2. Warm: every frame of the range, auto mode with the target E % of each
   frame's peak and the same budget, each warm-started from the previous
   frame's proxy (the first from the cold fit's): what ``fit --frames`` does.
It prints per frame the fit time, the reached error and whether it met E, and
the sequence's total time against the cold frame's (done means: <= 4x).
3. With ``--cold-each``: every frame fitted cold as well, with the same target
   and budget: what the warm start saves frame by frame (later frames can be
   harder than the first, so step 2's ratio alone does not say that).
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

sys.path.insert(0, HERE)
import report  # noqa: E402  (the commit the results name)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("input")
    ap.add_argument("--frames", required=True)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--target", type=float, default=0.03)
    ap.add_argument("--cold-each", action="store_true", help="also fit every frame cold, for comparison")
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    from qnet_addon.cli import _frame_range
    from qnet_addon.io.blend import extract
    from qnet_addon.io.mantaflow import DomainSpec, load_domain_volume
    frames = _frame_range(a.frames)
    spec = DomainSpec.from_dict(extract(a.input, frame=frames[0])["domain"])
    vols = {f: load_domain_volume(spec, f) for f in frames}
    _import_torch()
    v0 = vols[frames[0]]
    t0, c0 = time.perf_counter(), time.process_time()
    cold = fit(v0, neurons="auto", bricks="auto", seconds=a.seconds, target_rmse=a.target * float(v0.density.max()))
    cold_s, cold_cpu = time.perf_counter() - t0, time.process_time() - c0
    e = cold.meta["training"]["rmse_rel"]
    print(f"cold frame {frames[0]}: {100 * e:.2f} % of peak in {cold_s:.1f} s (cpu {cold_cpu:.1f} s), "
          f"{cold.n_floats()} floats, load {os.getloadavg()[0]:.1f}", flush=True)
    rows, warm = [], cold
    t_all, c_all = time.perf_counter(), time.process_time()
    for f in frames:
        v = vols[f]
        peak = float(v.density.max())
        t, c = time.perf_counter(), time.process_time()
        p = fit(v, neurons="auto", bricks="auto", seconds=a.seconds, target_rmse=e * peak, warm_start=warm)
        row = dict(frame=f, seconds=time.perf_counter() - t, cpu=time.process_time() - c,
                   rmse_pct_peak=100 * p.meta["training"]["rmse_rel"], met=p.meta["target_met"],
                   floats=p.n_floats(), voxels=int(v.density.size), render_cost=p.meta["render_cost"],
                   stopped=(p.meta.get("auto_search") or {}).get("stopped"))
        rows.append(row)
        print(f"warm frame {f}: {row['rmse_pct_peak']:.2f} % (target {100 * e:.2f} %, met {row['met']}) in "
              f"{row['seconds']:.1f} s (cpu {row['cpu']:.1f} s), {row['floats']} floats, cost {row['render_cost']:.0f}",
              flush=True)
        warm = p
    total, total_cpu = time.perf_counter() - t_all, time.process_time() - c_all
    mean_cost = float(np.mean([r["render_cost"] for r in rows]))
    print(f"sequence of {len(frames)} frames: {total:.1f} s = {total / cold_s:.2f} x the cold frame "
          f"(cpu {total_cpu:.1f} s = {total_cpu / max(cold_cpu, 1e-9):.2f} x); frames meeting {100 * e:.2f} %: "
          f"{sum(r['met'] for r in rows)}/{len(rows)}; mean units per ray {mean_cost:.1f}; "
          f"load {os.getloadavg()[0]:.1f}")
    cold_rows = []
    for f in frames if a.cold_each else ():
        v = vols[f]
        t = time.perf_counter()
        p = fit(v, neurons="auto", bricks="auto", seconds=a.seconds, target_rmse=e * float(v.density.max()))
        cold_rows.append(dict(frame=f, seconds=time.perf_counter() - t,
                              rmse_pct_peak=100 * p.meta["training"]["rmse_rel"], met=p.meta["target_met"],
                              floats=p.n_floats(), render_cost=p.meta["render_cost"]))
        print(f"cold frame {f}: {cold_rows[-1]['rmse_pct_peak']:.2f} % (met {cold_rows[-1]['met']}) in "
              f"{cold_rows[-1]['seconds']:.1f} s, cost {cold_rows[-1]['render_cost']:.0f}", flush=True)
    cold_total = sum(r["seconds"] for r in cold_rows)
    if cold_rows:
        print(f"every frame cold: {cold_total:.1f} s, {sum(r['met'] for r in cold_rows)}/{len(cold_rows)} met, "
              f"mean units per ray {np.mean([r['render_cost'] for r in cold_rows]):.1f}; "
              f"warm / cold = {total / cold_total:.2f}")
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(dict(cold=dict(frame=frames[0], seconds=cold_s, cpu=cold_cpu, rmse_pct_peak=100 * e,
                                     floats=cold.n_floats()), frames=rows, total_seconds=total,
                           ratio=total / cold_s, mean_render_cost=mean_cost,
                           cold_each=cold_rows or None,
                           cold_each_total_seconds=cold_total if cold_rows else None,
                           warm_over_cold_each=total / cold_total if cold_rows else None,
                           loadavg=os.getloadavg(), commit=report.commit(), input=a.input,
                           seconds_budget=a.seconds), fh, indent=1)


if __name__ == "__main__":
    main()
