"""Kernel costs side by side, one core: the Q-Net closed form and the DDA on the plume's camera.

One process, one thread (``numba.set_num_threads(1)``, one torch thread), every
case timed round-robin ``--repeats`` times; the tables give the minimum per
case of CPU time (``time.process_time``: what the case cost this process,
less sensitive than wall time to other processes on a shared machine) and
the wall-clock minimum, plus ratios.

* **Q-Net, per ray x unit, old and new kernel side by side.**  Two proxies:
  the plume (``samples/plume``, frame 40) through its camera with a bricked
  proxy (``--proxy``, default bench/results/plume_bricks_4x4x4x16.npz, fitted
  with ``qnet_addon.fit(vol, neurons=16, bricks=(4, 4, 4), seconds=60)`` when
  missing); and what the auto fitter makes of a production-like volume
  (``--auto-sample``, default ``samples/smoke128`` at ``--auto-scale`` 0.5 of
  its camera; ``--auto-proxy``, default bench/results/smoke128_auto.npz,
  fitted with ``fit(vol, neurons="auto", bricks="auto", seconds=20)`` when
  missing: 8^3-voxel bricks of 8-64 units).  Work = sum over rays of (net
  segments crossed x units), counted exactly from the reference's slab
  tests.  Forms: the NumPy float64 reference (plume only: it takes seconds on
  1754 nets), the numba kernel of this tree, and the numba kernel as it was
  at ``--baseline`` (default 2c1ed6b, before issue 10's SIMD work; its source
  is read with ``git show`` and imported from a temporary directory).
* **The unit loop alone and its hardware context**, per lane on 2^14 lanes
  taken from the auto proxy's real queue (a0, delta, y_scale w2 L): the new
  kernel's SIMD loop (``kernel_numba._units_eval``), the baseline's batch
  (``_units_sum``), the bare unit formula ``log1p(expm1(D) / (1 + exp(a))) / D``
  in NumPy float64 and float32 (2M lanes), and the throughput of a 512-bit FMA and of a
  512-bit division per lane (what one lane-op of the kernel costs at best).
  The 512-bit code is checked, not assumed: the count of zmm instructions in
  the compiled unit loop and ray-setup pass is reported.
* **Why not float32:** per ray, sum |unit term| / |tau| (the cancellation
  that multiplies a per-unit relative error; quantiles over the rays).
* **DDA, cell steps/s** with and without empty-space skipping (nearest and
  trilinear; the step count is the same, skipping or not).
* **Frames:** exact trilinear DDA (with skipping) vs the proxy (numba) and
  the proxy's tau MRE(0.1) against that DDA.

    python bench/bench_kernels.py [--repeats 5] [--scale 1] [--baseline 2c1ed6b] [--out bench/results/kernels.json]
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

if __name__ == "__main__":
    # One thread means one, BLAS included: OpenBLAS's helper threads spin for about 0.1 s after each
    # threaded call (the rays' 3x3 transforms), and process_time counts them.  On a 2-core AMD EPYC
    # that doubled the CPU time of one-thread kernels against their wall time.  (Set before numpy
    # loads, and only when run as a script: the benches that import this module keep their threads.)
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)

from bench_dda import camera_rays, load_plume  # noqa: E402
from report import cpu_model, cpu_vectors  # noqa: E402  (the machine the results name)

from qnet_addon.integrators import dda  # noqa: E402
from qnet_addon.metrics import mre  # noqa: E402
from qnet_addon.proxy import closed_form, load_proxy  # noqa: E402

DEFAULT_PROXY = os.path.join(HERE, "results", "plume_bricks_4x4x4x16.npz")
DEFAULT_AUTO_PROXY = os.path.join(HERE, "results", "smoke128_auto.npz")
BASELINE = "2c1ed6b"     # kernel_numba.py before issue 10's SIMD work


def work_units(proxy, o, d, tn, tf, per_ray=False):
    """Sum over rays of (net segments crossed x units of that net), from the reference's slab tests;
    ``per_ray=True``: that count for each ray instead (int64, the rays' shape flattened)."""
    _, xo, xd, ok, s_min, s_max = closed_form._rays_to_index(proxy, o, d, tn, tf)
    counts = np.zeros(ok.shape, dtype=np.int64)
    for net, b0, b1 in closed_form._BrickPlanes(proxy.nets).intervals(xo, xd, s_min, s_max):
        counts += ((b1 > b0) & ok) * net.hidden
    return counts.reshape(-1) if per_ray else int(counts.sum())


def sampled_work_units(proxy, o, d, tn, tf, budget=3e8):
    """(units per ray on every k-th ray, k): :func:`work_units` costs nets x rays, minutes for a proxy of
    40,000 nets at 640 x 360; above ``budget`` of that work it counts every k-th ray (the mean per
    crossing ray is a statistic; a total scales by k)."""
    o, d = np.broadcast_arrays(np.asarray(o, dtype=np.float64), np.asarray(d, dtype=np.float64))
    n = o[..., 0].size
    every = max(1, int(np.ceil(len(proxy.nets) * n / budget)))
    tn, tf = (np.broadcast_to(np.asarray(a, dtype=np.float64), o.shape[:-1]).reshape(-1)[::every] for a in (tn, tf))
    return work_units(proxy, o.reshape(-1, 3)[::every], d.reshape(-1, 3)[::every], tn, tf, per_ray=True), every


def unit_terms(proxy, o, d, tn, tf, lanes=None, seed=0):
    """The reference's per-unit quantities: (a0, delta, y_scale w2 L) of ``lanes`` random queued
    units (all when None), and per ray the cancellation sum |unit term| / |tau| (rays with units)."""
    _, xo, xd, ok, s_min, s_max = closed_form._rays_to_index(proxy, o, d, tn, tf)
    tau = np.zeros(ok.shape)
    absum = np.zeros(ok.shape)
    A0, DL, WL = [], [], []
    for net, b0, b1 in closed_form._BrickPlanes(proxy.nets).intervals(xo, xd, s_min, s_max):
        sel = np.flatnonzero((b1 > b0) & ok)
        if not sel.size:
            continue
        sc = 2.0 / (net.hi - net.lo)
        L = b1[sel] - b0[sel]
        u0 = (xo[sel] - net.lo) * sc - 1.0 + b0[sel, None] * xd[sel] * sc
        a0 = u0 @ net.W1.T + net.b1
        dl = (xd[sel] * sc) @ net.W1.T * L[:, None]
        wl = net.y_scale * net.w2 * L[:, None]
        terms = wl * closed_form.mean_sigmoid(a0, dl)
        tau[sel] += terms.sum(1) + L * (net.y_shift + net.y_scale * net.b2)
        absum[sel] += np.abs(terms).sum(1)
        A0.append(a0.ravel())
        DL.append(dl.ravel())
        WL.append(wl.ravel())
    q = np.stack([np.concatenate(A0), np.concatenate(DL), np.concatenate(WL)])
    if lanes is not None:
        q = q[:, np.random.default_rng(seed).permutation(q.shape[1])[:lanes]]
    live = absum > 0
    return np.ascontiguousarray(q), absum[live] / np.maximum(np.abs(tau[live]), 1e-300)


def load_baseline_kernel(commit):
    """``qnet_addon/proxy/kernel_numba.py`` at ``commit`` as module qnet_addon.proxy._kernel_baseline
    (its file and numba cache in a temporary directory), or None with the reason printed.  Its
    packed-proxy cache gets an attribute of its own, so alternating with this tree's kernel does
    not re-pack every call."""
    try:
        src = subprocess.run(["git", "-C", ROOT, "show", f"{commit}:qnet_addon/proxy/kernel_numba.py"],
                             capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError) as e:
        print(f"baseline kernel {commit} not available ({e}); its rows are left out")
        return None
    folder = os.path.join(tempfile.gettempdir(), f"qnet_kernel_baseline_{commit}")
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, "_kernel_baseline.py")
    if not os.path.exists(path) or open(path, encoding="utf-8").read() != src:
        tmp = path + f".{os.getpid()}.tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(src)
        os.replace(tmp, path)
    name = "qnet_addon.proxy._kernel_baseline"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)

    def packed(proxy):
        key = mod._pack_key(proxy)
        cached = getattr(proxy, "_kernel_pack_baseline", None)
        if cached is None or cached[0] != key:
            cached = (key, mod._Pack(proxy))
            proxy._kernel_pack_baseline = cached
        return cached[1]
    mod.packed = packed
    return mod


