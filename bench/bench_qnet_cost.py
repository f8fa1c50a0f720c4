"""Q-Net per-ray cost: independent of ray length and of voxel resolution.

One proxy size (``--hidden`` neurons, default 128) is placed over a volume
index grid of n and 4n voxels per axis covering the SAME world box (only the
box and index_to_world change), and traced with short rays (chords of ~1% of
the box) and very long ones (chords through the whole box, and through a box
scaled up 1000x).  All cases run side by side in one process, interleaved
round-robin so that load on a shared machine hits every case alike
(time.perf_counter, ``--repeats`` repeats; medians and minima, and their ratios).  For contrast the exact
DDA (``qnet_addon.march``, nearest) runs on random grids of the same two
resolutions: its cost grows with the number of voxels crossed.

Also reports rays/s of the numpy backend and of the torch backend on CPU
(float64 and float32), and of CUDA when available.

    python bench/bench_qnet_cost.py [--rays 20000] [--hidden 128] [--n 32] [--repeats 5] [--out bench/results/qnet_cost.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from qnet_addon.proxy import Net, Proxy  # noqa: E402


def make_proxy(n, hidden, world_size, seed=0):
    """The same net (same weights) over an n^3 index grid spanning ``world_size`` world units."""
    rng = np.random.default_rng(seed)
    net = Net(W1=rng.normal(size=(hidden, 3)) * 3.0, b1=rng.normal(size=hidden), w2=rng.normal(size=hidden) * 0.1,
              b2=0.5, lo=[-0.5] * 3, hi=[n - 0.5] * 3, y_scale=1.0, y_shift=0.0)
    m = np.eye(4)
    m[:3, :3] *= world_size / n
    m[:3, 3] = -world_size / 2 + 0.5 * world_size / n      # world box = [-world_size/2, world_size/2]^3
    return Proxy(m, (n, n, n), [net])


def make_rays(kind, count, world_size, seed=1):
    """Rays through the world box [-W/2, W/2]^3: ``short`` chords (~1% of W) or ``long`` ones."""
    rng = np.random.default_rng(seed)
    h = world_size / 2
    if kind == "long":       # from outside, through the middle region: chords ~ W .. W sqrt(3)
        o = np.column_stack([np.full(count, -3 * h), rng.uniform(-0.5 * h, 0.5 * h, (count, 2))])
        target = np.column_stack([np.full(count, 3 * h), rng.uniform(-0.5 * h, 0.5 * h, (count, 2))])
        return o, target - o
    # short: start just inside the +x face and leave through it after ~1% of W
    o = np.column_stack([np.full(count, h * 0.99), rng.uniform(-0.5 * h, 0.5 * h, (count, 2))])
    d = np.column_stack([np.ones(count), rng.normal(0, 0.05, (count, 2))])
    return o, d


def run_interleaved(cases, repeats):
    """Time every case ``repeats`` times, round-robin (case 1, 2, ..., 1, 2, ...), so that
    load on a shared machine hits all cases alike.  One warm-up call each first."""
    for c in cases:
        c["fn"]()
    for c in cases:
        c["times"] = []
    for _ in range(repeats):
        for c in cases:
            t = time.perf_counter()
            c["fn"]()
            c["times"].append(time.perf_counter() - t)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rays", type=int, default=20000)
    ap.add_argument("--hidden", type=int, default=128)
    ap.add_argument("--n", type=int, default=32, help="base grid resolution; the other is 4n")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-dda", action="store_true", help="skip the DDA contrast")
    ap.add_argument("--no-torch", action="store_true")
    ap.add_argument("--torch-threads", type=int, default=None,
                    help="torch.set_num_threads for the CPU runs (default: torch's own choice)")
    ap.add_argument("--out", default=None, help="write the JSON report here")
    args = ap.parse_args(argv)

    world = 2.0
    res = [args.n, 4 * args.n]
    rows = []

    cases = []

    def add(method, backend, n, rays, world_size, fn, chord):
        cases.append(dict(method=method, backend=backend, grid=n, rays=rays, world_size=world_size,
                          n_rays=args.rays, mean_chord_world=chord, fn=fn))

    for n in res:
        for kind, wscale in (("short", 1.0), ("long", 1.0), ("long", 1000.0)):
            w = world * wscale
            p = make_proxy(n, args.hidden, w)
            o, d = make_rays(kind, args.rays, w)
            tau = p.optical_depth(o, d)
            assert np.all(np.isfinite(tau))
            chord = float(np.mean(chord_lengths(p, o, d)))
            add("qnet", "numpy", n, kind, w, lambda p=p, o=o, d=d: p.optical_depth(o, d), chord)

    torch_info = None
    if not args.no_torch:
        try:
            import torch
            if args.torch_threads:
                torch.set_num_threads(args.torch_threads)
            torch_info = dict(version=torch.__version__, threads=torch.get_num_threads(),
                              cuda=bool(torch.cuda.is_available()))
            devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
            for dev in devices:
                for dt in (torch.float64, torch.float32):
                    for n in res:
                        p = make_proxy(n, args.hidden, world)
                        o, d = make_rays("long", args.rays, world)

                        def run(p=p, o=o, d=d, dev=dev, dt=dt):
                            p.optical_depth(o, d, backend="torch", device=dev, dtype=dt)
                            if dev == "cuda":
                                torch.cuda.synchronize()
                        add("qnet", f"torch-{dev}-{str(dt).split('.')[-1]}", n, "long", world, run,
                            float(np.mean(chord_lengths(p, o, d))))
        except ImportError:
            torch_info = "not installed"

    if not args.no_dda:
        try:
            from qnet_addon import march
            from qnet_addon.io.volume import Volume
            for n in res:
                p = make_proxy(n, args.hidden, world)
                rng = np.random.default_rng(2)
                vol = Volume(rng.uniform(0, 1, (n, n, n)).astype(np.float32), p.index_to_world)
                for kind in ("short", "long"):
                    o, d = make_rays(kind, args.rays, world)
                    add("dda", "nearest", n, kind, world, lambda v=vol, o=o, d=d: march(v, o, d),
                        float(np.mean(chord_lengths(p, o, d))))
        except ImportError as exc:
            print(f"(DDA contrast skipped: {exc})")

    run_interleaved(cases, args.repeats)
    for c in cases:
        times = c.pop("times")
        c.pop("fn")
        med = statistics.median(times)
        rows.append(dict(c, median_s=med, min_s=min(times), times_s=times,
                         rays_per_s=args.rays / med, rays_per_s_best=args.rays / min(times)))

    # ratios: cost at 4n vs n (same rays), long vs short (same grid)
    def pick(method, backend, n, rays, w, key):
        for r in rows:
            if (r["method"], r["backend"], r["grid"], r["rays"], r["world_size"]) == (method, backend, n, rays, w):
                return r[key]
        return None

    ratios = {}
    for key in ("median_s", "min_s"):
        for method, backend in sorted({(r["method"], r["backend"]) for r in rows}):
            def med(*a):
                return pick(*a, key)
            a, b = med(method, backend, res[0], "long", world), med(method, backend, res[1], "long", world)
            if a and b:
                ratios[f"{method}/{backend}: time(4n)/time(n), long rays [{key[:-2]}]"] = b / a
            s, l = med(method, backend, res[0], "short", world), med(method, backend, res[0], "long", world)
            if s and l:
                ratios[f"{method}/{backend}: time(long)/time(short), grid n [{key[:-2]}]"] = l / s
            l1k = med(method, backend, res[0], "long", world * 1000)
            if l and l1k:
                ratios[f"{method}/{backend}: time(1000x world)/time(1x), long rays [{key[:-2]}]"] = l1k / l

    print(f"Q-Net cost: {args.hidden} hidden units, {args.rays} rays, {args.repeats} interleaved repeats")
    print(f"{'method':6} {'backend':22} {'grid':>5} {'rays':>6} {'world':>7} {'chord':>9} {'median ms':>10} "
          f"{'min ms':>8} {'rays/s(med)':>12} {'rays/s(best)':>12}")
    for r in rows:
        print(f"{r['method']:6} {r['backend']:22} {r['grid']:5d} {r['rays']:>6} {r['world_size']:7g} "
              f"{r['mean_chord_world']:9.4g} {r['median_s'] * 1e3:10.2f} {r['min_s'] * 1e3:8.2f} "
              f"{r['rays_per_s']:12.4g} {r['rays_per_s_best']:12.4g}")
    print("ratios (1.0 = no dependence):")
    for k, v in ratios.items():
        print(f"  {k:72} {v:6.3f}")

    report = dict(benchmark="qnet_cost", hidden=args.hidden, n_rays=args.rays, repeats=args.repeats,
                  grids=res, rows=rows, ratios=ratios, torch=torch_info,
                  machine=dict(platform=platform.platform(), python=platform.python_version(),
                               cpus=os.cpu_count(), numpy=np.__version__,
                               load_average=list(os.getloadavg()) if hasattr(os, "getloadavg") else None))
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)
        print(f"wrote {args.out}")
    return report


def chord_lengths(proxy, o, d):
    from qnet_addon.proxy.closed_form import _rays_to_index, clip_rays_to_box
    _, xo, xd, _, _, _ = _rays_to_index(proxy, o, d)
    lo, hi = proxy.bounds_index()
    t0, t1, hit = clip_rays_to_box(xo, xd, lo, hi)
    return np.where(hit, t1 - t0, 0.0)         # unit world directions: t is world length


if __name__ == "__main__":
    main()
