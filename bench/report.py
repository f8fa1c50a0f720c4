"""Speed against error: the report (``python bench/report.py [--quick] [--tiny] [--out report/]``).

It lives in ``bench/``, outside the shipped core, because it needs ``samples/``.

Runs on a bundled sample (default: the plume, frame 40, its own camera) and
writes into ``--out``:

* ``figures.json``: every figure measured (and the machine that measured it);
* PNG charts (numpy-only, :mod:`qnet_addon.plot`);
* ``summary.md``: the headline table and the machine line.

Sections (every timing in this one process run, on this machine; render time
per frame = camera rays + integration, after one warm-up call, median of the
repeats):

1. **pareto**: time against error for one view.  Q-Net single nets, bricked
   proxies and auto fits (with the units each camera ray evaluates), the
   exact DDA (trilinear = the reference, nearest), fixed-step marching of the
   trilinear field (midpoint and jittered, N samples per ray,
   :mod:`qnet_addon.integrators.raymarch`) and the DDA on grids down-sampled
   2x and 4x.  Error against the exact trilinear DDA at full resolution: MRE with
   slack 0.1 and the 99th percentile of the transmittance error.
2. **turntable**: time and error against view angle (axes X, Y, Z, ZSIN) for
   the best-value proxy (single net, bricked or auto; lowest MRE x time) and the trilinear DDA.
3. **scaling**: time against image pixels; against voxel resolution at a fixed
   proxy (the volume upsampled 2x/4x by trilinear resampling); against worker
   count and schedule (:mod:`qnet_addon.pool`).
4. **memory**: floats each proxy stores against the voxel grid.
5. **gpu**: Q-Net (torch) and a fixed-step torch march on CUDA for a full-HD
   frame, when ``torch.cuda.is_available()``; otherwise recorded as absent.
6. **blender**: Cycles (CPU, absorption only, via ``samples/render_reference.py``
   run in a scratch copy of the sample) at a ladder of samples/step-rate
   settings, cheapest first, until it reaches the best-value proxy's error; wall
   time of the subprocess and Cycles' own render time.  Skipped with a note
   when no ``blender`` binary is on PATH.

Modes: full (default; about 20-30 minutes on a shared 2-core machine), ``--quick``
(a few minutes), ``--tiny`` (every section at toy sizes, for the test suite).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

if __package__ in (None, ""):   # run as a script: the repository root holds qnet_addon
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from qnet_addon import integrators, metrics  # noqa: E402
from qnet_addon.errors import QNetError  # noqa: E402
from qnet_addon.proxy.model import _json_default  # noqa: E402  (the core's one rule for numpy values in JSON)

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
SAMPLES = os.path.join(ROOT, "samples")

MODES = {
    "full": dict(
        resolution=(320, 240), repeats=7,
        nets=[16, 32, 64, 128, 256, 512, 1024],
        net_seconds={16: 10, 32: 12, 64: 15, 128: 20, 256: 30, 512: 75, 1024: 120},
        bricks=[((2, 2, 2), 16), ((2, 2, 2), 32), ((2, 2, 2), 64), ((4, 4, 4), 16), ((4, 4, 4), 32),
                ((4, 4, 4), 64)],
        brick_seconds=35, max_iter=None,
        autos=[(0.03, 60), (0.015, 120)],
        fixed_n=[8, 16, 32, 64, 128], down=[2, 4],
        tt_step=2.5, tt_repeats=3, tt_resolution=(160, 120), tt_axes=["X", "Y", "Z", "ZSIN"],
        pixels=[(80, 60), (160, 120), (320, 240), (640, 480), (1280, 960)],
        voxel_up=[1, 2, 4], workers=[1, 2, 4], schedules=["static", "dynamic"], pool_resolution=(640, 480),
        chunks=[4096, 32768],
        gpu_resolution=(1920, 1080),
        blender_ladder=[(1, 64.0), (1, 32.0), (1, 16.0), (1, 4.0), (1, 1.0), (4, 1.0), (16, 0.5)], blender_max=7,
        blender_min=5,
    ),
    "quick": dict(
        resolution=(160, 120), repeats=3,
        nets=[16, 64, 256],
        net_seconds={16: 6, 64: 8, 256: 12},
        bricks=[((2, 2, 2), 16), ((4, 4, 4), 16)],
        brick_seconds=8, max_iter=None,
        autos=[(0.03, 20)],
        fixed_n=[8, 16, 32, 64, 128], down=[2, 4],
        tt_step=30.0, tt_repeats=2, tt_resolution=(80, 60), tt_axes=["X", "Y", "Z", "ZSIN"],
        pixels=[(80, 60), (160, 120), (320, 240)],
        voxel_up=[1, 2], workers=[1, 2], schedules=["static", "dynamic"], pool_resolution=(320, 240),
        chunks=[4096, 32768],
        gpu_resolution=(1920, 1080),
        blender_ladder=[(1, 32.0), (1, 16.0), (1, 4.0), (1, 1.0)], blender_max=4, blender_min=3,
    ),
    "tiny": dict(
        resolution=(32, 24), repeats=1,
        nets=[2, 4],
        net_seconds={2: 5, 4: 5},
        bricks=[((2, 2, 2), 2)],
        brick_seconds=5, max_iter=3, max_samples=4096,
        autos=[(0.1, 3)],
        fixed_n=[8, 16], down=[2],
        tt_step=180.0, tt_repeats=1, tt_resolution=(32, 24), tt_axes=["X", "ZSIN"],
        pixels=[(16, 12), (32, 24)],
        voxel_up=[1, 2], workers=[1], schedules=["dynamic"], pool_resolution=(32, 24), chunks=[4096],
        gpu_resolution=(64, 36),
        blender_ladder=[(1, 4.0)], blender_max=1, blender_min=1,
    ),
}

HEADLINE_KEYS = ("mre_0.1", "T_err_p99")


# --------------------------------------------------------------------------
# machine
# --------------------------------------------------------------------------

def cpu_model():
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_vectors():
    """The widest x86 vector extension the CPU reports ("avx512f", "avx2", "sse2"), or None: the
    kernels' and NumPy's transcendentals run 8, 4 or 2 float64 lanes wide on them."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                if line.lower().startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return next((f for f in ("avx512f", "avx2", "sse2") if f in flags), None)
    except OSError:
        pass
    return None


def _load():
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