def hardware_loops():
    """512-bit throughput loops (the kernel's own vector width): FMAs and divisions per lane."""
    import numba

    from qnet_addon.proxy import kernel_numba as kn
    wide = kn._wide_vectors

    @numba.njit(fastmath={"contract"})
    def fma_loop(x, out, reps):
        # 4 independent chains of 7 FMAs per lane: throughput, not latency
        wide()
        for _ in range(reps):
            for i in range(x.size):
                r = x[i]
                a = r * 0.9 + 0.1
                b = r * 0.8 + 0.2
                c = r * 0.7 + 0.3
                d = r * 0.6 + 0.4
                for _k in range(6):
                    a = a * r + 0.5
                    b = b * r + 0.5
                    c = c * r + 0.5
                    d = d * r + 0.5
                out[i] = (a + b) + (c + d)
        return out

    @numba.njit(fastmath={"contract"})
    def div_loop(x, out, reps):
        # 8 independent divisions per lane (the 15 adds around them are charged to the divisions)
        wide()
        for _ in range(reps):
            for i in range(x.size):
                r = x[i]
                out[i] = (((1.0 / (r + 1.5) + 1.0 / (r + 2.5)) + (1.0 / (r + 3.5) + 1.0 / (r + 4.5)))
                          + ((1.0 / (r + 5.5) + 1.0 / (r + 6.5)) + (1.0 / (r + 7.5) + 1.0 / (r + 8.5))))
        return out
    return fma_loop, div_loop


