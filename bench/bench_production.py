"""Where each method wins, on the production-resolution ladder (issue 10, items 3-4).

    python bench/bench_production.py [--quick | --tiny] [--out bench/results/production.json]
                                     [--report report/production]

One process run, every timing side by side: each set of methods is timed
round robin (one untimed warm-up call each, then ``repeats`` rounds; the
figure is the minimum of the rounds, wall clock).  Frame time = the camera's
rays (``CameraSpec.rays``) + the integrator, at the camera's own resolution
(640 x 360 for the ladder).  Error = ``metrics.summary`` against the exact
trilinear DDA of the same grid (the field Blender renders).  The DDA runs
with exact empty-space skipping and ``check_finite=False`` (what render
workers do: the grid is checked once and its occupancy grid kept); the
Q-Net kernel is ``backend="numba"``, its packed arrays kept on the proxy.

1. **pareto** (``samples/smoke256``, frame 40): the exact trilinear DDA, the
   nearest DDA and bricked proxies at a few sizes, **per core**
   (``numba.set_num_threads(1)``, one torch thread) and **on all cores**;
   for each proxy its floats against the grid's voxels and its render cost,
   the mean units per ray that crosses a net (segments crossed x units,
   counted with the NumPy reference's slab tests, ``bench_kernels.work_units``).
2. **crossover** (``smoke64``, ``smoke128``, ``smoke256``, the real bakes, frame
   40), per core: frame time against voxels across for the two DDAs and, per
   rung, the fastest proxy of a fixed candidate list that reaches the error
   target (MRE(0.1) <= ``target``; otherwise the most accurate, and the
   figure says so), plus one candidate at the same settings on every rung.
   The candidates include the auto mode (``("auto", target)``: per-brick
   units and bricks searched by the fitter for that density RMSE, a fraction
   of the peak, within ``auto_seconds`` of the rung).
3. **costs**, per core: the Q-Net kernel's ns per ray x unit (frame time /
   units) and the DDA's ns per cell step (without skipping, frame time /
   cells crossed; with skipping for comparison), next to bounds measured on
   this CPU by pure-arithmetic loops (see :func:`hardware_loops`): the
   kernel's own unit formula on L1-resident lanes (no traversal, no gather),
   the vector FMA and division throughput, and from them the floor of a unit
   whose operation count is :data:`UNIT_OPS`.

Fits: ``qnet_addon.fit(vol, neurons=N, bricks=B, seconds=S, seed=0)`` in this
process (fixed settings, chosen by a small sweep; see ``MODES``).  Plots and
the summary go to ``--report`` (``pareto_smoke256_1core.png``,
``pareto_smoke256_allcores.png``, ``crossover.png``, ``summary.md``), the
figures to ``--out``.  Modes: full (about 15 minutes on the shared 2-core
machine), ``--quick`` (a few minutes), ``--tiny`` (toy sizes on ``smoke64``,
for the test suite).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from bench import report  # noqa: E402  (machine line, round-robin timing, error record, Pareto plot)
from bench.bench_kernels import sampled_work_units  # noqa: E402  (units per ray, the reference's slab tests)

from qnet_addon import integrators, metrics  # noqa: E402
from qnet_addon.errors import QNetError  # noqa: E402
from qnet_addon.proxy.model import _json_default  # noqa: E402

REF_LABEL = "DDA trilinear (exact)"   # report.plot_pareto finds the exact method by this label
PARETO_PLOTS = {"1core": (("mre_0.1", "pareto_smoke256_1core.png", "MRE (slack 0.1)"),),
                "allcores": (("mre_0.1", "pareto_smoke256_allcores.png", "MRE (slack 0.1)"),)}

MODES = {
    "full": dict(
        pareto_sample="smoke256", rungs=["smoke64", "smoke128", "smoke256"], frame=40, resolution=None,
        repeats=5, target=0.01,
        # (bricks, neurons, fit seconds) on smoke256; the sweep behind them is in the module's summary
        # Sweep on smoke256 (2 loaded cores): 4^3 x 16, 40 s: MRE 1.68 %; 8^3 x 8, 40 s: 1.18 %, 90 s: 1.18 %
        # (the fit had converged on its samples), 8^3 x 16, 40 s: 1.18 %; 8^3 x 8 with 4x the default
        # samples (max_samples 524288), 60 s: 0.94 %.  So every fit gets that sample budget.
        proxies=[((8, 8, 8), 4, 45), ((4, 4, 4), 16, 60), ((8, 8, 8), 8, 60), ((8, 8, 8), 16, 100),
                 ("auto", 0.03, 120), ("auto", 0.06, 120), ("auto", 0.12, 120)],
        # per rung below smoke256 (smoke256 reuses the Pareto fits of the same (bricks, neurons)).  The auto
        # rung at 12 % of the peak: before the auto mode's coarse-lattice trial (train._coarse_trial) it
        # changed no choice (on smoke256 its 30 units per ray on 4-voxel bricks rendered in 61.0 ms at MRE
        # 0.32 %, slower than 8^3 x 8's 53 units in 43.7 ms: the many small nets cost lattice steps and
        # segments, not units); with it, smoke256 keeps 16-voxel bricks there.
        candidates=[((4, 4, 4), 16), ((8, 8, 8), 8), ((8, 8, 8), 16), ("auto", 0.03), ("auto", 0.06),
                    ("auto", 0.12)],
        fixed=((8, 8, 8), 8),
        rung_seconds={"smoke64": 45, "smoke128": 45},
        max_iter=None, max_samples=524288, lanes=4096, loop_repeats=400,
        # auto fits (issue 9's mode) at two density targets, as Pareto points and crossover candidates
        auto_seconds={"smoke64": 60, "smoke128": 90, "smoke256": 120},
    ),
    "quick": dict(
        pareto_sample="smoke256", rungs=["smoke64", "smoke128", "smoke256"], frame=40, resolution=None,
        repeats=3, target=0.01,
        proxies=[((4, 4, 4), 16, 25), ((8, 8, 8), 8, 30)],
        candidates=[((4, 4, 4), 16), ((8, 8, 8), 8), ("auto", 0.06)], fixed=((8, 8, 8), 8),
        rung_seconds={"smoke64": 12, "smoke128": 18}, auto_seconds={"smoke64": 15, "smoke128": 20, "smoke256": 30},
        max_iter=None, max_samples=524288, lanes=4096, loop_repeats=100,
    ),
    "tiny": dict(
        pareto_sample="smoke64", rungs=["smoke64"], frame=40, resolution=(48, 27),
        repeats=1, target=0.01,
        proxies=[((2, 2, 2), 4, 5)], candidates=[((2, 2, 2), 4), ("auto", 0.1)], fixed=((2, 2, 2), 4),
        rung_seconds={}, auto_seconds={"smoke64": 3}, max_iter=2, max_samples=2048, lanes=256, loop_repeats=2,
    ),
}

# Operations per unit in the kernel's SIMD loop (kernel_numba._units_eval: _exps + _finish, plus
# the loop's loads, select, store), counted from the source: two range reductions (7 each), two
# degree-12 expm1 polynomials (12 each), fdlibm's log1p polynomial (about 25), one division for
# the sigmoid, log1p's s and 1/D together, clamps and form selects.  Gather (_gather_block, per
# unit: 2 dot products, 5 loads, 3 stores) adds about 15.  Every operation counts as one lane-op;
# FMA counts once.
UNIT_OPS = {"arithmetic": 120, "divisions": 1, "gather": 15}
# Operations per DDA cell step, counted from dda._nb_march the same way: traversal (the axis
# choice, the segment, the next crossing) about 12; a trilinear cell adds 8 loads and 2 samples
# of (3 coordinates + 7 lerps) = 56 more; a nearest cell adds 1 load and 1 FMA.
CELL_OPS = {"nearest": 14, "trilinear": 70}


def _log(msg, quiet=False):
    if not quiet:
        print(f"[production {time.strftime('%H:%M:%S')}] {msg}", flush=True)


# --------------------------------------------------------------------------
# threads
# --------------------------------------------------------------------------

def set_threads(mode):
    """'1core': numba and torch on one thread; 'allcores': numba's pool and torch on every core.
    Returns the thread count."""
    import numba

    n = 1 if mode == "1core" else int(numba.config.NUMBA_NUM_THREADS)
    numba.set_num_threads(n)
    try:
        import torch
        torch.set_num_threads(1 if mode == "1core" else (os.cpu_count() or 1))
    except ImportError:
        pass
    return n


# --------------------------------------------------------------------------
# inputs and fits
# --------------------------------------------------------------------------

class Rung:
    """One sample of the ladder: volume, camera, rays at the measured resolution, the reference tau."""

    def __init__(self, name, frame, resolution):
        self.name = name
        self.vol, cam, self.info = report.load_sample(name, frame)
        if resolution is not None:
            cam = cam.with_resolution(*resolution)
        self.cam = cam
        self.resolution = list(cam.image_size())
        self.rays = cam.rays()
        self.vol.check_finite()
        self.voxels = int(self.vol.density.size)
        self.tau_ref = self.dda("trilinear")
        self.proxies = {}              # (bricks, neurons) -> (proxy, fit record)

    def dda(self, interpolation, skip_empty=True, rays=None):
        o, d, tn, tf = rays if rays is not None else self.rays
        if skip_empty:
            return integrators.get("dda", "numba").integrate(self.vol, o, d, t_min=tn, t_max=tf,
                                                             interpolation=interpolation, check_finite=False)
        from qnet_addon.integrators import dda
        return dda.march(self.vol, o, d, interpolation, t_min=tn, t_max=tf, check_finite=False, skip_empty=False)

    def frame_dda(self, interpolation, skip_empty=True):
        return lambda: self.dda(interpolation, skip_empty, self.cam.rays())

    def frame_qnet(self, proxy):
        def f():
            o, d, tn, tf = self.cam.rays()
            return integrators.get("qnet", "numba").integrate(proxy, o, d, t_min=tn, t_max=tf)
        return f

    def cells(self, interpolation):
        """Cells each ray crosses (the DDA's step count; the same with and without skipping)."""
        from qnet_addon.integrators import dda
        o, d, tn, tf = self.rays
        return dda.march(self.vol, o, d, interpolation, t_min=tn, t_max=tf, return_steps=True,
                         check_finite=False)[1].reshape(-1)

    def fit(self, bricks, neurons, seconds, cfg, quiet=False):
        """Fit (once per settings) and measure a proxy: ``(bricks, neurons)`` fixed, or ``("auto", target)``."""
        auto = bricks == "auto"
        key = ("auto", float(neurons)) if auto else (tuple(bricks), int(neurons))
        if key in self.proxies:
            return self.proxies[key]
        from qnet_addon import fit

        kw = {}
        if auto:
            # the auto mode samples every voxel (AUTO_MAX_SAMPLES) and searches its own sizes
            kw.update(neurons="auto", bricks="auto", target_rmse=float(neurons) * float(np.max(self.vol.density)))
        else:
            kw.update(neurons=int(neurons), bricks=tuple(bricks), max_iter=cfg.get("max_iter"))
            if cfg.get("max_samples"):
                kw["max_samples"] = cfg["max_samples"]
        t0 = time.perf_counter()
        p = fit(self.vol, seconds=seconds, seed=0, **kw)
        wall = time.perf_counter() - t0
        o, d, tn, tf = self.rays
        units, every = sampled_work_units(p, o, d, tn, tf)
        crossing = units > 0
        tau = integrators.get("qnet", "numba").integrate(p, o, d, t_min=tn, t_max=tf)
        s = metrics.summary(tau, self.tau_ref)
        tr = p.meta.get("training", {})
        rec = {"label": label(bricks, neurons),
               "bricks": "auto" if auto else list(bricks), "neurons": "auto" if auto else int(neurons),
               "target_fraction": float(neurons) if auto else None, "target_met": p.meta.get("target_met"),
               "nets": len(p.nets), "floats": int(p.n_floats()),
               "voxels": self.voxels, "voxels_per_float": self.voxels / p.n_floats(),
               "fit_seconds_budget": seconds, "fit_seconds_wall": wall, "train_rmse": tr.get("rmse"),
               "train_rmse_rel": tr.get("rmse_rel"), "method": p.meta.get("method"),
               "units_total": int(units.sum()) * every, "rays_crossing_a_net": int(crossing.sum()) * every,
               "units_per_crossing_ray": float(units[crossing].mean()) if crossing.any() else 0.0,
               "units_counted_on_every": every,
               "mre_0.1": s["mre_0.1"], "T_err_p99": s["T_err_p99"]}
        a = p.meta.get("auto_search") or {}
        if auto:       # the lattice the auto mode kept, and its coarse-lattice trial (train._coarse_trial)
            rec.update(brick_edge=a.get("brick_edge"), kernel_cost=a.get("kernel_cost"),
                       coarse_trial=a.get("coarse_trial"))
        self.proxies[key] = (p, rec)
        _log(f"{self.name}: fit {label(bricks, neurons)} in {wall:.0f} s (budget {seconds} s): "
             f"MRE {s['mre_0.1']:.4f}, {rec['units_per_crossing_ray']:.0f} units/ray, {rec['floats']} floats", quiet)
        return self.proxies[key]


def label(bricks, neurons):
    """A proxy's name: ``(bricks, neurons)`` of a fixed-settings fit, or ``("auto", target)`` of an auto fit
    (``fit(neurons="auto", bricks="auto", target_rmse=target x peak)``)."""
    if bricks == "auto":
        return f"Q-Net auto {neurons * 100:g} %"
    return f"Q-Net {'x'.join(str(v) for v in bricks)} bricks x {neurons}"


def short(rec):
    """The label's short form for the plots' point labels."""
    return report._short({"family": "qnet_bricked", "params": rec})


# --------------------------------------------------------------------------
# 3. hardware loops (the bounds)
# --------------------------------------------------------------------------

_LOOPS = {}


def _loops():
    """Pure-arithmetic numba loops over L1-resident lanes (compiled once)."""
    if _LOOPS:
        return _LOOPS
    import numba

    @numba.njit(fastmath={"contract"}, cache=False)
    def fma_loop(x, out, reps):
        # 12 dependent FMAs per lane (a Horner polynomial, as in the kernel's expm1); lanes independent
        for _ in range(reps):
            for i in range(x.size):
                r = x[i]
                p = r * 2.1e-9 + 2.5e-8
                p = p * r + 2.7e-7
                p = p * r + 2.4e-6
                p = p * r + 2.0e-5
                p = p * r + 1.4e-4
                p = p * r + 8.3e-4
                p = p * r + 4.2e-3
                p = p * r + 1.7e-2
                p = p * r + 5.0e-2
                p = p * r + 1.7e-1
                p = p * r + 5.0e-1
                p = p * r + 1.0
                out[i] = p
        return out

    @numba.njit(fastmath={"contract"}, cache=False)
    def div_loop(x, out, reps):
        # 4 independent divisions per lane (throughput, as the kernel's two per unit are independent;
        # the 7 adds around them are charged to the divisions, so this errs high)
        for _ in range(reps):
            for i in range(x.size):
                r = x[i]
                out[i] = (1.0 / (r + 1.5) + 1.0 / (r + 2.5)) + (1.0 / (r + 3.5) + 1.0 / (r + 4.5))
        return out

    from qnet_addon.proxy import kernel_numba as kn

    units_eval = kn._units_eval

    @numba.njit(cache=False, error_model="numpy")
    def unit_loop(Q, V, C, CI, reps):
        # the kernel's own SIMD loop over the queued units of many rays (kernel_numba._units_eval)
        s = 0
        for _ in range(reps):
            s += units_eval(Q, V, Q.shape[1], C, CI)
        return s

    _LOOPS.update(fma=fma_loop, div=div_loop, unit=unit_loop)
    return _LOOPS


def hardware_cases(cfg):
    """Round-robin cases of the pure-arithmetic loops: (name, fn, lane-ops per call, what one op is)."""
    from qnet_addon.proxy import kernel_numba as kn

    loops = _loops()
    lanes, reps = int(cfg["lanes"]), int(cfg["loop_repeats"])
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.35, 0.35, lanes)
    out = np.empty(lanes)
    # the kernel's queue of units on typical fitted pre-activations (a0 ~ N(0, 3), |delta| ~ |N(0, 3)|,
    # y_scale w2 L = 1): rows a0, delta, y_scale w2 L as kernel_numba._gather writes them
    m = -(-lanes // kn._QPAD) * kn._QPAD
    A = np.ones((3, m))
    A[0] = rng.normal(size=m) * 3.0
    A[1] = np.abs(rng.normal(size=m)) * 3.0 + 1e-3
    V = np.empty(m)
    return [("vector FMA (12-deep Horner, L1 lanes)", lambda: loops["fma"](x, out, reps), lanes * reps * 12, "FMA"),
            ("vector division (L1 lanes)", lambda: loops["div"](x, out, reps), lanes * reps * 4, "division"),
            ("kernel unit batch alone (L1/L2 lanes)", lambda: loops["unit"](A, V, kn._CONSTS, kn._ICONSTS, reps),
             m * reps, "unit")]


# --------------------------------------------------------------------------
# timing
# --------------------------------------------------------------------------

def time_cases(fns, repeats):
    """report.timed_many (round robin, one warm-up each) -> [(result, min seconds, all seconds)]."""
    return [(o, min(ts), ts) for o, _, ts in report.timed_many(fns, repeats)]


def run_pareto(rung, cfg, quiet=False):
    """Section 1 (and the measurements of section 3): per core and on all cores."""
    fits = [(b, n, rung.fit(b, n, s, cfg, quiet)) for b, n, s in cfg["proxies"]]
    cells = {f: rung.cells(f) for f in ("trilinear", "nearest")}
    ray_gen = None
    out = {"sample": rung.name, "resolution": rung.resolution, "grid_shape": list(rung.vol.density.shape),
           "voxels": rung.voxels, "repeats": cfg["repeats"], "reference": REF_LABEL,
           "cells": {f: {"total": int(c.sum()), "per_crossing_ray": float(c[c > 0].mean()) if (c > 0).any() else 0.0,
                         "rays_crossing": int((c > 0).sum())} for f, c in cells.items()},
           "proxies": [rec for _, _, (_, rec) in fits], "modes": {}}
    for mode in ("1core", "allcores"):
        threads = set_threads(mode)
        specs = [dict(family="dda", label=REF_LABEL, params={"interpolation": "trilinear"},
                      fn=rung.frame_dda("trilinear"), floats=rung.voxels),
                 dict(family="dda", label="DDA nearest", params={"interpolation": "nearest"},
                      fn=rung.frame_dda("nearest"), floats=rung.voxels)]
        for b, n, (p, rec) in fits:
            specs.append(dict(family="qnet_bricked", label=rec["label"],
                              params={"bricks": rec["bricks"], "neurons": rec["neurons"],
                                      "target_fraction": rec["target_fraction"]},
                              fn=rung.frame_qnet(p), floats=rec["floats"], units=rec["units_total"]))
        extra = []
        if mode == "1core":
            # section 3: the DDA per cell without skipping, the ray generation alone, the hardware loops
            extra = [dict(name=f"DDA {f} without skipping", fn=rung.frame_dda(f, skip_empty=False),
                          work=int(cells[f].sum()), per="cell step") for f in ("trilinear", "nearest")]
            extra.append(dict(name="camera rays alone", fn=rung.cam.rays, work=int(np.prod(rung.resolution)), per="ray"))
            extra += [dict(name=nm, fn=fn, work=w, per=per) for nm, fn, w, per in hardware_cases(cfg)]
        _log(f"{rung.name} {mode} ({threads} threads): timing {len(specs) + len(extra)} cases x {cfg['repeats']}", quiet)
        load0 = report._load()
        res = time_cases([s["fn"] for s in specs] + [e["fn"] for e in extra], cfg["repeats"])
        points = []
        for s, (tau, t, ts) in zip(specs, res):
            pt = report._point(s["family"], s["label"], s["params"], tau, rung.tau_ref, t, ts, floats=s["floats"],
                               extra={"time_min_s": t, "timing": "min of the rounds"})
            if "units" in s:
                pt["units_total"] = s["units"]
            points.append(pt)
        t_ref = points[0]["time_s"]
        t_near = points[1]["time_s"]
        for pt in points:
            pt["speedup_vs_exact_dda"] = t_ref / pt["time_s"]
            pt["speedup_vs_nearest_dda"] = t_near / pt["time_s"]
        mres = {"threads": threads, "points": points, "load_before": load0, "load_after": report._load(),
                "resolution": rung.resolution, "front": report.front(points, "mre_0.1")}
        if extra:
            mres["extra"] = [{"name": e["name"], "time_min_s": t, "times_s": ts, "work": e["work"], "per": e["per"],
                              "ns_per_item": t / e["work"] * 1e9} for e, (_, t, ts) in zip(extra, res[len(specs):])]
            ray_gen = next(x for x in mres["extra"] if x["name"] == "camera rays alone")["time_min_s"]
        out["modes"][mode] = mres
        for pt in points:
            _log(f"  {pt['label']}: {pt['time_s'] * 1e3:.1f} ms, MRE {pt['error']['mre_0.1']:.4f}, "
                 f"{pt['speedup_vs_exact_dda']:.2f}x exact, {pt['speedup_vs_nearest_dda']:.2f}x nearest", quiet)
    out["camera_rays_s"] = ray_gen
    set_threads("1core")
    return out


def cpu_clock():
    """(clock GHz from /proc/cpuinfo's 'cpu MHz' or None, float64 lanes per vector: 8 with AVX-512F, 4 with
    AVX2, else 2)."""
    ghz, flags = None, ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                k, _, v = line.partition(":")
                if k.strip() == "cpu MHz" and ghz is None:
                    ghz = float(v) / 1e3
                elif k.strip() == "flags" and not flags:
                    flags = v
    except (OSError, ValueError):
        pass
    f = flags.split()
    return ghz, 8 if "avx512f" in f else 4 if "avx2" in f else 2


def costs(pareto):
    """Section 3 from the per-core measurements: ns per ray x unit and per cell step, and the bounds."""
    ghz, width = cpu_clock()
    m = pareto["modes"]["1core"]
    ex = {e["name"]: e for e in m["extra"]}
    rays_s = ex["camera rays alone"]["time_min_s"]
    fma = ex["vector FMA (12-deep Horner, L1 lanes)"]["ns_per_item"]
    div = ex["vector division (L1 lanes)"]["ns_per_item"]
    unit_alone = ex["kernel unit batch alone (L1/L2 lanes)"]["ns_per_item"]
    plain = UNIT_OPS["arithmetic"] - UNIT_OPS["divisions"]
    bound = plain * fma + UNIT_OPS["divisions"] * div
    bound_gather = bound + UNIT_OPS["gather"] * fma
    # port model: two vector FP pipes of `width` lanes at the clock, divisions at their measured rate
    ports = (plain / (2 * width * ghz) + UNIT_OPS["divisions"] * div) if ghz else None
    ports_gather = (ports + UNIT_OPS["gather"] / (2 * width * ghz)) if ghz else None
    qnet = []
    for pt in m["points"]:
        if pt["family"] == "qnet_bricked" and pt.get("units_total"):
            t = pt["time_s"] - rays_s
            qnet.append({"label": pt["label"], "units_total": pt["units_total"],
                         "ns_per_ray_unit": t / pt["units_total"] * 1e9,
                         "ns_per_ray_unit_incl_rays": pt["time_s"] / pt["units_total"] * 1e9})
    dda = []
    for f in ("trilinear", "nearest"):
        steps = pareto["cells"][f]["total"]
        no_skip = ex[f"DDA {f} without skipping"]["time_min_s"] - rays_s
        skip = next(p for p in m["points"] if p["family"] == "dda" and p["params"]["interpolation"] == f)["time_s"] - rays_s
        # the DDA does not vectorise (rays diverge): scalar ops on two FP pipes at the clock, no stalls
        dda.append({"field": f, "cells": steps, "ns_per_cell_no_skip": no_skip / steps * 1e9,
                    "ns_per_cell_with_skip": skip / steps * 1e9, "ops_per_cell": CELL_OPS[f],
                    "bound_ns_per_cell_scalar": CELL_OPS[f] / (2 * ghz) if ghz else None})
    return {"camera_rays_s": rays_s, "clock_ghz": ghz, "vector_lanes_float64": width,
            "fma_ns_per_lane_op": fma, "div_ns_per_lane_op": div,
            "unit_formula_alone_ns": unit_alone, "unit_ops": UNIT_OPS, "cell_ops": CELL_OPS,
            "unit_bound_ns": bound, "unit_bound_with_gather_ns": bound_gather,
            "unit_bound_ports_ns": ports, "unit_bound_ports_with_gather_ns": ports_gather, "qnet": qnet, "dda": dda,
            "note": "Costs: frame time minus the camera rays' time, per unit of work, one thread. Bounds: counted "
                    "operations x (a) the measured throughput of pure-arithmetic loops on this CPU (L1-resident "
                    "lanes; the FMA loop is a 12-deep dependent chain per lane, as the kernel's polynomials are), "
                    "(b) a port model: two FP pipes per cycle at the clock in /proc/cpuinfo, vector width lanes "
                    "for Q-Net, scalar for the DDA (whose rays diverge), no memory or branch stalls; divisions at "
                    "their measured rate."}


def choose(proxies, target):
    """(the fastest record with MRE(0.1) <= target, True), or (the most accurate, False) when none reaches it."""
    ok = [p for p in proxies if p["mre_0.1"] <= target]
    if ok:
        return min(ok, key=lambda p: (p["time_s"], p["mre_0.1"])), True
    return min(proxies, key=lambda p: (p["mre_0.1"], p["time_s"])), False


def run_crossover(rungs, cfg, pareto_rung, quiet=False):
    """Section 2: per core, frame time against voxels across.  Every rung's candidates are fitted first;
    then all rungs' cases are timed in one round robin, so that a change in the machine's load hits
    every rung alike.  The work (DDA cells crossed, proxy ray x units) is counted too: a cost without
    timing noise."""
    set_threads("1core")
    target = cfg["target"]
    plan = []
    for rung in rungs:
        cands = []
        for b, n in cfg["candidates"]:
            if b == "auto":
                s = cfg["auto_seconds"].get(rung.name, 5)     # (on the Pareto rung: its fit, if it has one)
            elif rung.name == pareto_rung:
                s = next((s for bb, nn, s in cfg["proxies"] if tuple(bb) == tuple(b) and nn == n), None)
                if s is None:
                    raise QNetError(f"Candidate {label(b, n)} has no Pareto fit on {pareto_rung}; list it in 'proxies'.")
            else:
                s = cfg["rung_seconds"].get(rung.name, 5)
            cands.append((b, n, rung.fit(b, n, s, cfg, quiet)))
        plan.append((rung, cands))
    fns = []
    for rung, cands in plan:
        fns += [rung.frame_dda("trilinear"), rung.frame_dda("nearest")] + [rung.frame_qnet(p) for _, _, (p, _) in cands]
    _log(f"crossover: timing {len(fns)} cases over {len(plan)} rungs x {cfg['repeats']}", quiet)
    load0 = report._load()
    res = time_cases(fns, cfg["repeats"])
    rows = []
    i = 0
    for rung, cands in plan:
        r = res[i:i + 2 + len(cands)]
        i += 2 + len(cands)
        near = metrics.summary(r[1][0], rung.tau_ref)
        proxies = [dict(rec, time_s=t, times_s=ts) for (_, _, (_, rec)), (_, t, ts) in zip(cands, r[2:])]
        chosen, reached = choose(proxies, target)
        fixed = next(p for p in proxies if p["label"] == label(*cfg["fixed"]))
        across = int(rung.info.get("scene", {}).get("resolution_max", 0)) * 2 or max(rung.vol.density.shape)
        cells = {f: int(rung.cells(f).sum()) for f in ("trilinear", "nearest")}
        rows.append({"sample": rung.name, "voxels_across": across, "grid_shape": list(rung.vol.density.shape),
                     "voxels": rung.voxels, "resolution": rung.resolution,
                     "dda_trilinear_s": r[0][1], "dda_nearest_s": r[1][1],
                     "dda_trilinear_times_s": r[0][2], "dda_nearest_times_s": r[1][2], "dda_cells": cells,
                     "nearest_mre_0.1": near["mre_0.1"], "proxies": proxies,
                     "chosen": chosen["label"], "chosen_reached_target": reached, "fixed": fixed["label"]})
        _log(f"  {rung.name}: DDA {r[0][1] * 1e3:.1f} / nearest {r[1][1] * 1e3:.1f} ms; {chosen['label']} "
             f"{chosen['time_s'] * 1e3:.1f} ms at MRE {chosen['mre_0.1']:.4f}", quiet)
    return {"target_mre_0.1": target, "threads": 1, "rows": rows, "load_before": load0, "load_after": report._load(),
            "timing": "per core, all rungs' cases in one round robin, min of the rounds; "
                      "frame = camera rays + integrator"}


# --------------------------------------------------------------------------
# plots and summary
# --------------------------------------------------------------------------

def plot_all(fig, out_dir):
    from qnet_addon.plot import scatter_chart

    os.makedirs(out_dir, exist_ok=True)
    files = []
    p = fig["pareto"]
    for mode, plots in PARETO_PLOTS.items():
        m = p["modes"][mode]
        names = report.plot_pareto({"points": m["points"], "resolution": m["resolution"]}, out_dir, plots=plots,
                                   title=f"{p['sample']} {'1 core' if mode == '1core' else str(m['threads']) + ' threads'}")
        files += list(names.values())
    rows = fig["crossover"]["rows"]
    x = [r["voxels_across"] for r in rows]
    chosen = [next(q for q in r["proxies"] if q["label"] == r["chosen"]) for r in rows]
    fixed = [next(q for q in r["proxies"] if q["label"] == r["fixed"]) for r in rows]
    tgt = fig["crossover"]["target_mre_0.1"]
    series = [
        {"label": "DDA trilinear (exact)", "x": x, "y": [r["dda_trilinear_s"] * 1e3 for r in rows], "style": "both",
         "color": "#d62728", "marker": "triangle", "labels": ["" for _ in rows]},
        {"label": "DDA nearest", "x": x, "y": [r["dda_nearest_s"] * 1e3 for r in rows], "style": "both",
         "color": "#ff7f0e", "marker": "diamond",
         "labels": [f"{r['nearest_mre_0.1'] * 100:.2f}%" for r in rows]},
        {"label": f"Q-Net, fastest at MRE<={tgt * 100:g}% (else best)", "x": x, "y": [c["time_s"] * 1e3 for c in chosen],
         "style": "both", "color": "#1f77b4", "marker": "circle",
         "labels": [f"{short(c)} {c['mre_0.1'] * 100:.2f}%" for c in chosen]},
        {"label": f"Q-Net, same settings ({short(fixed[0])})", "x": x,
         "y": [c["time_s"] * 1e3 for c in fixed], "style": "both", "color": "#17becf", "marker": "square",
         "labels": ["" if c["label"] == ch["label"] else f"{c['mre_0.1'] * 100:.2f}%" for c, ch in zip(fixed, chosen)]},
    ]
    w, h = rows[0]["resolution"]
    scatter_chart(series, title=f"frame time vs voxels across, {w}x{h}, 1 core (labels: MRE 0.1)",
                  xlabel="voxels across (log)", ylabel="frame time [ms] (log)",
                  path=os.path.join(out_dir, "crossover.png"), size=(900, 560), pareto=False)
    files.append("crossover.png")
    return files


def _ms(s):
    return f"{s * 1e3:.1f}"


def write_summary(fig, out_dir):
    p = fig["pareto"]
    lines = [f"# Where each method wins: the production ladder ({fig['mode']} run)", "",
             report.machine_line(fig["machine"]), "",
             f"Sample `{p['sample']}` frame {fig['config']['frame']}, grid {'x'.join(map(str, p['grid_shape']))} "
             f"({p['voxels']} voxels), camera {p['resolution'][0]}x{p['resolution'][1]}. Frame = camera rays "
             f"({_ms(p['camera_rays_s'])} ms per core) + integrator; min of {p['repeats']} round-robin rounds after a "
             "warm-up; error against the exact trilinear DDA. DDA with exact empty-space skipping.", ""]
    for mode in ("1core", "allcores"):
        m = p["modes"][mode]
        lines += [f"## {p['sample']}, {'per core' if mode == '1core' else 'all cores'} ({m['threads']} threads; load "
                  f"{m['load_before'][0]:.2f} before, {m['load_after'][0]:.2f} after)", "",
                  "| method | frame ms | vs exact DDA | vs nearest DDA | MRE 0.1 | T err p99 | floats | voxels/float | units per crossing ray |",
                  "|---|---|---|---|---|---|---|---|---|"]
        by_label = {r["label"]: r for r in p["proxies"]}
        for pt in m["points"]:
            r = by_label.get(pt["label"])
            lines.append(f"| {pt['label']} | {_ms(pt['time_s'])} | {pt['speedup_vs_exact_dda']:.2f}x | "
                         f"{pt['speedup_vs_nearest_dda']:.2f}x | {pt['error']['mre_0.1']:.4f} | {pt['error']['T_err_p99']:.4f} | "
                         f"{pt['floats']} | {p['voxels'] / pt['floats']:.0f} | "
                         f"{format(r['units_per_crossing_ray'], '.0f') if r else ''} |")
        lines += ["", f"Pareto front (time vs MRE 0.1): {', '.join(m['front'])}.", "",
                  f"![pareto {mode}]({PARETO_PLOTS[mode][0][1]})", ""]
    lines += ["Proxy fits (`qnet_addon.fit(vol, neurons=N, bricks=B, seconds=S, seed=0)`; auto: `neurons='auto', "
              "bricks='auto', target_rmse=target x peak`):", "",
              "| proxy | nets | fit s (budget) | train RMSE / max | rays crossing a net | DDA cells per crossing ray (trilinear) |",
              "|---|---|---|---|---|---|"]
    for r in p["proxies"]:
        lines.append(f"| {r['label']} | {r['nets']} | {r['fit_seconds_wall']:.0f} ({r['fit_seconds_budget']}) | "
                     f"{r['train_rmse_rel']:.4f} | {r['rays_crossing_a_net']} | {p['cells']['trilinear']['per_crossing_ray']:.0f} |")
    c = fig["crossover"]
    lines += ["", f"## Crossover (per core; proxy: the fastest candidate with MRE(0.1) <= {c['target_mre_0.1'] * 100:g} %, "
              f"else the most accurate; all rungs in one round robin, load {c['load_before'][0]:.2f} before, "
              f"{c['load_after'][0]:.2f} after)", "",
              "| rung | grid | DDA trilinear ms | DDA nearest ms (MRE) | chosen proxy | its ms | its MRE | reached target | "
              f"{c['rows'][0]['fixed']} ms (MRE) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in c["rows"]:
        ch = next(q for q in r["proxies"] if q["label"] == r["chosen"])
        fx = next(q for q in r["proxies"] if q["label"] == r["fixed"])
        lines.append(f"| {r['sample']} | {'x'.join(map(str, r['grid_shape']))} | {_ms(r['dda_trilinear_s'])} | "
                     f"{_ms(r['dda_nearest_s'])} ({r['nearest_mre_0.1']:.4f}) | {ch['label']} | {_ms(ch['time_s'])} | "
                     f"{ch['mre_0.1']:.4f} | {'yes' if r['chosen_reached_target'] else 'no'} | "
                     f"{_ms(fx['time_s'])} ({fx['mre_0.1']:.4f}) |")
    lines += ["", "Work per frame (noise-free cost): DDA cells crossed (trilinear); per candidate: ms, MRE 0.1, "
              "rays crossing a net x units per such ray = ray x units:", ""]
    for r in c["rows"]:
        lines.append(f"- {r['sample']}: DDA {r['dda_cells']['trilinear'] / 1e6:.2f} M cells; " + "; ".join(
            f"{q['label']} {_ms(q['time_s'])} ms, {q['mre_0.1']:.4f}, {q['rays_crossing_a_net']} x "
            f"{q['units_per_crossing_ray']:.0f} = {q['units_total'] / 1e6:.2f} M" for q in r["proxies"]))
    lines += ["", "![crossover](crossover.png)", ""]
    k = fig["costs"]
    lines += ["## Costs per unit of work (per core) and their bounds", "",
              f"Measured on this CPU with pure-arithmetic numba loops over L1-resident lanes: one vector FMA lane-op "
              f"{k['fma_ns_per_lane_op']:.3f} ns, one division lane-op {k['div_ns_per_lane_op']:.3f} ns; the kernel's "
              f"SIMD batch of queued units alone (`kernel_numba._units_eval`, no traversal or gather) "
              f"{k['unit_formula_alone_ns']:.2f} ns per unit.", "",
              f"Unit bound: ~{k['unit_ops']['arithmetic']} lane-ops per unit ({k['unit_ops']['divisions']} divisions), "
              f"counted from `_units_eval`: x those measured throughputs = {k['unit_bound_ns']:.2f} ns "
              f"({k['unit_bound_with_gather_ns']:.2f} ns with the gather's ~{k['unit_ops']['gather']} more); "
              f"port model (2 FP pipes x {k['vector_lanes_float64']} float64 lanes at {k['clock_ghz']:.2f} GHz, "
              f"divisions as measured) {k['unit_bound_ports_ns']:.2f} ns ({k['unit_bound_ports_with_gather_ns']:.2f} "
              "with the gather). The batch loop alone is the floor this formula reaches on this CPU; where "
              "it is below the op-count figures, the count (which charges loads, stores, selects and bit "
              "casts as full vector ops) is the overestimate.", "",
              "| Q-Net kernel | ray x units | ns per ray x unit (frame - rays) | incl. camera rays |", "|---|---|---|---|"]
    for q in k["qnet"]:
        lines.append(f"| {q['label']} | {q['units_total']} | {q['ns_per_ray_unit']:.2f} | {q['ns_per_ray_unit_incl_rays']:.2f} |")
    lines += ["", "| DDA field | cells crossed | ns per cell, no skipping | ns per cell crossed, with skipping | "
              "ops per cell (counted) | bound ns (2 scalar FP pipes) |", "|---|---|---|---|---|---|"]
    for d in k["dda"]:
        lines.append(f"| {d['field']} | {d['cells']} | {d['ns_per_cell_no_skip']:.2f} | {d['ns_per_cell_with_skip']:.2f} | "
                     f"{d['ops_per_cell']} | {d['bound_ns_per_cell_scalar']:.2f} |")
    lines += ["", k["note"], ""]
    if fig.get("findings"):
        lines += ["## Findings", ""] + [f"- {f}" for f in fig["findings"]] + [""]
    tmp = os.path.join(out_dir, ".summary.md.tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write("\n".join(lines))
    os.replace(tmp, os.path.join(out_dir, "summary.md"))


def spreads(rows, key):
    """The crossover's spread for the proxy each row names under ``key`` ("chosen" or "fixed"): max / min - 1
    of the frame times (each the min of its rounds), and the same within each round of the one round robin
    (``per_round``: every rung timed in that round, so a change of load between rounds cancels), with its
    median: how much of the spread is timing noise shows in the rounds' range."""
    ps = [next(q for q in r["proxies"] if q["label"] == r[key]) for r in rows]
    ts = [p["time_s"] for p in ps]
    rounds = min(len(p["times_s"]) for p in ps)
    per = [max(p["times_s"][i] for p in ps) / min(p["times_s"][i] for p in ps) - 1 for i in range(rounds)]
    return {"times_s": ts, "spread": max(ts) / min(ts) - 1, "per_round": per,
            "per_round_median": float(statistics.median(per))}


def findings(fig):
    """The issue's done-means, checked against the figures (whichever way they fall)."""
    out = []
    m = fig["pareto"]["modes"]["1core"]
    tgt = fig["crossover"]["target_mre_0.1"]
    ok = [pt for pt in m["points"] if pt["family"] == "qnet_bricked" and pt["error"]["mre_0.1"] <= tgt]
    if ok:
        best = max(ok, key=lambda pt: pt["speedup_vs_exact_dda"])
        out.append(f"Per core on {fig['pareto']['sample']}: the fastest proxy with MRE(0.1) <= {tgt * 100:g} % is "
                   f"{best['label']} (MRE {best['error']['mre_0.1']:.4f}), {best['speedup_vs_exact_dda']:.2f}x the exact "
                   f"trilinear DDA (goal >= 3x: {'met' if best['speedup_vs_exact_dda'] >= 3 else 'not met'}) and "
                   f"{best['speedup_vs_nearest_dda']:.2f}x the nearest DDA (goal >= 1.5x: "
                   f"{'met' if best['speedup_vs_nearest_dda'] >= 1.5 else 'not met'}).")
    else:
        best = min((pt for pt in m["points"] if pt["family"] == "qnet_bricked"), key=lambda pt: pt["error"]["mre_0.1"])
        out.append(f"Per core on {fig['pareto']['sample']}: no proxy reached MRE(0.1) <= {tgt * 100:g} %; the most "
                   f"accurate, {best['label']} (MRE {best['error']['mre_0.1']:.4f}), renders "
                   f"{best['speedup_vs_exact_dda']:.2f}x the exact DDA's speed and {best['speedup_vs_nearest_dda']:.2f}x "
                   "the nearest DDA's.")
    rows = fig["crossover"]["rows"]
    if len(rows) > 1:
        for key, name in (("chosen", "the proxy at the error target"), ("fixed", "the proxy at fixed settings")):
            sp = spreads(rows, key)
            ts, spread = sp["times_s"], sp["spread"]
            per = sp["per_round"]
            out.append(f"Crossover, {name}: frame time {', '.join(_ms(t) for t in ts)} ms across "
                       f"{', '.join(str(r['voxels_across']) for r in rows)} voxels across: spread {spread * 100:.0f} % "
                       f"(goal within 20 %: {'met' if spread <= 0.2 else 'not met'}); round by round "
                       f"{sp['per_round_median'] * 100:.0f} % at the median, {min(per) * 100:.0f}–{max(per) * 100:.0f} %.")
        for key, name in (("chosen", "at the error target"), ("fixed", "at fixed settings")):
            us = [next(q for q in r["proxies"] if q["label"] == r[key])["units_total"] for r in rows]
            cells = [r["dda_cells"]["trilinear"] for r in rows]
            out.append(f"Work of the proxy {name}: {', '.join(f'{u / 1e6:.2f}' for u in us)} M ray x units per frame; "
                       f"the trilinear DDA's: {', '.join(f'{v / 1e6:.2f}' for v in cells)} M cells.")
        dt = [r["dda_trilinear_s"] for r in rows]
        dn = [r["dda_nearest_s"] for r in rows]
        out.append(f"DDA trilinear {', '.join(_ms(t) for t in dt)} ms and nearest {', '.join(_ms(t) for t in dn)} ms "
                   f"on the same rungs ({dt[-1] / dt[0]:.2f}x and {dn[-1] / dn[0]:.2f}x from the first to the last).")
        miss = [r["sample"] for r in rows if not r["chosen_reached_target"]]
        if miss:
            out.append(f"The error target was not reached on {', '.join(miss)}: the most accurate candidate is shown.")
    return out


# --------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------

def finish(fig, out, report_dir):
    """Costs, findings, plots, summary and the figures' JSON (atomically) from the measured sections."""
    fig["costs"] = costs(fig["pareto"])
    fig["findings"] = findings(fig)
    fig["files"] = plot_all(fig, report_dir) + ["summary.md"]
    write_summary(fig, report_dir)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    tmp = out + ".tmp"
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(fig, fh, indent=1, default=_json_default, allow_nan=True)
    os.replace(tmp, out)


def resummarise(out, report_dir):
    with open(out, encoding="utf-8") as fh:
        fig = json.load(fh)
    finish(fig, out, report_dir)
    return fig


def run(mode="full", out="bench/results/production.json", report_dir="report/production", quiet=False):
    cfg = MODES[mode]
    t0 = time.perf_counter()
    fig = {"mode": mode, "config": cfg, "machine": report.machine_info(), "started": time.time()}
    set_threads("1core")
    rungs = {}
    for name in cfg["rungs"] + [cfg["pareto_sample"]]:
        if name not in rungs:
            _log(f"loading {name}", quiet)
            rungs[name] = Rung(name, cfg["frame"], cfg["resolution"])
    fig["pareto"] = run_pareto(rungs[cfg["pareto_sample"]], cfg, quiet)
    fig["crossover"] = run_crossover([rungs[n] for n in cfg["rungs"]], cfg, cfg["pareto_sample"], quiet)
    fig["machine"]["load_average_end"] = report._load()
    fig["elapsed_s"] = time.perf_counter() - t0
    finish(fig, out, report_dir)
    for f in fig["findings"]:
        _log(f, quiet)
    _log(f"done in {fig['elapsed_s']:.0f} s -> {out}, {report_dir}", quiet)
    return fig


def default_outputs(mode):
    """(figures JSON, report folder) a mode writes without --out/--report: only the full run replaces the
    committed ones; --quick and --tiny go to git-ignored out/."""
    if mode == "full":
        return os.path.join(ROOT, "bench", "results", "production.json"), os.path.join(ROOT, "report", "production")
    return os.path.join(ROOT, "out", f"production_{mode}.json"), os.path.join(ROOT, "out", f"production_{mode}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--quick", action="store_true", help="fewer and shorter fits, 3 rounds (a few minutes)")
    g.add_argument("--tiny", action="store_true", help="toy sizes on smoke64 (the test suite's end-to-end run)")
    ap.add_argument("--out", default=None, help="figures JSON (default: the committed bench/results/production.json "
                                               "for the full run, out/production_MODE.json for --quick and --tiny)")
    ap.add_argument("--report", default=None, help="folder for the PNGs and summary.md (default: the committed "
                                                  "report/production/ for the full run, out/production_MODE/ else)")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--resummarise", action="store_true",
                    help="recompute the costs, findings, plots and summary from --out's figures (no timing)")
    args = ap.parse_args(argv)
    mode = "tiny" if args.tiny else "quick" if args.quick else "full"
    out, rep = default_outputs(mode)
    args.out = args.out or out
    args.report = args.report or rep

    def job():
        if args.resummarise:
            resummarise(args.out, args.report)
        else:
            run(mode, args.out, args.report, args.quiet)
    return report.exit_status(job)


if __name__ == "__main__":
    sys.exit(main())
