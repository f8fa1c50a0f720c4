"""DDA throughput: rays/s and voxel steps/s of dda.march through a camera.

Uses the plume sample (samples/plume, frame ``frame_most_smoke``) seen through
the sample's own camera at its render resolution (and multiples of it), or a
synthetic 64^3 volume when the sample is missing.  For each interpolation and
backend: one warm-up call (numba compilation), then ``--repeats`` timed calls;
the table and the JSON report medians.

    python bench/bench_dda.py [--repeats 7] [--scales 1 4] [--out bench/results/dda.json]

Aim (the issue's): >= 50 million voxel steps per second on the 2-core machine.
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

from qnet_addon.integrators import dda  # noqa: E402
from qnet_addon.io.volume import Volume  # noqa: E402

AIM_STEPS_PER_S = 50e6


# --------------------------------------------------------------------------
# scene
# --------------------------------------------------------------------------

def load_plume(sample_dir, frame=None):
    from qnet_addon.io.mantaflow import DomainSpec, load_domain_volume
    with open(os.path.join(sample_dir, "scene.json")) as f:
        scene = json.load(f)
    with open(os.path.join(sample_dir, "blender_truth.json")) as f:
        truth = json.load(f)
    frame = int(frame if frame is not None else scene.get("frame_most_smoke", scene["frames_kept"][0]))
    spec = DomainSpec(name=scene.get("domain_object", "Domain"), cache_directory=scene["cache_directory"],
                      blend_dir=sample_dir, use_noise=bool(scene["use_noise"]),
                      noise_scale=int(scene.get("noise_scale", 2)),
                      use_adaptive_domain=bool(scene["use_adaptive_domain"]),
                      matrix_world=truth["frames"][str(frame)]["domain_matrix_world"])
    vol = load_domain_volume(spec, frame)
    cam = dict(truth["camera"])
    cam.update(truth["render"])
    return vol, cam, f"{os.path.basename(os.path.normpath(sample_dir))} frame {frame}"


def synthetic_volume(n=64):
    x = (np.arange(n) + 0.5) / n * 2 - 1
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    rng = np.random.default_rng(0)
    g = np.exp(-3 * (X ** 2 + Y ** 2 + Z ** 2)) * (1 + 0.3 * rng.random((n, n, n)))
    m = np.eye(4)
    m[:3, :3] *= 2.0 / n
    m[:3, 3] = -1 + 1.0 / n
    cam = {"matrix_world": [[1, 0, 0, 0], [0, 0, -1, -5.0], [0, 1, 0, 0], [0, 0, 0, 1]],
           "type": "PERSP", "lens": 50.0, "sensor_width": 36.0, "sensor_fit": "AUTO",
           "clip_start": 0.05, "clip_end": 100.0, "resolution_x": 160, "resolution_y": 120,
           "resolution_percentage": 100}
    return Volume(g.astype(np.float32), m), cam, f"synthetic {n}^3"


def camera_rays(cam, scale):
    """(origins, directions, t_near, t_far) for the camera at ``scale`` x its resolution."""
    try:
        from qnet_addon.io.camera import CameraSpec
    except ImportError:
        CameraSpec = None
    w = int(cam["resolution_x"] * cam.get("resolution_percentage", 100) // 100 * scale)
    h = int(cam["resolution_y"] * cam.get("resolution_percentage", 100) // 100 * scale)
    if CameraSpec is not None:
        import dataclasses
        known = {f.name for f in dataclasses.fields(CameraSpec)}
        spec = CameraSpec.from_dict({k: v for k, v in cam.items() if k in known})
        o, d, tn, tf = spec.rays(w, h)
        return o, d, tn, tf, "qnet_addon.io.camera.CameraSpec"
    # fallback: pinhole, horizontal sensor fit, looking down the camera's -Z
    m = np.asarray(cam["matrix_world"], dtype=np.float64)
    rot = m[:3, :3] / np.linalg.norm(m[:3, :3], axis=0)
    half_w = cam.get("sensor_width", 36.0) / 2 / cam.get("lens", 50.0)
    half_h = half_w * h / w
    u = ((np.arange(w) + 0.5) / w * 2 - 1) * half_w
    v = (1 - (np.arange(h) + 0.5) / h * 2) * half_h
    xx, yy = np.meshgrid(u, v)
    local = np.stack([xx, yy, -np.ones_like(xx)], -1)
    norm = np.linalg.norm(local, axis=-1)
    d = (local / norm[..., None]) @ rot.T
    o = np.broadcast_to(m[:3, 3], d.shape).copy()
    return o, d, cam.get("clip_start", 0.1) * norm, cam.get("clip_end", 100.0) * norm, "built-in pinhole"


# --------------------------------------------------------------------------
# timing
# --------------------------------------------------------------------------

def time_march(vol, rays, interp, backend, repeats):
    o, d, tn, tf = rays
    t = time.perf_counter()
    tau, steps = dda.march(vol, o, d, interp, t_min=tn, t_max=tf, backend=backend, return_steps=True)
    warm = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        dda.march(vol, o, d, interp, t_min=tn, t_max=tf, backend=backend, return_steps=True)
        times.append(time.perf_counter() - t)
    med = statistics.median(times)
    n_rays = int(tau.size)
    n_steps = int(steps.sum())
    hit = int(np.count_nonzero(steps))
    return {
        "interpolation": interp, "backend": backend, "width": int(o.shape[1]), "height": int(o.shape[0]),
        "rays": n_rays, "rays_hitting_box": hit, "voxel_steps": n_steps,
        "steps_per_hit_ray": n_steps / hit if hit else 0.0,
        "warmup_s": warm, "median_s": med, "min_s": min(times), "max_s": max(times), "repeats": repeats,
        "rays_per_s": n_rays / med, "steps_per_s": n_steps / med,
        "tau_max": float(tau.max()) if tau.size else 0.0, "meets_aim": n_steps / med >= AIM_STEPS_PER_S,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sample", default=os.path.join(ROOT, "samples", "plume"))
    ap.add_argument("--frame", type=int, default=None)
    ap.add_argument("--synthetic", action="store_true", help="use the synthetic 64^3 volume even if the sample exists")
    ap.add_argument("--scales", type=float, nargs="+", default=[1, 4],
                    help="multiples of the camera's resolution to time (default: 1 4)")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--backends", nargs="+", default=list(dda.available_backends()))
    ap.add_argument("--interpolations", nargs="+", default=list(dda.INTERPOLATIONS))
    ap.add_argument("--out", default=os.path.join(ROOT, "bench", "results", "dda.json"))
    args = ap.parse_args(argv)

    source = None
    if not args.synthetic:
        try:
            vol, cam, source = load_plume(args.sample, args.frame)
        except Exception as exc:  # missing or unreadable sample: fall back, but say so
            print(f"[bench_dda] sample unavailable ({type(exc).__name__}: {exc}); using a synthetic 64^3 volume")
    if source is None:
        vol, cam, source = synthetic_volume()

    rows = []
    camera_kind = None
    for scale in args.scales:
        o, d, tn, tf, camera_kind = camera_rays(cam, scale)
        for interp in args.interpolations:
            for backend in args.backends:
                rows.append(time_march(vol, (o, d, tn, tf), interp, backend, args.repeats))

    print(f"DDA throughput on {source}: grid {tuple(vol.shape)} {vol.density.dtype}, camera via {camera_kind}, "
          f"median of {args.repeats}")
    hdr = f"{'interp':<10}{'backend':<8}{'image':>10}{'hit rays':>10}{'steps':>11}{'ms':>9}{'Mrays/s':>9}{'Msteps/s':>10}  aim"
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['interpolation']:<10}{r['backend']:<8}{str(r['width']) + 'x' + str(r['height']):>10}"
              f"{r['rays_hitting_box']:>10}{r['voxel_steps']:>11}{r['median_s'] * 1e3:>9.2f}"
              f"{r['rays_per_s'] / 1e6:>9.2f}{r['steps_per_s'] / 1e6:>10.1f}  {'yes' if r['meets_aim'] else 'no'}")

    report = {
        "source": source, "grid_shape": list(vol.shape), "grid_dtype": str(vol.density.dtype),
        "camera": camera_kind, "aim_steps_per_s": AIM_STEPS_PER_S, "repeats": args.repeats,
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpu_count": os.cpu_count(), "numpy": np.__version__,
                    "load_average_1min_after": os.getloadavg()[0]},
        "results": rows,
    }
    try:
        import numba
        report["machine"]["numba"] = numba.__version__
        report["machine"]["numba_threads"] = int(numba.get_num_threads())
    except ImportError:
        pass
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(report, f, indent=1)
        f.write("\n")
    print(f"1-min load average: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (timings are noisy when it exceeds the core count)")
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