def machine_info():
    info = {"cpu_model": cpu_model(), "cpu_vectors": cpu_vectors(), "cores": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(), "numpy": np.__version__, "load_average_start": _load()}
    try:
        import numba
        info["numba"] = numba.__version__
        info["numba_threads"] = int(numba.config.NUMBA_NUM_THREADS)
    except Exception:
        info["numba"] = None
    try:
        import torch
        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
        info["cuda_available"] = bool(torch.cuda.is_available())
        info["gpu"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except Exception:
        info["torch"] = None
        info["cuda_available"] = False
        info["gpu"] = None
    blender = shutil.which("blender")
    info["blender"] = blender
    return info


def commit():
    """The short hash of the source tree's HEAD (None outside a git checkout), for results to name their code."""
    try:
        r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    except OSError:
        return None
    return r.stdout.strip() or None


def machine_line(m):
    load = m.get("load_average_start")
    end = m.get("load_average_end")
    ls = f"load average {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} (1/5/15 min) at start" if load else "load n/a"
    if end:
        ls += f", {end[0]:.2f} / {end[1]:.2f} / {end[2]:.2f} at end"
    gpu = m.get("gpu") or "no GPU (torch.cuda.is_available() is False)"
    vec = f" ({m['cpu_vectors']})" if m.get("cpu_vectors") else ""
    return (f"Machine: {m['cpu_model']}{vec}, {m['cores']} cores, {ls}; {gpu}; Python {m['python']}, "
            f"numpy {m['numpy']}, numba {m.get('numba')}, torch {m.get('torch')}, {m['platform']}.")


# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------

def integrate(method, source, rays, backend=None, **options):
    """tau of the camera rays ``rays = (o, d, t_near, t_far)`` by the registered integrator
    ``method`` (:mod:`qnet_addon.integrators`; backend None: the best available)."""
    o, d, tn, tf = rays
    return integrators.get(method, backend).integrate(source, o, d, t_min=tn, t_max=tf, **options)


def timed(fn, repeats, warmup=1):
    """(result, median seconds, all seconds): ``warmup`` untimed calls, then ``repeats`` timed ones."""
    out = None
    for _ in range(warmup):
        out = fn()
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, float(statistics.median(times)), [float(t) for t in times]


def _finite(v):
    return v is not None and isinstance(v, (int, float)) and math.isfinite(v)


def _log(msg, quiet=False):
    if not quiet:
        print(f"[report {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def load_sample(name="plume", frame=40):
    """(volume, CameraSpec, info) of a bundled sample."""
    from qnet_addon.io.camera import CameraSpec
    from qnet_addon.cli import load_input

    path = os.path.join(SAMPLES, name, name + ".blend")
    vol, cam, info = load_input(path, frame)
    if cam is None:
        raise QNetError(f"The sample {path!r} has no camera; the report needs the scene camera.")
    scene = {}
    try:
        with open(os.path.join(SAMPLES, name, "scene.json"), encoding="utf-8") as fh:
            scene = json.load(fh)
    except OSError:
        pass
    info = dict(info, sample=name, blend=path, scene=scene)
    return vol, CameraSpec.from_dict(cam), info


def _proxy_label(p):
    search = p.meta.get("auto_search")
    if search:                 # an auto fit: named by its density target, as in bench_production
        peak = float(p.meta.get("training", {}).get("max_density") or 0.0)
        if peak > 0:
            return f"Q-Net auto {100 * search['target_rmse'] / peak:.3g} %"
        return "Q-Net auto"
    grid = p.brick_grid or p.meta.get("bricks")
    h = max(p.hidden)
    if grid and tuple(grid) != (1, 1, 1):
        return f"Q-Net {'x'.join(str(v) for v in grid)} bricks x {h}"
    return f"Q-Net {h}"


# --------------------------------------------------------------------------
# 1. Pareto
# --------------------------------------------------------------------------

def fit_models(vol, cfg, quiet=False):
    """Every proxy of the Pareto plot: [(kind, params, proxy, fit wall seconds)]."""
    from qnet_addon.fitting.train import fit

    out = []
    jobs = [("qnet", n, None, cfg["net_seconds"][n]) for n in cfg["nets"]]
    jobs += [("qnet_bricked", n, grid, cfg["brick_seconds"]) for grid, n in cfg["bricks"]]
    # the auto mode (what the CLI and the Fit button do by default): its job carries the density target
    # (a fraction of the peak) where the others carry their brick grid
    jobs += [("qnet_bricked", "auto", target, secs) for target, secs in cfg.get("autos", ())]
    peak = float(np.max(vol.density))
    for kind, n, grid, secs in jobs:
        if n == "auto":
            kw = dict(neurons="auto", bricks="auto", target_rmse=float(grid) * peak)
            params = {"neurons": "auto", "bricks": "auto", "target_fraction": float(grid)}
        else:
            kw = dict(neurons=n, max_iter=cfg["max_iter"], max_samples=cfg.get("max_samples"))
            if grid is not None:
                kw["bricks"] = grid
            params = {"neurons": n, "bricks": list(grid) if grid else [1, 1, 1]}
        t0 = time.perf_counter()
        p = fit(vol, seconds=secs, seed=0, **kw)
        wall = time.perf_counter() - t0
        out.append((kind, params, p, wall))
        _log(f"fit {kind} {params}: {wall:.1f} s, rmse {p.meta['training']['rmse']:.4f}", quiet)
    return out


def _point(family, label, params, tau, tau_ref, secs, times, floats=None, fit=None, extra=None):
    s = metrics.summary(tau, tau_ref)
    rec = {"family": family, "label": label, "params": params, "time_s": secs, "times_s": times,
           "error": {k: s[k] for k in ("mre_0.01", "mre_0.05", "mre_0.1", "mre_0.15", "mre_std_0.1", "tau_rmse",
                                       "tau_max_abs_error", "T_err_mean", "T_err_p99", "T_err_max")},
           "floats": floats}
    if fit is not None:
        rec["fit"] = fit
    if extra:
        rec.update(extra)
    return rec


def timed_many(fns, repeats, warmup=1):
    """``timed`` for several callables, interleaved repeat by repeat (round robin), so
    that a change in the machine's load hits every one alike: [(result, median, times)]."""
    outs = [None] * len(fns)
    for i, fn in enumerate(fns):
        for _ in range(warmup):
            outs[i] = fn()
    times = [[] for _ in fns]
    for _ in range(max(1, repeats)):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            outs[i] = fn()
            times[i].append(time.perf_counter() - t0)
    return [(o, float(statistics.median(t)), [float(v) for v in t]) for o, t in zip(outs, times)]


def run_pareto(vol, cam, cfg, models, quiet=False):
    from qnet_addon.integrators.raymarch import downsample

    w, h = cfg["resolution"]
    camr = cam.with_resolution(w, h)
    rep = cfg["repeats"]
    n_vox = int(vol.density.size)
    rays = camr.rays

    def dda(v, interp):
        return lambda: integrate("dda", v, rays(), interpolation=interp)

    # The exact DDA of every field it integrates, the default (trilinear) first: the reference.
    specs = [dict(family="dda", label=f"DDA {f} (exact)" if f == integrators.DEFAULT_FIELD else f"DDA {f}",
                  params={"interpolation": f}, fn=dda(vol, f), floats=n_vox)
             for f, _, _ in integrators.field_items("dda")]
    for f in cfg["down"]:
        dv = downsample(vol, f)
        specs.append(dict(family="dda_down", label=f"DDA trilinear on {f}x down-sampled grid", params={"factor": f},
                          fn=dda(dv, "trilinear"), floats=int(dv.density.size)))
    for method in (m for m in integrators.methods() if integrators.get(m).baseline):
        for n in cfg["fixed_n"]:
            def f(n=n, method=method):
                return integrate(method, vol, rays(), n_samples=n, seed=0)
            specs.append(dict(family=f"march_{method}", label=f"{integrators.get(method).label} N={n}",
                              params={"n_samples": n, "method": method}, fn=f, floats=n_vox))
    from bench.bench_kernels import sampled_work_units   # units per ray, counted by the reference's slab tests

    qnet_backend = integrators.get("qnet").backend          # the one integrate("qnet", ...) runs here
    for kind, params, p, fit_s in models:
        def f(p=p):
            return integrate("qnet", p, rays())
        tr = p.meta.get("training", {})
        fit = {"seconds_wall": fit_s, "seconds_budget": p.meta.get("seconds_budget"),
               "rmse": tr.get("rmse"), "rmse_rel": tr.get("rmse_rel"), "max_abs": tr.get("max_abs"),
               "method": p.meta.get("method"), "iterations": p.meta.get("iterations")}
        if p.meta.get("auto_search"):
            fit.update(target_rmse=p.meta["auto_search"]["target_rmse"], target_met=p.meta.get("target_met"),
                       stopped=p.meta["auto_search"].get("stopped"))
        units, _ = sampled_work_units(p, *rays())
        hit = units > 0
        specs.append(dict(family=kind, label=_proxy_label(p), params=params, fn=f, floats=int(p.n_floats()), fit=fit,
                          extra={"backend": qnet_backend, "nets": len(p.nets),
                                 "units_per_ray": float(units[hit].mean()) if hit.any() else 0.0}))
    _log(f"timing {len(specs)} methods at {w}x{h}, {rep} rounds", quiet)
    results = timed_many([s_["fn"] for s_ in specs], rep)
    tau_ref = results[0][0]
    points = []
    for s_, (tau, t, ts) in zip(specs, results):
        points.append(_point(s_["family"], s_["label"], s_["params"], tau, tau_ref, t, ts, floats=s_["floats"],
                             fit=s_.get("fit"), extra={"time_min_s": min(ts), **s_.get("extra", {})}))
        _log(f"{s_['label']}: {t * 1e3:.1f} ms, mre {points[-1]['error']['mre_0.1']:.4g}", quiet)
    t_ref = points[0]["time_s"]
    for pt in points:
        pt["speedup_vs_exact_dda"] = t_ref / pt["time_s"] if pt["time_s"] > 0 else None
    return {"resolution": [w, h], "reference": "DDA trilinear (exact), full-resolution grid",
            "voxels": n_vox, "grid_shape": list(vol.density.shape), "repeats": rep, "points": points,
            "timing": "render time per frame = camera rays + integration; one warm-up call each, then the "
                      "methods timed round robin, median of the rounds (time_min_s: the fastest round)",
            "tau_ref_max": float(tau_ref.max()), "tau_ref_mean": float(tau_ref.mean())}, tau_ref


def front(points, key):
    """Labels of the points on the lower-left (time, error) Pareto front."""
    pts = sorted((p for p in points if _finite(p["error"][key])), key=lambda p: (p["time_s"], p["error"][key]))
    best = math.inf
    out = []
    for p in pts:
        if p["error"][key] < best:
            out.append(p["label"])
            best = p["error"][key]
    return out


def best_value(points):
    """The proxy (single net, bricked or auto) with the lowest MRE(0.1) x time: the turntable's,
    the scaling sections' and Blender's comparison point."""
    nets = [p for p in points if p["family"].startswith("qnet")]
    return min(nets, key=lambda p: p["error"]["mre_0.1"] * p["time_s"])


FAMILY_STYLE = {
    "qnet": ("Q-Net single net", "#1f77b4", "circle"),
    "qnet_bricked": ("Q-Net bricked", "#17becf", "square"),
    "dda": ("exact DDA", "#d62728", "triangle"),
    "dda_down": ("DDA on down-sampled grid", "#ff7f0e", "diamond"),
    "march_midpoint": ("fixed-step midpoint", "#2ca02c", "down"),
    "march_jitter": ("fixed-step jittered", "#9467bd", "cross"),
}


def _short(p):
    pr = p["params"]
    f = p["family"]
    if f == "qnet":
        return str(pr["neurons"])
    if f == "qnet_bricked":
        b = pr["bricks"]
        if b == "auto":                      # an auto fit (bench_production): its density target
            return f"auto {pr['target_fraction'] * 100:g}%"
        grid = f"{b[0]}^3" if len(set(b)) == 1 else "x".join(str(v) for v in b)
        return f"{grid}x{pr['neurons']}"
    if f.startswith("march"):
        return f"N{pr['n_samples']}"
    if f == "dda_down":
        return f"/{pr['factor']}"
    return pr.get("interpolation", "")[:4]


def front_staircase(points, key):
    """The Pareto front of :func:`front` as a staircase (x in ms, y) through its points of
    error > 0, ending at the fastest exact point's time (error 0 cannot sit on a log axis,
    but it dominates every slower point: the front stops there).  Returns (xs, ys, t_exact_ms)."""
    on = set(front(points, key))
    pts = sorted((p for p in points if p["label"] in on), key=lambda p: p["time_s"])
    exact = next((p for p in pts if p["error"][key] == 0), None)
    pos = [p for p in pts if p["error"][key] > 0]
    xs, ys = [], []
    for i, p in enumerate(pos):
        x, y = p["time_s"] * 1e3, p["error"][key]
        if i:
            xs.append(x)
            ys.append(ys[-1])
        xs.append(x)
        ys.append(y)
    t_exact = exact["time_s"] * 1e3 if exact is not None else None
    if t_exact is not None and pos:
        xs.append(t_exact)
        ys.append(ys[-1])
    return xs, ys, t_exact


PARETO_PLOTS = (("mre_0.1", "pareto.png", "MRE (slack 0.1)"),
                ("T_err_p99", "pareto_T_p99.png", "transmittance error p99"))


def plot_pareto(pareto, out_dir, plots=PARETO_PLOTS, title="time vs error"):
    """Time-vs-error scatter of ``pareto["points"]`` (families of FAMILY_STYLE), one PNG per
    (error key, file name, y label) of ``plots``, with the front staircase and the exact method as a
    vertical line; ``title`` is followed by the resolution and the exact DDA's time.  Returns
    {error key: file name}."""
    from qnet_addon.plot import scatter_chart

    paths = {}
    for key, name, ylabel in plots:
        series = []
        for fam, (label, color, marker) in FAMILY_STYLE.items():
            pts = [p for p in pareto["points"] if p["family"] == fam and p["error"][key] > 0]
            if not pts:
                continue
            series.append({"label": label, "x": [p["time_s"] * 1e3 for p in pts], "y": [p["error"][key] for p in pts],
                           "labels": [_short(p) for p in pts], "color": color, "marker": marker})
        w, h = pareto["resolution"]
        ref = next(p for p in pareto["points"] if p["label"] == "DDA trilinear (exact)")
        xs, ys, t_exact = front_staircase(pareto["points"], key)
        if len(xs) > 1:
            series.append({"label": "Pareto front", "x": xs, "y": ys, "style": "line", "color": "#8c8c8c"})
        errs = [p["error"][key] for p in pareto["points"] if p["error"][key] > 0]
        if t_exact is not None and errs:
            # the exact method (error 0) as a vertical line at its time, across the plotted errors
            series.append({"label": f"exact (error 0), {t_exact:.0f} ms", "x": [t_exact, t_exact],
                           "y": [min(errs), max(errs)], "style": "line", "color": "#d62728"})
        path = os.path.join(out_dir, name)
        scatter_chart(series, title=f"{title}, {w}x{h} (exact trilinear DDA: error 0, {ref['time_s'] * 1e3:.0f} ms)",
                      xlabel="render time per frame [ms] (log)", ylabel=ylabel + " (log)", path=path,
                      size=(960, 600), pareto=False)
        paths[key] = name
    return paths


# --------------------------------------------------------------------------
# 2. turntable
# --------------------------------------------------------------------------

def run_turntables(vol, cam, proxy, cfg, out_dir, quiet=False):
    from qnet_addon.plot import line_chart
    from qnet_addon.turntable import fit_distance, run_turntable

    w, h = cfg["tt_resolution"]
    base = cam.with_resolution(w, h)
    centre, dist = fit_distance(vol.world_corners("trilinear"), base)

    reps = int(cfg.get("tt_repeats", 1))
    steps_log = []

    def render_view(c):
        # the fastest of ``reps`` renders of each method (robust on a loaded machine), and the DDA's
        # cell count (its cost, free of timing noise)
        r = c.rays()
        qs, ds = [], []
        for _ in range(reps):
            t0 = time.perf_counter()
            tq = integrate("qnet", proxy, r)
            t1 = time.perf_counter()
            td, st = integrate("dda", vol, r, return_steps=True)
            t2 = time.perf_counter()
            qs.append(t1 - t0)
            ds.append(t2 - t1)
        steps_log.append(int(st.sum()))
        return {"dda": td, "qnet": tq, "dda_s": min(ds), "qnet_s": min(qs)}

    tt_dir = os.path.join(out_dir, "turntable")
    res = {"resolution": [w, h], "step_deg": cfg["tt_step"], "centre": list(map(float, centre)),
           "distance": float(dist), "model": _proxy_label(proxy), "axes": {}, "repeats_per_view": reps,
           "timing": f"per view: the fastest of {reps} renders of each method (dda_steps: cells the DDA visited)"}
    for axis in cfg["tt_axes"]:
        t0 = time.perf_counter()
        steps_log.clear()
        r = run_turntable(base, centre, dist, axis, render_view, tt_dir, step_deg=cfg["tt_step"], write_images=False)
        recs = [{k: r_[k] for k in ("angle_deg", "elevation_deg", "qnet_s", "dda_s", "speedup", "mre_0.1",
                                     "mre_std_0.1", "T_err_p99", "n_pixels")} for r_ in r.records]
        for rec, st in zip(recs, steps_log):
            rec["dda_steps"] = st
        res["axes"][axis] = {"views": recs, "mean": r.mean(), "seconds": time.perf_counter() - t0,
                             "csv": os.path.relpath(r.csv_path, out_dir),
                             "plots": {k: os.path.relpath(v, out_dir) for k, v in r.plot_paths.items()}}
        _log(f"turntable {axis}: {len(recs)} views, {time.perf_counter() - t0:.1f} s", quiet)
    # combined charts
    tser, eser = [], []
    for axis, a in res["axes"].items():
        ang = [v["angle_deg"] for v in a["views"]]
        tser.append({"label": f"DDA {axis}", "x": ang, "y": [v["dda_s"] * 1e3 for v in a["views"]]})
        tser.append({"label": f"Q-Net {axis}", "x": ang, "y": [v["qnet_s"] * 1e3 for v in a["views"]]})
        eser.append({"label": f"{axis}", "x": ang, "y": [v["mre_0.1"] for v in a["views"]]})
    line_chart(tser, title=f"time vs view angle, {w}x{h} ({res['model']} vs trilinear DDA)", xlabel="angle [deg]",
               ylabel="time per view [ms]", path=os.path.join(out_dir, "turntable_time.png"), size=(960, 540))
    line_chart(eser, title=f"Q-Net error vs view angle ({res['model']})", xlabel="angle [deg]",
               ylabel="MRE (slack 0.1)", path=os.path.join(out_dir, "turntable_error.png"), size=(960, 540))
    sser = [{"label": f"{axis}", "x": [v["angle_deg"] for v in a["views"]], "y": [v["dda_steps"] for v in a["views"]]}
            for axis, a in res["axes"].items()]
    line_chart(sser, title=f"DDA cells visited vs view angle, {w}x{h} (cost without timing noise)",
               xlabel="angle [deg]", ylabel="cells visited per frame", path=os.path.join(out_dir, "turntable_steps.png"),
               size=(960, 540))
    res["plots"] = {"time": "turntable_time.png", "error": "turntable_error.png", "steps": "turntable_steps.png"}
    # DDA cost near multiples of 45 degrees against the rest (per axis)
    for axis, a in res["axes"].items():
        near = [v["dda_s"] for v in a["views"] if min(v["angle_deg"] % 45, 45 - v["angle_deg"] % 45) < 1e-6
                and v["angle_deg"] % 90 != 0]
        on90 = [v["dda_s"] for v in a["views"] if v["angle_deg"] % 90 == 0]
        a["dda_s_at_odd45_median"] = float(np.median(near)) if near else None
        sn = [v["dda_steps"] for v in a["views"] if min(v["angle_deg"] % 45, 45 - v["angle_deg"] % 45) < 1e-6
              and v["angle_deg"] % 90 != 0]
        s9 = [v["dda_steps"] for v in a["views"] if v["angle_deg"] % 90 == 0]
        a["dda_steps_at_odd45_mean"] = float(np.mean(sn)) if sn else None
        a["dda_steps_at_90_mean"] = float(np.mean(s9)) if s9 else None
        a["dda_steps_range"] = [int(min(v["dda_steps"] for v in a["views"])), int(max(v["dda_steps"] for v in a["views"]))]
        a["dda_s_at_90_median"] = float(np.median(on90)) if on90 else None
        qs = [v["qnet_s"] for v in a["views"]]
        ds = [v["dda_s"] for v in a["views"]]
        a["qnet_s_range"] = [float(min(qs)), float(max(qs))] if qs else None
        a["dda_s_range"] = [float(min(ds)), float(max(ds))] if ds else None
    return res


# --------------------------------------------------------------------------
# 3. scaling
# --------------------------------------------------------------------------

def run_scaling(vol, cam, proxy, cfg, quiet=False):
    from qnet_addon.integrators.raymarch import upsample

    rep = cfg["repeats"]
    out = {"model": _proxy_label(proxy), "pixels": [], "voxels": [], "pool": None}
    for (w, h) in cfg["pixels"]:
        c = cam.with_resolution(w, h)
        r = max(1, rep if w * h <= 320 * 240 else min(rep, 3))

        def fq():
            return integrate("qnet", proxy, c.rays())

        def fd(interp):
            return lambda: integrate("dda", vol, c.rays(), interpolation=interp)
        (_, tq, _), (_, tdt, _), (_, tdn, _) = timed_many([fq, fd("trilinear"), fd("nearest")], r)
        out["pixels"].append({"width": w, "height": h, "pixels": w * h, "qnet_s": tq, "dda_trilinear_s": tdt,
                              "dda_nearest_s": tdn})
    _log("scaling: pixels done", quiet)
    w, h = cfg["resolution"]
    c = cam.with_resolution(w, h)
    for f in cfg["voxel_up"]:
        v = vol if f == 1 else upsample(vol, f)

        def fd():
            return integrate("dda", v, c.rays(), interpolation="trilinear", return_steps=True)

        def fq():
            return integrate("qnet", proxy, c.rays())
        ((_, steps), td, _), (_, tq, _) = timed_many([fd, fq], rep)
        out["voxels"].append({"factor": f, "grid_shape": list(v.density.shape), "voxels": int(v.density.size),
                              "dda_trilinear_s": td, "qnet_s": tq, "dda_cell_steps": int(steps.sum()),
                              "proxy_floats": int(proxy.n_floats())})
        del v
    _log("scaling: voxels done", quiet)
    out["pool"] = run_pool(vol, cam, proxy, cfg, quiet)
    return out


def run_pool(vol, cam, proxy, cfg, quiet=False):
    try:
        from qnet_addon import pool
    except Exception as exc:  # pragma: no cover - the pool is part of the library
        return {"available": False, "note": f"qnet_addon.pool could not be imported ({exc})."}
    w, h = cfg["pool_resolution"]
    c = cam.with_resolution(w, h)
    rows = []
    for method in integrators.COMPARE:
        # in-process reference (no pool)
        source = vol if integrators.get(method).source == "volume" else proxy
        _, t_in, _ = timed(lambda: integrate(method, source, c.rays()), cfg["repeats"])
        rows.append({"method": method, "workers": 0, "schedule": "in-process", "chunk": None, "wall_s": t_in,
                     "render_s": t_in, "setup_s": 0.0})
        combos = [(sch, ch) for sch in cfg["schedules"] for ch in cfg.get("chunks", [4096])
                  if sch == "dynamic" or ch == cfg.get("chunks", [4096])[0]]
        for wk in cfg["workers"]:
            for sch, ch in combos:
                walls, renders, setups = [], [], []
                for _ in range(max(1, min(cfg["repeats"], 3))):
                    r = pool.render(c, method, volume=vol, proxy=proxy, interpolation="trilinear", workers=wk,
                                    schedule=sch, chunk=ch)
                    walls.append(r.timings["wall_s"])
                    renders.append(r.timings["render_s"])
                    setups.append(r.timings["setup_s"])
                rows.append({"method": method, "workers": wk, "schedule": sch, "chunk": ch,
                             "wall_s": statistics.median(walls), "render_s": statistics.median(renders),
                             "setup_s": statistics.median(setups)})
        _log(f"pool {method} done", quiet)
    return {"available": True, "resolution": [w, h], "rows": rows,
            "note": "wall_s = the whole pool.render call (spawned worker processes start each call); "
                    "render_s = wall_s - setup_s (after every worker was ready). workers 0 = in-process call."}


def plot_scaling(sc, out_dir):
    from qnet_addon.plot import line_chart

    px = sc["pixels"]
    line_chart([{"label": "Q-Net " + sc["model"].replace("Q-Net ", ""), "x": [p["pixels"] for p in px],
                 "y": [p["qnet_s"] * 1e3 for p in px]},
                {"label": "DDA trilinear", "x": [p["pixels"] for p in px], "y": [p["dda_trilinear_s"] * 1e3 for p in px]},
                {"label": "DDA nearest", "x": [p["pixels"] for p in px], "y": [p["dda_nearest_s"] * 1e3 for p in px]}],
               title="time vs image pixels", xlabel="pixels (log)", ylabel="time per frame [ms] (log)",
               path=os.path.join(out_dir, "scaling_pixels.png"), xlog=True, ylog=True, size=(800, 480))
    vx = sc["voxels"]
    line_chart([{"label": "Q-Net (same proxy)", "x": [v["voxels"] for v in vx], "y": [v["qnet_s"] * 1e3 for v in vx]},
                {"label": "DDA trilinear", "x": [v["voxels"] for v in vx], "y": [v["dda_trilinear_s"] * 1e3 for v in vx]}],
               title="time vs voxel count (grid upsampled), fixed proxy", xlabel="voxels (log)",
               ylabel="time per frame [ms] (log)", path=os.path.join(out_dir, "scaling_voxels.png"), xlog=True,
               ylog=True, size=(800, 480))
    paths = {"pixels": "scaling_pixels.png", "voxels": "scaling_voxels.png"}
    pool = sc.get("pool") or {}
    if pool.get("available"):
        series = []
        for method in ("dda", "qnet"):
            combos = sorted({(r["schedule"], r.get("chunk") or 0) for r in pool["rows"] if r["workers"] > 0})
            for sch, ch in combos:
                rs = [r for r in pool["rows"] if r["method"] == method and r["schedule"] == sch
                      and (r.get("chunk") or 0) == ch]
                series.append({"label": f"{method} {sch} chunk {ch} (render)", "x": [r["workers"] for r in rs],
                               "y": [r["render_s"] * 1e3 for r in rs]})
            rs = [r for r in pool["rows"] if r["method"] == method and r["schedule"] == combos[0][0]
                  and (r.get("chunk") or 0) == combos[0][1]]
            series.append({"label": f"{method} {combos[0][0]} chunk {combos[0][1]} (wall, with start-up)",
                           "x": [r["workers"] for r in rs], "y": [r["wall_s"] * 1e3 for r in rs]})
        line_chart(series, title=f"pool: time vs workers, {pool['resolution'][0]}x{pool['resolution'][1]}",
                   xlabel="worker processes", ylabel="time [ms] (log)", path=os.path.join(out_dir, "scaling_pool.png"),
                   ylog=True, size=(800, 480))
        paths["pool"] = "scaling_pool.png"
    return paths


# --------------------------------------------------------------------------
# 4. memory
# --------------------------------------------------------------------------

def run_memory(vol, info, pareto):
    n_crop = int(vol.density.size)
    res = (info.get("scene") or {}).get("domain_resolution_per_frame", {}).get(str(info.get("frame")))
    n_dom = int(np.prod(res)) if res else None
    rows = []
    for p in pareto["points"]:
        if p["family"] in ("qnet", "qnet_bricked", "dda_down"):
            rows.append({"label": p["label"], "family": p["family"], "floats": p["floats"],
                         "ratio_vs_cropped_grid": n_crop / p["floats"],
                         "ratio_vs_domain_grid": (n_dom / p["floats"]) if n_dom else None,
                         "mre_0.1": p["error"]["mre_0.1"]})
    f500 = 5 * 500 + 9
    return {"cropped_grid_shape": list(vol.density.shape), "cropped_grid_voxels": n_crop,
            "domain_grid_shape": res, "domain_grid_voxels": n_dom, "rows": rows,
            "floats_formula": "per net 5H + 1 weights + 6 box + 2 scales",
            "dissertation_500_neurons": {"floats": f500, "ratio_vs_cropped_grid": n_crop / f500,
                                         "ratio_vs_domain_grid": (n_dom / f500) if n_dom else None,
                                         "dissertation_ratio": 431}}


def plot_memory(mem, out_dir):
    from qnet_addon.plot import scatter_chart

    series = []
    for fam, (label, color, marker) in FAMILY_STYLE.items():
        rs = [r for r in mem["rows"] if r["family"] == fam and r["mre_0.1"] > 0]
        if rs:
            series.append({"label": label, "x": [r["floats"] for r in rs], "y": [r["mre_0.1"] for r in rs],
                           "labels": [f"{r['ratio_vs_cropped_grid']:.0f}x" for r in rs], "color": color,
                           "marker": marker})
    scatter_chart(series, title=f"memory vs error (cropped grid {mem['cropped_grid_voxels']} floats; labels: grid/model)",
                  xlabel="floats stored (log)", ylabel="MRE (slack 0.1) (log)", path=os.path.join(out_dir, "memory.png"),
                  size=(800, 480), pareto=True)
    return {"memory": "memory.png"}


# --------------------------------------------------------------------------
# 5. GPU
# --------------------------------------------------------------------------

def run_gpu(vol, cam, proxy, cfg, quiet=False):
    try:
        import torch
    except Exception as exc:
        return {"available": False, "note": f"torch is not importable ({exc}); no GPU figures."}
    if not torch.cuda.is_available():
        return {"available": False,
                "note": "No GPU on this machine (torch.cuda.is_available() is False): the GPU section was not run. "
                        "Every time in this report is CPU."}
    w, h = cfg["gpu_resolution"]
    c = cam.with_resolution(w, h)
    r = c.rays()
    res = {"available": True, "device": torch.cuda.get_device_name(0), "resolution": [w, h], "rows": []}

    def sync_wrap(fn):
        def f():
            out = fn()
            torch.cuda.synchronize()
            return out
        return f
    try:
        tq, t, _ = timed(sync_wrap(lambda: integrate("qnet", proxy, r, backend="torch", device="cuda")), 3)
        tr = integrate("qnet", proxy, r, backend="numpy")
        res["rows"].append({"method": f"{_proxy_label(proxy)} torch cuda (all rays batched)", "time_s": t,
                            "max_abs_vs_numpy": float(np.max(np.abs(tq - tr)))})
        ref = integrate("dda", vol, r, interpolation="trilinear")
        for n in (64, 256):
            tm, t, _ = timed(sync_wrap(lambda n=n: integrate("midpoint", vol, r, backend="torch", n_samples=n,
                                                             device="cuda")), 3)
            s = metrics.summary(tm, ref)
            res["rows"].append({"method": f"fixed-step midpoint N={n} torch cuda (grid_sample; stands in for a CUDA "
                                          f"DDA, the library has none)", "time_s": t, "mre_0.1": s["mre_0.1"]})
        _, t, _ = timed(lambda: integrate("dda", vol, r, interpolation="trilinear"), 3)
        res["rows"].append({"method": "exact DDA trilinear (CPU, numba) for comparison", "time_s": t})
    except Exception as exc:
        res["error"] = f"{type(exc).__name__}: {exc}"
    return res


# --------------------------------------------------------------------------
# 6. Blender
# --------------------------------------------------------------------------

def _scratch_sample(name, tmp):
    """A scratch copy of the sample and of render_reference.py (which writes beside itself)."""
    shutil.copy2(os.path.join(SAMPLES, "render_reference.py"), os.path.join(tmp, "render_reference.py"))
    src = os.path.join(SAMPLES, name)
    dst = os.path.join(tmp, name)
    os.makedirs(dst)
    for entry in os.listdir(src):
        p = os.path.join(src, entry)
        if entry.endswith(".blend") or entry == "scene.json":
            shutil.copy2(p, dst)
        elif os.path.isdir(p) and entry.endswith("_cache"):
            shutil.copytree(p, os.path.join(dst, entry))
    return os.path.join(tmp, "render_reference.py")


def run_blender(info, cfg, tau_ref, target, quiet=False, blender=None):
    blender = blender or shutil.which("blender")
    if not blender:
        return {"available": False, "note": "No `blender` binary on PATH: Cycles was not timed."}
    name = info["sample"]
    frame = int(info.get("frame") or 40)
    h, w = tau_ref.shape
    res = {"available": True, "binary": blender, "resolution": [w, h], "target": target, "rows": [],
           "note": "Cycles CPU, absorption-only material, white world; T = exp(-tau) per pixel centre. "
                   "wall_s = the whole blender subprocess (start-up, loading the scene and cache, render, writing); "
                   "render_s = Cycles' render call as timed by render_reference.py."}
    try:
        v = subprocess.run([blender, "--version"], capture_output=True, text=True, timeout=60)
        res["version"] = (v.stdout.strip().splitlines() or [""])[0]
    except Exception:
        res["version"] = None
    T_ref = np.exp(-tau_ref)
    with tempfile.TemporaryDirectory(prefix="qnet_report_blender_") as tmp:
        script = _scratch_sample(name, tmp)
        for samples, step in cfg["blender_ladder"][: cfg["blender_max"]]:
            tag = f"_r{samples}_{step:g}".replace(".", "p")
            cmd = [blender, "-b", "--factory-startup", "--python", script, "--", "--only", name, "--frames", str(frame),
                   "--samples", str(samples), "--step-rate", str(step), "--tag", tag, "--res", f"{w}x{h}"]
            t0 = time.perf_counter()
            try:
                pr = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
            except subprocess.TimeoutExpired:
                res["rows"].append({"samples": samples, "step_rate": step, "error": "timed out"})
                break
            wall = time.perf_counter() - t0
            stem = os.path.join(tmp, name, f"cycles_T_f{frame:04d}{tag}")
            if pr.returncode != 0 or not os.path.exists(stem + ".npy"):
                res["rows"].append({"samples": samples, "step_rate": step, "wall_s": wall,
                                    "error": f"blender exited {pr.returncode}: {(pr.stderr or pr.stdout)[-400:]}"})
                break
            T = np.load(stem + ".npy").astype(np.float64)
            with open(stem + ".json", encoding="utf-8") as fh:
                js = json.load(fh)
            tau_c = -np.log(np.clip(T, 1e-7, 1.0))
            s = metrics.summary(tau_c, tau_ref)
            row = {"samples": samples, "step_rate": step, "wall_s": wall, "render_s": js.get("render_seconds"),
                   "mre_0.1": s["mre_0.1"], "T_err_p99": float(np.percentile(np.abs(T - T_ref), 99)),
                   "T_err_mean": float(np.mean(np.abs(T - T_ref)))}
            res["rows"].append(row)
            _log(f"Cycles {samples} spp step {step}: wall {wall:.1f} s, render {row['render_s']} s, "
                 f"mre {row['mre_0.1']:.4f}", quiet)
            met = [r for r in res["rows"] if "mre_0.1" in r and target is not None and r["mre_0.1"] <= target]
            if met and len(res["rows"]) >= cfg.get("blender_min", 1):
                break
    ok = [r for r in res["rows"] if "mre_0.1" in r and target is not None and r["mre_0.1"] <= target]
    res["matching"] = ok[0] if ok else None
    return res


# --------------------------------------------------------------------------
# summary
# --------------------------------------------------------------------------

def _ms(s):
    return f"{s * 1e3:.1f}" if s < 10 else f"{s * 1e3:.0f}"


def _g(v, nd=3):
    if v is None:
        return "–"
    if v == 0:
        return "0"
    return f"{v:.{nd}g}"


def _steps(a, key):
    v = a.get(key)
    if v is None:
        return "–"
    if isinstance(v, list):
        return f"{v[0]}–{v[1]}"
    return f"{v:.0f}"


def headline_table(pareto):
    lines = ["| method | floats | fit s (budget) | train RMSE | units / ray | frame ms | vs exact DDA | MRE 0.1 "
             "| T err p99 |",
             "|---|---|---|---|---|---|---|---|---|"]
    for p in pareto["points"]:
        fit = p.get("fit")
        fit_s = f"{fit['seconds_wall']:.1f} ({_g(fit['seconds_budget'])})" if fit else "–"
        rmse = _g(fit["rmse"]) if fit else "–"
        if fit and fit.get("target_met") is False:
            rmse += " (target missed)"
        units = f"{p['units_per_ray']:.1f}" if p.get("units_per_ray") is not None else "–"
        sp = p.get("speedup_vs_exact_dda")
        lines.append(f"| {p['label']} | {p['floats']} | {fit_s} | {rmse} | {units} | {_ms(p['time_s'])} | "
                     f"{sp:.2f}x | {_g(p['error']['mre_0.1'])} | {_g(p['error']['T_err_p99'])} |")
    return "\n".join(lines)


def _qnet_backends(pareto):
    names = sorted({p.get("backend") for p in pareto["points"] if p["family"].startswith("qnet") and p.get("backend")})
    return " / ".join(names) if names else "default"


def _bundled_cycles(sample, frame):
    path = os.path.join(SAMPLES, sample, f"cycles_T_f{int(frame):04d}.json")
    try:
        with open(path, encoding="utf-8") as fh:
            js = json.load(fh)
        js["file"] = os.path.relpath(path, ROOT)
        return js
    except (OSError, ValueError):
        return None


def findings(fig):
    """Plain statements computed from the figures (no interpretation beyond the numbers)."""
    out = []
    pts = fig["pareto"]["points"]
    ref = next(p for p in pts if p["label"] == "DDA trilinear (exact)")
    nets = [p for p in pts if p["family"].startswith("qnet")]
    others = [p for p in pts if not p["family"].startswith("qnet")]
    faster = [p for p in nets if p["time_s"] < ref["time_s"]]
    out.append(f"{len(faster)} of {len(nets)} Q-Net proxies render this view faster than the exact trilinear DDA "
               f"({_ms(ref['time_s'])} ms)" + (": " + ", ".join(f"{p['label']} ({p['speedup_vs_exact_dda']:.2f}x, "
                                                               f"MRE {_g(p['error']['mre_0.1'])})" for p in faster)
                                               if faster else "") + ".")
    on_front = [p["label"] for p in nets if p["label"] in fig["pareto_front"]["mre_0.1"]]
    out.append("Q-Net points on the time/MRE Pareto front: " + (", ".join(on_front) if on_front else "none") + ".")
    for p in sorted(nets, key=lambda q: q["time_s"])[:3]:
        better = [q for q in others if q["error"]["mre_0.1"] <= p["error"]["mre_0.1"]]
        if better:
            q = min(better, key=lambda q: q["time_s"])
            out.append(f"{p['label']} (MRE {_g(p['error']['mre_0.1'])}, {_ms(p['time_s'])} ms): the fastest baseline "
                       f"at least as accurate is {q['label']} (MRE {_g(q['error']['mre_0.1'])}, {_ms(q['time_s'])} ms).")
    sc = fig.get("scaling") or {}
    vx = sc.get("voxels") or []
    if len(vx) >= 2:
        a, b = vx[0], vx[-1]
        out.append(f"Voxels x{b['voxels'] / a['voxels']:.0f} (grid upsampled {b['factor']}x): DDA time x"
                   f"{b['dda_trilinear_s'] / a['dda_trilinear_s']:.2f} (cells visited x"
                   f"{b['dda_cell_steps'] / a['dda_cell_steps']:.2f}); the same proxy's time x"
                   f"{b['qnet_s'] / a['qnet_s']:.2f} (its work does not depend on the grid).")
    px = sc.get("pixels") or []
    if px:
        r = px[-1]
        out.append(f"At {r['width']}x{r['height']}: Q-Net {r['qnet_s'] / r['pixels'] * 1e9:.0f} ns/pixel, trilinear DDA "
                   f"{r['dda_trilinear_s'] / r['pixels'] * 1e9:.0f} ns/pixel, nearest DDA "
                   f"{r['dda_nearest_s'] / r['pixels'] * 1e9:.0f} ns/pixel.")
    tt = fig.get("turntable") or {}
    for axis, a in (tt.get("axes") or {}).items():
        if a.get("dda_steps_at_odd45_mean") and a.get("dda_steps_at_90_mean"):
            out.append(f"Turntable {axis}: DDA cells visited {a['dda_steps_range'][0]}–{a['dda_steps_range'][1]} "
                       f"over the orbit, mean {a['dda_steps_at_odd45_mean']:.0f} at odd multiples of 45° against "
                       f"{a['dda_steps_at_90_mean']:.0f} at multiples of 90°; Q-Net time "
                       f"{_ms(a['qnet_s_range'][0])}–{_ms(a['qnet_s_range'][1])} ms, DDA time "
                       f"{_ms(a['dda_s_range'][0])}–{_ms(a['dda_s_range'][1])} ms.")
    b = fig.get("blender") or {}
    if b.get("available") and b.get("matching"):
        mt = b["matching"]
        bv = fig["best_value"]
        out.append(f"Cycles (CPU) reaches the best-value proxy's MRE ({_g(bv['error']['mre_0.1'])}) at {mt['samples']} "
                   f"spp, step rate {mt['step_rate']:g}: {mt['render_s']} s render, {mt['wall_s']:.1f} s wall, "
                   f"against {_ms(bv['time_s'])} ms for the proxy.")
    g = fig.get("gpu") or {}
    if not g.get("available"):
        out.append("No GPU here: no GPU figures.")
    return out


def write_summary(fig, out_dir):
    m = fig["machine"]
    p = fig["pareto"]
    w, h = p["resolution"]
    bv = fig["best_value"]
    lines = [f"# Speed against error ({fig['mode']} mode)", "",
             machine_line(m), "",
             f"Generated by `python bench/report.py{'' if fig['mode'] == 'full' else ' --' + fig['mode']}` "
             f"in {fig['elapsed_s'] / 60:.1f} min on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime(fig['finished']))}. "
             f"Sample: {fig['input']['sample']} frame {fig['input']['frame']}, its camera at {w}x{h}, grid "
             f"{'x'.join(map(str, p['grid_shape']))} ({p['voxels']} voxels). Every time is a median of {p['repeats']} "
             f"after a warm-up, in one process on this machine, on one thread for every method (the compiled DDA "
             f"included), so the times compare per core; the pool section measures several workers. "
             f"Error against the exact trilinear DDA (the field Blender renders).", "",
             "## Time against error (headline)", "", headline_table(p), "",
             f"Pareto front (time vs MRE 0.1): {', '.join(fig['pareto_front']['mre_0.1'])}.", "",
             "What the numbers say (computed from this run):", ""] + [f"* {t}" for t in findings(fig)] + ["",
             f"Best-value proxy (lowest MRE x time): **{bv['label']}**, {_ms(bv['time_s'])} ms, "
             f"MRE {_g(bv['error']['mre_0.1'])}, {bv['speedup_vs_exact_dda']:.2f}x the exact DDA's speed.", "",
             f"Notes: the exact DDA runs in a compiled (numba) kernel; Q-Net's closed form ran on its "
             f"{_qnet_backends(p)} backend (the best one here; numba is the compiled kernel, numpy the reference) "
             "and the fixed-step marchers are vectorised NumPy (torch for the GPU section). Units / ray: the hidden "
             "units a camera ray that crosses a net evaluates, summed over the nets it crosses (what a frame pays "
             "for). Q-Net fit times are wall-clock budgets (time-limited fits, seed 0), so the larger nets got "
             "fewer iterations per parameter; the auto fits (`neurons='auto', bricks='auto'`, the CLI's and the "
             "Fit button's default) search their own per-brick sizes for the density target named in their label "
             "(% of the peak) and stop when it is met.", "",
             "![pareto](pareto.png)", "", "![pareto, transmittance p99](pareto_T_p99.png)", ""]
    tt = fig.get("turntable")
    if tt and tt.get("error"):
        lines += ["## Turntable", "", f"Failed: {tt['error']}", ""]
    if tt and tt.get("axes"):
        lines += [f"## Turntable ({tt['model']} vs trilinear DDA, {tt['resolution'][0]}x{tt['resolution'][1]}, "
                  f"step {tt['step_deg']:g} deg)", "",
                  "| axis | views | Q-Net ms (min–max) | DDA ms (min–max) | DDA ms at 90° multiples | DDA ms at odd 45° "
                  "| DDA cells (min–max) | DDA cells at 90° / odd 45° | mean MRE 0.1 | mean speed-up |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for axis, a in tt["axes"].items():
            mq, md = a["mean"], a
            lines.append(f"| {axis} | {len(a['views'])} | {_ms(a['qnet_s_range'][0])}–{_ms(a['qnet_s_range'][1])} | "
                         f"{_ms(a['dda_s_range'][0])}–{_ms(a['dda_s_range'][1])} | "
                         f"{_ms(md['dda_s_at_90_median']) if md['dda_s_at_90_median'] else '–'} | "
                         f"{_ms(md['dda_s_at_odd45_median']) if md['dda_s_at_odd45_median'] else '–'} | "
                         f"{_steps(md, 'dda_steps_range')} | {_steps(md, 'dda_steps_at_90_mean')} / "
                         f"{_steps(md, 'dda_steps_at_odd45_mean')} | "
                         f"{_g(mq.get('mre_0.1'))} | {_g(mq.get('speedup'))}x |")
        lines += ["", f"Times {tt.get('timing', 'per view: a single render of each method')}; noisy on a shared machine.", "",
                  "![turntable time](turntable_time.png)", "", "![turntable error](turntable_error.png)", ""]
        if "steps" in tt.get("plots", {}):
            lines += ["![turntable cells](turntable_steps.png)", ""]
    sc = fig.get("scaling")
    if sc and sc.get("error"):
        lines += ["## Scaling", "", f"Failed: {sc['error']}", ""]
    if sc and sc.get("pixels"):
        lines += ["## Scaling", "", "| pixels | Q-Net ms | DDA trilinear ms | DDA nearest ms |", "|---|---|---|---|"]
        for r in sc["pixels"]:
            lines.append(f"| {r['width']}x{r['height']} | {_ms(r['qnet_s'])} | {_ms(r['dda_trilinear_s'])} | "
                         f"{_ms(r['dda_nearest_s'])} |")
        lines += ["", "| voxels (grid upsampled) | Q-Net ms (same proxy) | DDA trilinear ms | DDA cell steps |",
                  "|---|---|---|---|"]
        for r in sc["voxels"]:
            lines.append(f"| {'x'.join(map(str, r['grid_shape']))} ({r['factor']}x) | {_ms(r['qnet_s'])} | "
                         f"{_ms(r['dda_trilinear_s'])} | {r['dda_cell_steps']} |")
        pool = sc.get("pool") or {}
        if pool.get("available"):
            lines += ["", f"Pool ({pool['resolution'][0]}x{pool['resolution'][1]}; {pool['note']})", "",
                      "| method | workers | schedule | chunk | wall ms | render ms |", "|---|---|---|---|---|---|"]
            cores = int(m.get("cores") or 0)
            for r in pool["rows"]:
                # with more workers than cores the first ones render while the last still start, so the
                # time after "every worker ready" misses most of the render: only the wall time means much
                over = " (more workers than cores: see wall)" if cores and r["workers"] > cores else ""
                lines.append(f"| {r['method']} | {r['workers']} | {r['schedule']} | {r.get('chunk') or '–'} | "
                             f"{_ms(r['wall_s'])} | {_ms(r['render_s'])}{over} |")
        else:
            lines += ["", f"Pool: {pool.get('note', 'pending')}"]
        lines += ["", "![pixels](scaling_pixels.png)", "", "![voxels](scaling_voxels.png)", ""]
        if pool.get("available"):
            lines += ["![pool](scaling_pool.png)", ""]
    mem = fig.get("memory")
    if mem:
        d5 = mem["dissertation_500_neurons"]
        lines += ["## Memory", "",
                  f"Cropped grid {mem['cropped_grid_voxels']} floats"
                  + (f", whole domain {mem['domain_grid_voxels']}" if mem["domain_grid_voxels"] else "") + ". "
                  f"A 500-neuron net stores {d5['floats']} floats: {d5['ratio_vs_cropped_grid']:.0f}x less than the "
                  f"cropped grid" + (f", {d5['ratio_vs_domain_grid']:.0f}x less than the domain grid"
                                     if d5["ratio_vs_domain_grid"] else "") + " (dissertation: 431x).", "",
                  "| model | floats | grid / model (cropped) | grid / model (domain) | MRE 0.1 |", "|---|---|---|---|---|"]
        for r in mem["rows"]:
            lines.append(f"| {r['label']} | {r['floats']} | {r['ratio_vs_cropped_grid']:.1f}x | "
                         f"{(str(round(r['ratio_vs_domain_grid'], 1)) + 'x') if r['ratio_vs_domain_grid'] else '–'} | "
                         f"{_g(r['mre_0.1'])} |")
        lines += ["", "![memory](memory.png)", ""]
    g = fig.get("gpu") or {}
    lines += ["## GPU", ""]
    if g.get("available"):
        lines += [f"{g['device']}, {g['resolution'][0]}x{g['resolution'][1]}:", ""]
        for r in g["rows"]:
            lines.append(f"* {r['method']}: {_ms(r['time_s'])} ms")
        if g.get("error"):
            lines.append(f"* error: {g['error']}")
    else:
        lines.append(g.get("note", "not run"))
    lines.append("")
    b = fig.get("blender") or {}
    lines += ["## Blender (Cycles)", ""]
    if b.get("available"):
        lines += [f"{b.get('version')}, {b['resolution'][0]}x{b['resolution'][1]}, target MRE 0.1 <= "
                  f"{_g(b['target'])} ({bv['label']}, {_ms(bv['time_s'])} ms). {b['note']}", "",
                  "| samples | step rate | wall s | Cycles render s | MRE 0.1 | T err p99 |", "|---|---|---|---|---|---|"]
        for r in b["rows"]:
            if "mre_0.1" in r:
                lines.append(f"| {r['samples']} | {r['step_rate']:g} | {r['wall_s']:.1f} | {r['render_s']} | "
                             f"{_g(r['mre_0.1'])} | {_g(r['T_err_p99'])} |")
            else:
                lines.append(f"| {r['samples']} | {r['step_rate']:g} | – | – | {r.get('error')} | |")
        ref = _bundled_cycles(fig["input"]["sample"], fig["input"]["frame"])
        if ref:
            lines += ["", f"For scale: the bundled reference render (`{ref['file']}`: {ref['samples']} spp, step rate "
                          f"{ref['volume_step_rate']:.2g}, {ref['resolution_x']}x{ref['resolution_y']}) took "
                          f"{ref['render_seconds']} s of Cycles render time when it was made (not re-timed here)."]
        mt = b.get("matching")
        if mt:
            lines += ["", f"Cycles reaches the proxy's error at {mt['samples']} spp, step rate {mt['step_rate']:g}: "
                          f"{mt['render_s']} s render ({mt['wall_s']:.1f} s wall) against {_ms(bv['time_s'])} ms."]
        else:
            lines += ["", "No Cycles setting tried reached the proxy's error."]
    else:
        lines.append(b.get("note", "not run"))
    lines += ["", "Files: `figures.json` (every figure), " + ", ".join(f"`{f}`" for f in fig["files"]["png"]) + "."]
    text = "\n".join(lines) + "\n"
    with open(os.path.join(out_dir, "summary.md"), "w", encoding="utf-8") as fh:
        fh.write(text)
    return text


# --------------------------------------------------------------------------
# entry
# --------------------------------------------------------------------------

def build_parser():
    ap = argparse.ArgumentParser(prog="python bench/report.py", description=__doc__.split("\n\n")[0])
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--quick", action="store_true", help="smaller sizes and budgets (a few minutes)")
    g.add_argument("--tiny", action="store_true", help="toy sizes for the test suite (well under a minute)")
    ap.add_argument("--out", default=None,
                    help="output folder (default: the committed report/ for the full run; out/report_quick/ or "
                         "out/report_tiny/, which git ignores, for --quick and --tiny, so they never overwrite it)")
    ap.add_argument("--sample", default="plume", help="bundled sample (default plume)")
    ap.add_argument("--frame", type=int, default=40)
    ap.add_argument("--no-blender", action="store_true", help="skip the Cycles section")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--resummarise", action="store_true",
                    help="only rewrite summary.md (and --docs) from an existing --out/figures.json")
    ap.add_argument("--docs", metavar="PATH", help="also write a copy of summary.md there (e.g. docs/report.md), "
                    "with the image links pointing into --out")
    return ap


def run(mode="full", out="report", sample="plume", frame=40, blender=True, quiet=False):
    cfg = MODES[mode]
    t_start = time.perf_counter()
    os.makedirs(out, exist_ok=True)
    fig = {"mode": mode, "config": cfg, "machine": machine_info(), "started": time.time(), "sections_s": {}}
    # Compare per core: the numba DDA would otherwise use every core while the NumPy
    # closed form and marchers use one.  The pool section measures several workers.
    from qnet_addon.integrators import dda as _dda
    if _dda._numba is not None:
        _dda._numba.set_num_threads(1)
    fig["machine"]["timing_threads"] = 1
    vol, cam, info = load_sample(sample, frame)
    fig["input"] = {"sample": sample, "frame": info.get("frame", frame), "blend": os.path.relpath(info["blend"], ROOT),
                    "grid_shape": list(vol.density.shape), "camera_resolution": list(cam.image_size())}

    def section(name, fn, fallback=None):
        # a failing later section is recorded (and the rest of the report still written); the fits and the
        # Pareto section are the report's core and propagate their errors
        t0 = time.perf_counter()
        try:
            r = fn()
        except Exception as exc:
            if fallback is None:
                raise
            import traceback

            traceback.print_exc()
            r = dict(fallback, error=f"{type(exc).__name__}: {exc}")
            _log(f"section {name} failed: {r['error']}", quiet)
        fig["sections_s"][name] = time.perf_counter() - t0
        return r

    models = section("fits", lambda: fit_models(vol, cfg, quiet))
    pareto, tau_ref = section("pareto", lambda: run_pareto(vol, cam, cfg, models, quiet))
    fig["pareto"] = pareto
    fig["pareto_front"] = {k: front(pareto["points"], k) for k in HEADLINE_KEYS}
    bv = best_value(pareto["points"])
    fig["best_value"] = {k: bv[k] for k in ("label", "time_s", "error", "floats", "speedup_vs_exact_dda")}
    proxy = next(p for kind, params, p, _ in models if _proxy_label(p) == bv["label"])
    pngs = list(plot_pareto(pareto, out).values())
    fig["turntable"] = section("turntable", lambda: run_turntables(vol, cam, proxy, cfg, out, quiet),
                               {"axes": {}, "plots": {}})
    pngs += list(fig["turntable"]["plots"].values())
    for a in fig["turntable"]["axes"].values():
        pngs += list(a["plots"].values())
    fig["scaling"] = section("scaling", lambda: run_scaling(vol, cam, proxy, cfg, quiet),
                             {"model": _proxy_label(proxy), "pixels": [], "voxels": [], "pool": None})
    if fig["scaling"]["pixels"]:
        pngs += list(plot_scaling(fig["scaling"], out).values())
    fig["memory"] = run_memory(vol, info, pareto)
    pngs += list(plot_memory(fig["memory"], out).values())
    fig["gpu"] = section("gpu", lambda: run_gpu(vol, cam, proxy, cfg, quiet), {"available": False, "note": "failed"})
    if blender:
        fig["blender"] = section("blender", lambda: run_blender(info, cfg, tau_ref, bv["error"]["mre_0.1"], quiet),
                                 {"available": False, "note": "the Cycles section failed"})
    else:
        fig["blender"] = {"available": False, "note": "Skipped (--no-blender)."}
    fig["machine"]["load_average_end"] = _load()
    fig["finished"] = time.time()
    fig["elapsed_s"] = time.perf_counter() - t_start
    fig["files"] = {"png": pngs, "summary": "summary.md", "figures": "figures.json"}
    write_summary(fig, out)
    tmp = os.path.join(out, ".figures.json.tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(fig, fh, indent=1, default=_json_default, allow_nan=True)
    os.replace(tmp, os.path.join(out, "figures.json"))
    _log(f"done in {fig['elapsed_s']:.0f} s -> {out}", quiet)
    return fig


def write_docs_copy(out_dir, path):
    """summary.md copied to ``path`` with its relative image links re-pointed at ``out_dir``."""
    import re

    with open(os.path.join(out_dir, "summary.md"), encoding="utf-8") as fh:
        text = fh.read()
    rel = os.path.relpath(os.path.abspath(out_dir), os.path.dirname(os.path.abspath(path))).replace(os.sep, "/")
    text = re.sub(r"\]\((?!https?:|/)([^)]+)\)", lambda m: f"]({rel}/{m.group(1)})", text)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(text)


def default_out(mode):
    """Where a mode writes without --out: only the full run replaces the committed report/."""
    return os.path.join(ROOT, "report") if mode == "full" else os.path.join(ROOT, "out", f"report_{mode}")


def main(argv=None):
    args = build_parser().parse_args(argv)
    mode = "tiny" if args.tiny else "quick" if args.quick else "full"
    if args.out is None:
        args.out = default_out(mode)

    def job():
        if args.resummarise:
            with open(os.path.join(args.out, "figures.json"), encoding="utf-8") as fh:
                write_summary(json.load(fh), args.out)
        else:
            run(mode, args.out, args.sample, args.frame, blender=not args.no_blender, quiet=args.quiet)
        if args.docs:
            write_docs_copy(args.out, args.docs)
    return exit_status(job)


def exit_status(job):
    """Run a bench command's ``job()``: 0, or 2 with its one-sentence error on stderr."""
    try:
        job()
    except QNetError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
