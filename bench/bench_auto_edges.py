"""The auto mode's brick edge against the kernel's frame time, and the kernel cost model behind
the coarse-lattice trial (``train.kernel_cost``, ``train._coarse_trial``).

    python bench/bench_auto_edges.py smoke128:0.06:4,8,16 smoke256:0.06:4,16 [--seconds 120]
                                     [--out bench/results/issue10_auto_edges.json]

Each ``SAMPLE:TARGET:EDGES`` fits the auto mode (frame 40, ``target`` x the peak density,
``--seconds``, torch on every core) once per brick edge, with ``train.AUTO_BRICK_EDGE`` set to it and the coarse trial
off, so every edge is measured on its own.  Then, per sample, one core times the exact and the
nearest DDA and every fit's frame (the camera's own resolution) round robin, min of 5, and counts
each fit's work per axis ray (``train.walk_cost``: units, segments, lattice cells).  Last, least
squares over all fits: frame ms = a per sample + b (units + CELL_UNITS cells) + c segments,
which gives the segment's cost in units, c / b (``train.SEGMENT_UNITS``), and whether
``train.kernel_cost`` orders each sample's fits as their frame times do.
"""
import argparse
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from bench import bench_production as bp  # noqa: E402  (Rung: sample, camera rays, reference tau; round robin)
from bench import report  # noqa: E402
from bench.bench_kernels import sampled_work_units  # noqa: E402

from qnet_addon import fit, integrators, metrics  # noqa: E402
from qnet_addon.fitting import train  # noqa: E402


def lattice_work(p):
    """walk_cost and kernel_cost of a fitted lattice proxy."""
    edges, cell = p.lattice()
    shape = tuple(len(e) - 1 for e in edges)
    u = np.zeros(int(np.prod(shape)))
    u[cell] = [n.hidden for n in p.nets]
    u = u.reshape(shape)
    return dict(train.walk_cost(shape, edges, u), kernel_cost=train.kernel_cost(shape, edges, u))


def run_sample(name, target, edges, seconds):
    rung = bp.Rung(name, 40, None)
    bp.set_threads("allcores")          # the fits as a user runs them; the frames below on one core
    fits = []
    for e in edges:
        old = train.AUTO_BRICK_EDGE
        train.AUTO_BRICK_EDGE = e
        try:
            t0 = time.perf_counter()
            p = fit(rung.vol, neurons="auto", bricks="auto", target_rmse=target * float(np.max(rung.vol.density)),
                    seconds=seconds, seed=0, coarse_trial=False)
            wall = time.perf_counter() - t0
        finally:
            train.AUTO_BRICK_EDGE = old
        o, d, tn, tf = rung.rays
        units, _ = sampled_work_units(p, o, d, tn, tf)
        s = metrics.summary(integrators.get("qnet", "numba").integrate(p, o, d, t_min=tn, t_max=tf), rung.tau_ref)
        a = p.meta["auto_search"]
        rec = dict(sample=name, target_fraction=target, edge=e, brick_edge=a["brick_edge"], fit_wall_s=wall,
                   rmse_rel=p.meta["training"]["rmse_rel"], target_met=a["target_met"], stopped=a["stopped"],
                   nets=len(p.nets), floats=int(p.n_floats()), units_per_crossing_ray=float(units[units > 0].mean()),
                   mre_0_1=s["mre_0.1"], T_err_p99=s["T_err_p99"], **lattice_work(p))
        print(json.dumps(rec), flush=True)
        fits.append((p, rec))
    bp.set_threads("1core")
    t = bp.time_cases([rung.frame_dda("trilinear"), rung.frame_dda("nearest")] + [rung.frame_qnet(p) for p, _ in fits], 5)
    for (_, rec), (_, tmin, _) in zip(fits, t[2:]):
        rec.update(frame_ms=tmin * 1e3, vs_exact=t[0][1] / tmin, vs_nearest=t[1][1] / tmin)
    print(f"{name}: exact DDA {t[0][1] * 1e3:.1f} ms, nearest {t[1][1] * 1e3:.1f} ms; "
          + ", ".join(f"edge {r['edge']} {r['frame_ms']:.1f} ms" for _, r in fits), flush=True)
    return dict(sample=name, target_fraction=target, dda_trilinear_ms=t[0][1] * 1e3, dda_nearest_ms=t[1][1] * 1e3,
                fits=[r for _, r in fits])


def cost_model(runs):
    rows = [f for r in runs for f in r["fits"]]
    names = sorted({f["sample"] for f in rows})
    X = np.array([[float(f["sample"] == s) for s in names] + [f["units"] + train.CELL_UNITS * f["cells"], f["segments"]]
                  for f in rows])
    y = np.array([f["frame_ms"] for f in rows])
    out = dict(fits=len(rows))
    if len(rows) > X.shape[1]:
        beta = np.linalg.lstsq(X, y, rcond=None)[0]
        out.update(ms_per_unit=float(beta[-2]), segment_units_fitted=float(beta[-1] / beta[-2]),
                   rms_residual_ms=float(np.sqrt(np.mean((y - X @ beta) ** 2))))
    order = {}
    for s in names:
        fs = [f for f in rows if f["sample"] == s]
        order[s] = bool(list(np.argsort([f["kernel_cost"] for f in fs], kind="stable"))
                        == list(np.argsort([f["frame_ms"] for f in fs], kind="stable")))
    out.update(segment_units=train.SEGMENT_UNITS, cell_units=train.CELL_UNITS, kernel_cost_orders_frame_time=order)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="SAMPLE:TARGET:EDGE,EDGE,...")
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    runs = []
    for spec in a.runs:
        name, target, edges = spec.split(":")
        runs.append(run_sample(name, float(target), [int(e) for e in edges.split(",")], a.seconds))
    res = dict(machine=report.machine_info(), commit=report.commit(), seconds_budget=a.seconds, runs=runs,
               cost_model=cost_model(runs))
    print(json.dumps(res["cost_model"], indent=1))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
