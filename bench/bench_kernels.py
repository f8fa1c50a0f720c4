"""Kernel costs side by side, one core: the Q-Net closed form and the DDA on the plume's camera.

One process, one thread (``numba.set_num_threads(1)``, one torch thread), every
case timed round-robin ``--repeats`` times; the tables give the minimum per
case of CPU time (``time.process_time``: what the case cost this process,
less sensitive than wall time to other processes on a shared machine) and
the wall-clock minimum, plus ratios.

* **Q-Net, per ray x unit.**  The plume (``samples/plume``, frame 40) seen
  through its camera; a bricked proxy (``--proxy``, default
  bench/results/plume_bricks_4x4x4x16.npz, fitted with
  ``qnet_addon.fit(vol, neurons=16, bricks=(4, 4, 4), seconds=60)`` when
  missing).  Work = sum over rays of (net segments crossed x units), counted
  exactly from the reference's slab tests.  Forms: the NumPy float64
  reference, the numba kernel; and, for scale, the bare unit formula
  ``log1p(expm1(D) / (1 + exp(a))) / D`` on 2 M lanes in NumPy float64 and
  float32 (the issue's 9.3 and 3.0 ns: the hardware's vector-libm speed).
* **DDA, cell steps/s** with and without empty-space skipping (nearest and
  trilinear; the step count is the same, skipping or not).
* **Frames:** exact trilinear DDA (with skipping) vs the proxy (numba) and
  the proxy's tau MRE(0.1) against that DDA.

    python bench/bench_kernels.py [--repeats 5] [--scale 1] [--out bench/results/kernels.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)

from bench_dda import camera_rays, load_plume  # noqa: E402

from qnet_addon.integrators import dda  # noqa: E402
from qnet_addon.metrics import mre  # noqa: E402
from qnet_addon.proxy import closed_form, load_proxy  # noqa: E402

DEFAULT_PROXY = os.path.join(HERE, "results", "plume_bricks_4x4x4x16.npz")


def work_units(proxy, o, d, tn, tf, per_ray=False):
    """Sum over rays of (net segments crossed x units of that net), from the reference's slab tests;
    ``per_ray=True``: that count for each ray instead (int64, the rays' shape flattened)."""
    _, xo, xd, ok, s_min, s_max = closed_form._rays_to_index(proxy, o, d, tn, tf)
    counts = np.zeros(ok.shape, dtype=np.int64)
    for net, b0, b1 in closed_form._BrickPlanes(proxy.nets).intervals(xo, xd, s_min, s_max):
        counts += ((b1 > b0) & ok) * net.hidden
    return counts.reshape(-1) if per_ray else int(counts.sum())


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


def get_proxy(vol, path, seconds):
    if os.path.exists(path):
        return load_proxy(path), f"loaded {os.path.relpath(path, ROOT)}"
    from qnet_addon import fit
    t = time.perf_counter()
    proxy = fit(vol, neurons=16, bricks=(4, 4, 4), seconds=seconds)
    proxy.save(path)
    return proxy, f"fitted in {time.perf_counter() - t:.0f} s (neurons=16, bricks=(4,4,4)), saved to {os.path.relpath(path, ROOT)}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sample", default=os.path.join(ROOT, "samples", "plume"))
    ap.add_argument("--frame", type=int, default=40)
    ap.add_argument("--proxy", default=DEFAULT_PROXY)
    ap.add_argument("--fit-seconds", type=float, default=60.0)
    ap.add_argument("--scale", type=float, default=1.0, help="multiple of the camera's resolution")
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
    load_before = os.getloadavg()

    vol, cam, source = load_plume(args.sample, args.frame)
    vol.check_finite()
    o, d, tn, tf, _ = camera_rays(cam, args.scale)
    h, w = o.shape[:2]
    proxy, proxy_how = get_proxy(vol, args.proxy, args.fit_seconds)
    units = work_units(proxy, o, d, tn, tf)

    tau_ref = dda.march(vol, o, d, "trilinear", t_min=tn, t_max=tf)
    tau_qnet = proxy.optical_depth(o, d, t_min=tn, t_max=tf, backend="numba")
    tau_np = proxy.optical_depth(o, d, t_min=tn, t_max=tf, backend="numpy")
    agree = float(np.max(np.abs(tau_qnet - tau_np) / np.maximum(np.abs(tau_np) * 1e-6, 1e-9)))
    err = mre(tau_qnet, tau_ref, 0.1)[0]
    steps = {i: int(dda.march(vol, o, d, i, t_min=tn, t_max=tf, return_steps=True, check_finite=False)[1].sum())
             for i in dda.INTERPOLATIONS}

    rng = np.random.default_rng(0)
    lanes = 1 << 21
    a64, d64 = rng.normal(size=lanes) * 3, np.abs(rng.normal(size=lanes)) * 3 + 1e-3
    a32, d32 = a64.astype(np.float32), d64.astype(np.float32)

    def formula(a, dd):
        return np.log1p(np.expm1(dd) / (1 + np.exp(a))) / dd

    cases = [
        dict(name="qnet numpy float64", kind="qnet", work=units,
             fn=lambda: proxy.optical_depth(o, d, t_min=tn, t_max=tf, backend="numpy")),
        dict(name="qnet numba kernel", kind="qnet", work=units,
             fn=lambda: proxy.optical_depth(o, d, t_min=tn, t_max=tf, backend="numba")),
        dict(name="unit formula numpy float64 (2M lanes)", kind="unit", work=lanes, fn=lambda: formula(a64, d64)),
        dict(name="unit formula numpy float32 (2M lanes)", kind="unit", work=lanes, fn=lambda: formula(a32, d32)),
    ]
    for interp in dda.INTERPOLATIONS:
        for skip in (False, True):
            cases.append(dict(name=f"dda {interp} {'skip' if skip else 'no skip'}", kind="dda", work=steps[interp],
                              fn=lambda i=interp, s=skip: dda.march(vol, o, d, i, t_min=tn, t_max=tf,
                                                                   check_finite=False, skip_empty=s)))
    run_round_robin(cases, args.repeats)

    by = {c["name"]: c for c in cases}
    print(f"{source}: grid {tuple(vol.shape)}, camera {w}x{h} ({o.shape[0] * o.shape[1]} rays), "
          f"one thread, min of {args.repeats} (CPU time; wall in brackets)")
    print(f"proxy: {len(proxy.nets)} nets, units {sorted(set(proxy.hidden))}, {proxy_how}; "
          f"{units / (w * h):.1f} ray x units per ray; tau MRE(0.1) vs exact trilinear DDA {err:.4f}; "
          f"numba vs numpy: max |diff| / max(1e-6 |tau|, 1e-9) = {agree:.3g} (<= 1 passes)")
    print(f"{'case':<42}{'ms':>9}{'(wall)':>9}{'per item':>13}")
    rows = []
    for c in cases:
        per = c["cpu_min"] / c["work"]
        unit = "ns/ray-unit" if c["kind"] == "qnet" else ("ns/unit" if c["kind"] == "unit" else "ns/step")
        if c["kind"] == "dda":
            shown = f"{c['work'] / c['cpu_min'] / 1e6:8.1f} M steps/s"
        else:
            shown = f"{per * 1e9:8.2f} {unit}"
        print(f"{c['name']:<42}{c['cpu_min'] * 1e3:>9.2f}{c['wall_min'] * 1e3:>9.2f}  {shown}")
        rows.append({k: c[k] for k in ("name", "kind", "work", "cpu_min", "wall_min", "cpu", "wall")})
    ratios = {
        "qnet numpy / numba": by["qnet numpy float64"]["cpu_min"] / by["qnet numba kernel"]["cpu_min"],
        "numba ns per ray-unit / numpy-float32 formula ns per unit":
            (by["qnet numba kernel"]["cpu_min"] / units) / (by["unit formula numpy float32 (2M lanes)"]["cpu_min"] / lanes),
        "dda nearest no skip / skip": by["dda nearest no skip"]["cpu_min"] / by["dda nearest skip"]["cpu_min"],
        "dda trilinear no skip / skip": by["dda trilinear no skip"]["cpu_min"] / by["dda trilinear skip"]["cpu_min"],
        "frame: exact trilinear DDA (skip) / proxy (numba)":
            by["dda trilinear skip"]["cpu_min"] / by["qnet numba kernel"]["cpu_min"],
        "frame: nearest DDA (skip) / proxy (numba)":
            by["dda nearest skip"]["cpu_min"] / by["qnet numba kernel"]["cpu_min"],
    }
    for k, v in ratios.items():
        print(f"  {k}: {v:.2f}")
    load_after = os.getloadavg()
    print(f"load average before {load_before[0]:.1f}, after {load_after[0]:.1f} on {os.cpu_count()} cores")
    report = {"source": source, "grid_shape": list(vol.shape), "image": [w, h], "proxy": proxy_how,
              "proxy_nets": len(proxy.nets), "proxy_units": proxy.hidden, "ray_units": units,
              "mre_0.1_vs_trilinear_dda": err, "numba_vs_numpy_agreement": agree, "steps": steps,
              "repeats": args.repeats, "rows": rows, "ratios": ratios,
              "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "numpy": np.__version__,
                          "numba": numba.__version__, "load_before": load_before, "load_after": load_after}}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(report, f, indent=1)
        f.write("\n")
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