def zmm_count(py_func, args, **flags):
    """zmm (512-bit) instructions in a fresh, uncached compile of ``py_func`` for ``args``
    (numba cannot inspect code loaded from its cache)."""
    import re

    import numba
    f = numba.njit(**flags)(py_func)
    f(*args)
    asm = "".join(f.inspect_asm().values())
    return len(re.findall(r"%zmm", asm))


def run_round_robin(cases, repeats):
    for c in cases:                 # warm-up (compilation, caches)
        c["fn"]()
        c["cpu"], c["wall"] = [], []
    for _ in range(repeats):
        for c in cases:
            w, p = time.perf_counter(), time.process_time()
            c["fn"]()
            c["cpu"].append(time.process_time() - p)
            c["wall"].append(time.perf_counter() - w)
    for c in cases:
        c["cpu_min"] = min(c["cpu"])
        c["wall_min"] = min(c["wall"])


def get_proxy(vol, path, seconds, auto=False):
    if os.path.exists(path):
        return load_proxy(path), f"loaded {os.path.relpath(path, ROOT)}"
    from qnet_addon import fit
    t = time.perf_counter()
    how = dict(neurons="auto", bricks="auto") if auto else dict(neurons=16, bricks=(4, 4, 4))
    proxy = fit(vol, seconds=seconds, **how)
    proxy.save(path)
    return proxy, (f"fitted in {time.perf_counter() - t:.0f} s ({', '.join(f'{k}={v}' for k, v in how.items())}), "
                   f"saved to {os.path.relpath(path, ROOT)}")


def _rays(sample, frame, scale):
    vol, cam, source = load_plume(sample, frame)
    vol.check_finite()
    o, d, tn, tf, _ = camera_rays(cam, scale)
    h, w = o.shape[:2]
    o, d = np.broadcast_arrays(o, d)
    flat = [np.ascontiguousarray(np.reshape(x, (h * w, -1))) for x in (o, d)]
    return vol, source, (w, h), flat[0], flat[1], np.reshape(tn, -1).copy(), np.reshape(tf, -1).copy()


