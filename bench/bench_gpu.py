"""The one prepared GPU shot (issue 10, item 5): full-HD frame times and error of the Q-Net proxy
on a GPU (torch), against the exact trilinear DDA, for a session that the device tool lends one.

The device machine has torch but neither bpy nor openvdb (so it cannot read a Mantaflow cache), and
maybe no numba; everything it needs is prepared here, where those are, and carried to it:

    # here: volume, camera, the auto fit (3 % of the peak) and the CPU reference tau at 1920x1080
    python bench/bench_gpu.py prepare samples/smoke256/smoke256.blend --frame 40 --seconds 120 --dir out/gpu
    # on the device (run tool, carry ["out/gpu"]), one command, JSON written after every row:
    python bench/bench_gpu.py run --dir out/gpu --out $OUT/gpu.json

``run`` times (warm-up, then the median of ``--repeats``, each synchronised): the proxy in torch on
CUDA (float64 and float32; the twin's lattice path, one batched product per unit count), a
fixed-step torch march on CUDA (N = 256, 512: the library has no CUDA DDA), and, where numba
imports, the numba DDA and Q-Net kernel on the device's CPU cores.  Errors are MRE(0.1) and
T err p99 (``qnet_addon.metrics.summary``) against the exact trilinear DDA computed by ``prepare``;
``max_abs_vs_cpu_proxy`` is the torch proxy's distance from the numba kernel's tau of the same
proxy.  Without CUDA it runs the same rows on the CPU (``--device cpu``: the test suite's check that
the shot will not fail on the device for a reason found only there).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)

from bench import report  # noqa: E402  (integrate, timed, machine_info, commit)
from qnet_addon import metrics  # noqa: E402
from qnet_addon.io.volume import Volume, atomic_write  # noqa: E402
from qnet_addon.io.camera import CameraSpec  # noqa: E402
from qnet_addon.proxy.model import _json_default, load_proxy  # noqa: E402


def _res(text):
    w, h = (int(v) for v in text.lower().split("x"))
    return w, h


def prepare(a):
    from qnet_addon.cli import load_input
    from qnet_addon.fitting.train import _import_torch, fit
    os.makedirs(a.dir, exist_ok=True)
    vol, cam, _ = load_input(a.input, a.frame)
    camera = CameraSpec.from_json(a.camera_json) if a.camera_json else CameraSpec.from_dict(cam)
    w, h = _res(a.resolution)
    _import_torch()
    t0 = time.perf_counter()
    proxy = fit(vol, neurons="auto", bricks="auto", seconds=a.seconds, target_rmse=a.target * float(vol.density.max()))
    fit_s = time.perf_counter() - t0
    rays = camera.with_resolution(w, h).rays()
    tau_ref = report.integrate("dda", vol, rays, "numba", interpolation="trilinear")
    tau_near = report.integrate("dda", vol, rays, "numba", interpolation="nearest")
    tau_q = report.integrate("qnet", proxy, rays, "numba")
    vol.save(os.path.join(a.dir, "volume.npz"))
    camera.to_json(os.path.join(a.dir, "camera.json"))
    proxy.save(os.path.join(a.dir, "proxy.npz"))
    arrays = dict(tau_ref=tau_ref, tau_nearest=tau_near.astype(np.float32), tau_proxy=tau_q.astype(np.float32))
    atomic_write(os.path.join(a.dir, "reference.npz"), lambda f: np.savez_compressed(f, **arrays))
    info = dict(input=a.input, frame=a.frame, resolution=[w, h], fit_seconds=fit_s, commit=report.commit(),
                floats=proxy.n_floats(), voxels=int(vol.density.size), nets=len(proxy.nets),
                rmse_pct_peak=100 * proxy.meta["training"]["rmse"] / float(vol.density.max()),
                proxy_vs_exact=metrics.summary(tau_q, tau_ref), nearest_vs_exact=metrics.summary(tau_near, tau_ref))
    text = json.dumps(info, indent=1, default=_json_default) + "\n"
    atomic_write(os.path.join(a.dir, "prepared.json"), lambda f: f.write(text.encode("utf-8")))
    print(text)


def run(a):
    import torch
    device = a.device or ("cuda" if torch.cuda.is_available() else "cpu")
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    with open(os.path.join(a.dir, "prepared.json")) as f:
        prep = json.load(f)
    vol = Volume.load(os.path.join(a.dir, "volume.npz"))
    proxy = load_proxy(os.path.join(a.dir, "proxy.npz"))
    w, h = prep["resolution"]
    rays = CameraSpec.from_json(os.path.join(a.dir, "camera.json")).with_resolution(w, h).rays()
    with np.load(os.path.join(a.dir, "reference.npz")) as z:
        tau_ref, tau_cpu_proxy = z["tau_ref"], z["tau_proxy"].astype(np.float64)
    res = dict(prepared=prep, device=device, commit=report.commit(), machine=report.machine_info(),
               resolution=[w, h], rows=[])

    def save():
        text = json.dumps(res, indent=1, default=_json_default) + "\n"
        atomic_write(a.out, lambda f: f.write(text.encode("utf-8")))

    def row(name, fn, proxy_row=False):
        try:
            def synced():
                out = fn()
                sync()
                return out
            tau, t, times = report.timed(synced, a.repeats)
            r = dict(method=name, frame_s=t, times_s=times, **{k: v for k, v in metrics.summary(tau, tau_ref).items()
                                                              if k in ("mre_0.1", "T_err_p99", "T_err_max")})
            if proxy_row:
                r["max_abs_vs_cpu_proxy"] = float(np.max(np.abs(tau - tau_cpu_proxy)))
        except Exception as exc:          # a row that fails says why; the others still run
            r = dict(method=name, error=f"{type(exc).__name__}: {exc}")
        res["rows"].append(r)
        print(json.dumps(r, default=_json_default), flush=True)
        save()

    for dt in ("float64", "float32"):
        row(f"qnet torch {device} {dt}", lambda dt=dt: report.integrate("qnet", proxy, rays, "torch", device=device, dtype=dt),
            proxy_row=True)
    for n in (256, 512):
        row(f"midpoint N={n} torch {device} (trilinear grid_sample; no CUDA DDA)",
            lambda n=n: report.integrate("midpoint", vol, rays, "torch", n_samples=n, device=device))
    try:
        import numba  # noqa: F401
        have_numba = True
    except Exception as exc:
        have_numba = False
        res["numba"] = f"not importable ({exc}): no CPU rows"
    if have_numba:
        for interp in ("trilinear", "nearest"):
            row(f"dda {interp} numba CPU ({os.cpu_count()} cores)",
                lambda i=interp: report.integrate("dda", vol, rays, "numba", interpolation=i))
        row(f"qnet numba CPU ({os.cpu_count()} cores)", lambda: report.integrate("qnet", proxy, rays, "numba"), proxy_row=True)
    save()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("prepare")
    p.add_argument("input")
    p.add_argument("--frame", type=int)
    p.add_argument("--camera-json")
    p.add_argument("--seconds", type=float, default=120.0)
    p.add_argument("--target", type=float, default=0.03)
    p.add_argument("--resolution", default="1920x1080")
    p.add_argument("--dir", required=True)
    r = sub.add_parser("run")
    r.add_argument("--dir", required=True)
    r.add_argument("--out", required=True)
    r.add_argument("--device")
    r.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args(argv)
    (prepare if a.cmd == "prepare" else run)(a)


if __name__ == "__main__":
    main()