def _agreement(got, ref):
    """max |got - ref| / max(1e-6 |ref|, 1e-9): <= 1 meets the kernel's contract."""
    return float(np.max(np.abs(got - ref) / np.maximum(np.abs(ref) * 1e-6, 1e-9)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sample", default=os.path.join(ROOT, "samples", "plume"))
    ap.add_argument("--frame", type=int, default=40)
    ap.add_argument("--proxy", default=DEFAULT_PROXY)
    ap.add_argument("--fit-seconds", type=float, default=60.0)
    ap.add_argument("--scale", type=float, default=1.0, help="multiple of the camera's resolution")
    ap.add_argument("--auto-sample", default=os.path.join(ROOT, "samples", "smoke128"))
    ap.add_argument("--auto-proxy", default=DEFAULT_AUTO_PROXY)
    ap.add_argument("--auto-scale", type=float, default=0.5)
    ap.add_argument("--auto-fit-seconds", type=float, default=20.0)
    ap.add_argument("--baseline", default=BASELINE, help="git commit of the old kernel to time side by side")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "kernels.json"))
    args = ap.parse_args(argv)

    import numba
    numba.set_num_threads(1)
    try:
        import torch
        torch.set_num_threads(1)
    except ImportError:
        pass
    from qnet_addon.proxy import kernel_numba as kn
    load_before = os.getloadavg()

    vol, source, (w, h), o, d, tn, tf = _rays(args.sample, args.frame, args.scale)
    proxy, proxy_how = get_proxy(vol, args.proxy, args.fit_seconds)
    avol, asource, (aw, ah), ao, ad, atn, atf = _rays(args.auto_sample, args.frame, args.auto_scale)
    aproxy, aproxy_how = get_proxy(avol, args.auto_proxy, args.auto_fit_seconds, auto=True)
    old = load_baseline_kernel(args.baseline) if args.baseline else None
    proxies = {"plume 4x4x4x16": (proxy, o, d, tn, tf), "smoke128 auto": (aproxy, ao, ad, atn, atf)}
    units = {k: work_units(p, *r) for k, (p, *r) in proxies.items()}

    tau_ref = dda.march(vol, o, d, "trilinear", t_min=tn, t_max=tf)
    agree, err = {}, None
    for k, (p, *r) in proxies.items():
        ref = closed_form.proxy_optical_depth(p, *r[:2], t_min=r[2], t_max=r[3])
        got = kn.proxy_optical_depth_numba(p, *r[:2], t_min=r[2], t_max=r[3])
        agree[k] = {"new": _agreement(got, ref)}
        if old is not None:
            agree[k]["baseline"] = _agreement(old.proxy_optical_depth_numba(p, *r[:2], t_min=r[2], t_max=r[3]), ref)
        if k == "plume 4x4x4x16":
            err = mre(got, tau_ref, 0.1)[0]
    steps = {i: int(dda.march(vol, o, d, i, t_min=tn, t_max=tf, return_steps=True, check_finite=False)[1].sum())
             for i in dda.INTERPOLATIONS}

    # the unit loop alone, on lanes of the auto proxy's real queue
    q, cancel = unit_terms(aproxy, ao, ad, atn, atf, lanes=1 << 14)     # (cache-resident, as the kernel's queue)
    nq = q.shape[1]
    V = np.empty(nq)
    q4 = np.stack([q[0], q[1], np.ones(nq), q[2]])       # the baseline's rows: a0, delta, L, weight
    V4 = np.empty(nq)
    fma_loop, div_loop = hardware_loops()
    ureps = 16

    @numba.njit
    def new_units(Q, V, C, CI, reps):
        n = 0
        for _ in range(reps):
            n += kn._units_eval(Q, V, Q.shape[1], C, CI)
        return n
    rng = np.random.default_rng(0)
    hx = rng.uniform(-0.35, 0.35, 1 << 12)
    hout = np.empty_like(hx)
    hreps = 64
    lanes = 1 << 21
    a64, d64 = rng.normal(size=lanes) * 3, np.abs(rng.normal(size=lanes)) * 3 + 1e-3
    a32, d32 = a64.astype(np.float32), d64.astype(np.float32)

    def formula(a, dd):
        return np.log1p(np.expm1(dd) / (1 + np.exp(a))) / dd

    cases = []
    for k, (p, *r) in proxies.items():
        if k == "plume 4x4x4x16":
            cases.append(dict(name=f"qnet {k}: numpy float64", kind="qnet", work=units[k],
                              fn=lambda p=p, r=r: closed_form.proxy_optical_depth(p, *r[:2], t_min=r[2], t_max=r[3])))
        if old is not None:
            cases.append(dict(name=f"qnet {k}: numba baseline {args.baseline}", kind="qnet", work=units[k],
                              fn=lambda p=p, r=r: old.proxy_optical_depth_numba(p, *r[:2], t_min=r[2], t_max=r[3])))
        cases.append(dict(name=f"qnet {k}: numba kernel", kind="qnet", work=units[k],
                          fn=lambda p=p, r=r: kn.proxy_optical_depth_numba(p, *r[:2], t_min=r[2], t_max=r[3])))
    cases += [
        dict(name="unit loop alone: kernel (_units_eval)", kind="unit", work=nq * ureps,
             fn=lambda: new_units(q, V, kn._CONSTS, kn._ICONSTS, ureps)),
        dict(name="unit formula numpy float64 (2M lanes)", kind="unit", work=lanes, fn=lambda: formula(a64, d64)),
        dict(name="unit formula numpy float32 (2M lanes)", kind="unit", work=lanes, fn=lambda: formula(a32, d32)),
        dict(name="512-bit FMA throughput (per FMA)", kind="unit", work=hx.size * hreps * 28,
             fn=lambda: fma_loop(hx, hout, hreps)),
        dict(name="512-bit division throughput (per division)", kind="unit", work=hx.size * hreps * 8,
             fn=lambda: div_loop(hx, hout, hreps)),
    ]
    if old is not None:
        old_sum, old_consts = old._units_sum, old._consts

        @numba.njit(fastmath=old._FLAGS, error_model="numpy")
        def old_units(A, V, C, CI, reps):
            c, ci = old_consts(C, CI)
            s = 0.0
            for _ in range(reps):
                s += old_sum(A, V, A.shape[1], c, ci)
            return s
        cases.insert(len(cases) - 4, dict(name=f"unit loop alone: baseline {args.baseline} (_units_sum)", kind="unit",
                                          work=nq * ureps, fn=lambda: old_units(q4, V4, old._CONSTS, old._ICONSTS, ureps)))
    for interp in dda.INTERPOLATIONS:
        for skip in (False, True):
            cases.append(dict(name=f"dda {interp} {'skip' if skip else 'no skip'}", kind="dda", work=steps[interp],
                              fn=lambda i=interp, s=skip: dda.march(vol, o, d, i, t_min=tn, t_max=tf,
                                                                   check_finite=False, skip_empty=s)))
    run_round_robin(cases, args.repeats)
    zmm = {"_units_eval": zmm_count(kn._units_eval.py_func, (q, V, nq, kn._CONSTS, kn._ICONSTS),
                                    fastmath=kn._FLAGS, error_model="numpy"),
           "_setup_block": zmm_count(kn._setup_block.py_func,
                                     (o[:256].reshape(-1), d[:256].reshape(-1), tn[:256], tf[:256],
                                      np.ascontiguousarray(proxy.world_to_index[:3]), *kn.packed(proxy).planes,
                                      np.empty(12 * kn._RAYS_PER_TASK)), error_model="numpy")}

    by = {c["name"]: c for c in cases}
    print(f"{source}: grid {tuple(vol.shape)}, camera {w}x{h} ({o.shape[0]} rays); {asource}: grid {tuple(avol.shape)}, "
          f"camera {aw}x{ah} ({ao.shape[0]} rays); one thread, min of {args.repeats} (CPU time; wall in brackets)")
    for k, (p, *r) in proxies.items():
        how = proxy_how if k == "plume 4x4x4x16" else aproxy_how
        print(f"proxy {k}: {len(p.nets)} nets, units {sorted(set(p.hidden))}, {how}; "
              f"{units[k] / r[0].shape[0]:.1f} ray x units per ray; vs numpy: max |diff| / max(1e-6 |tau|, 1e-9) = "
              + ", ".join(f"{n} {v:.3g}" for n, v in agree[k].items()) + " (<= 1 passes)")
    print(f"plume proxy tau MRE(0.1) vs exact trilinear DDA {err:.4f}")
    print(f"{'case':<52}{'ms':>9}{'(wall)':>9}{'per item':>15}")
    rows = []
    for c in cases:
        per = c["cpu_min"] / c["work"]
        if c["kind"] == "dda":
            shown = f"{c['work'] / c['cpu_min'] / 1e6:8.1f} M steps/s"
        else:
            shown = f"{per * 1e9:8.2f} {'ns/ray-unit' if c['kind'] == 'qnet' else 'ns/lane'}"
        print(f"{c['name']:<52}{c['cpu_min'] * 1e3:>9.2f}{c['wall_min'] * 1e3:>9.2f}  {shown}")
        rows.append({k: c[k] for k in ("name", "kind", "work", "cpu_min", "wall_min", "cpu", "wall")})

    def ns(name):
        return by[name]["cpu_min"] / by[name]["work"] * 1e9

    per_unit = {k: {"new": ns(f"qnet {k}: numba kernel")} for k in proxies}
    if old is not None:
        for k in proxies:
            per_unit[k]["baseline"] = ns(f"qnet {k}: numba baseline {args.baseline}")
    ratios = {"qnet numpy / numba (plume)": by["qnet plume 4x4x4x16: numpy float64"]["cpu_min"]
              / by["qnet plume 4x4x4x16: numba kernel"]["cpu_min"]}
    if old is not None:
        for k in proxies:
            ratios[f"qnet {k}: baseline / new kernel"] = per_unit[k]["baseline"] / per_unit[k]["new"]
        ratios["unit loop alone: baseline / new"] = (ns(f"unit loop alone: baseline {args.baseline} (_units_sum)")
                                                     / ns("unit loop alone: kernel (_units_eval)"))
    ratios.update({
        "unit loop alone / 512-bit FMA (lane-ops per unit at FMA throughput)":
            ns("unit loop alone: kernel (_units_eval)") / ns("512-bit FMA throughput (per FMA)"),
        "1 division per unit / unit loop alone (the divider's share)":
            ns("512-bit division throughput (per division)") / ns("unit loop alone: kernel (_units_eval)"),
        "numba ns per ray-unit (plume) / numpy-float32 formula ns per unit":
            per_unit["plume 4x4x4x16"]["new"] / ns("unit formula numpy float32 (2M lanes)"),
        "dda nearest no skip / skip": by["dda nearest no skip"]["cpu_min"] / by["dda nearest skip"]["cpu_min"],
        "dda trilinear no skip / skip": by["dda trilinear no skip"]["cpu_min"] / by["dda trilinear skip"]["cpu_min"],
        "frame: exact trilinear DDA (skip) / proxy (numba)":
            by["dda trilinear skip"]["cpu_min"] / by["qnet plume 4x4x4x16: numba kernel"]["cpu_min"],
        "frame: nearest DDA (skip) / proxy (numba)":
            by["dda nearest skip"]["cpu_min"] / by["qnet plume 4x4x4x16: numba kernel"]["cpu_min"],
    })
    for k, v in ratios.items():
        print(f"  {k}: {v:.2f}")
    cq = np.quantile(cancel, [0.5, 0.9, 0.99, 0.999]).tolist()
    print(f"  zmm instructions: unit loop {zmm['_units_eval']}, ray-setup pass {zmm['_setup_block']} (0: not 512-bit)")
    print("  cancellation sum|unit term| / |tau| per ray (smoke128 auto), quantiles 50/90/99/99.9 %: "
          + ", ".join(f"{v:.3g}" for v in cq) + " (a float32 unit, ~6e-8 relative, meets 1e-6 only below ~10)")
    load_after = os.getloadavg()
    print(f"load average before {load_before[0]:.1f}, after {load_after[0]:.1f} on {os.cpu_count()} cores; "
          f"{cpu_model()} ({cpu_vectors() or 'vector extensions unknown'})")
    report = {"source": source, "grid_shape": list(vol.shape), "image": [w, h], "proxy": proxy_how,
              "proxy_nets": len(proxy.nets), "proxy_units": proxy.hidden,
              "auto_source": asource, "auto_grid_shape": list(avol.shape), "auto_image": [aw, ah],
              "auto_proxy": aproxy_how, "auto_proxy_nets": len(aproxy.nets),
              "auto_proxy_units": sorted(set(aproxy.hidden)), "ray_units": units,
              "baseline": args.baseline if old is not None else None, "ns_per_ray_unit": per_unit,
              "mre_0.1_vs_trilinear_dda": err, "numba_vs_numpy_agreement": agree, "steps": steps,
              "zmm_instructions": zmm, "cancellation_quantiles_50_90_99_999": cq,
              "repeats": args.repeats, "rows": rows, "ratios": ratios,
              "machine": {"cpu_model": cpu_model(), "cpu_vectors": cpu_vectors(),
                          "platform": platform.platform(), "cpu_count": os.cpu_count(), "numpy": np.__version__,
                          "numba": numba.__version__, "load_before": load_before, "load_after": load_after}}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    tmp = args.out + f".{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        json.dump(report, f, indent=1)
        f.write("\n")
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
