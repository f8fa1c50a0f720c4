"""Per-pixel optical depth images from a camera: the jobs behind the CLI and the operators."""
from __future__ import annotations

import time

import numpy as np

from .io.camera import CameraSpec
from .integrators.dda import march
from .errors import QNetError, VolumeError


def check_renderable(volume, allow_inside=False, camera=None):
    """Raise one clear sentence for volumes and cameras that cannot give a meaningful image."""
    d = volume.density
    if d.size == 0 or not np.any(d):
        name = volume.meta.get("domain") or volume.meta.get("source") or "the volume"
        frame = volume.meta.get("frame")
        at = f" at frame {frame}" if frame is not None else ""
        raise VolumeError(f"The density grid of {name}{at} is empty (no smoke); pick a frame with smoke or check the grid name.")
    volume.check_finite()
    if camera is not None and not allow_inside:
        pos = np.asarray(camera.matrix_world, dtype=np.float64)[:3, 3]
        idx = np.linalg.inv(volume.index_to_world) @ np.append(pos, 1.0)
        lo, hi = volume.bounds_index("trilinear")
        if np.all(idx[:3] > lo) and np.all(idx[:3] < hi):
            raise QNetError("The camera is inside the smoke volume's bounds; move it outside the volume "
                            "(or pass allow_inside / --allow-inside to integrate from the camera onwards).")


def camera_rays(camera: CameraSpec, resolution=None):
    """Rays of ``camera`` at its own size or at ``resolution = (W, H)``."""
    if resolution is not None:
        w, h = (int(v) for v in resolution)
        if w < 1 or h < 1:
            raise QNetError(f"The render resolution is {w}x{h}; use at least 1x1 pixels.")
        camera = camera.with_resolution(w, h)
    return camera.rays()


def render_dda(volume, camera: CameraSpec, interpolation="nearest", density_multiplier=1.0,
               resolution=None, allow_inside=False, backend=None):
    """Optical depth image (H, W) by exact DDA, plus timings and counts."""
    check_renderable(volume, allow_inside, camera)
    t0 = time.perf_counter()
    o, d, t_near, t_far = camera_rays(camera, resolution)
    t1 = time.perf_counter()
    tau, steps = march(volume, o, d, interpolation=interpolation, density_multiplier=density_multiplier,
                       t_min=t_near, t_max=t_far, backend=backend, return_steps=True)
    t2 = time.perf_counter()
    h, w = tau.shape
    info = {
        "method": "dda", "interpolation": interpolation, "width": w, "height": h,
        "rays": int(h * w), "rays_hit": int(np.count_nonzero(steps)), "voxel_steps": int(steps.sum()),
        "ray_setup_s": t1 - t0, "march_s": t2 - t1,
        "tau_max": float(tau.max()), "tau_mean": float(tau.mean()),
        "density_multiplier": float(density_multiplier),
    }
    return tau, info


def render_qnet(proxy, camera: CameraSpec, density_multiplier=1.0, resolution=None, backend="numpy", device=None):
    """Optical depth image (H, W) from the proxy's closed form, plus timings."""
    t0 = time.perf_counter()
    o, d, t_near, t_far = camera_rays(camera, resolution)
    t1 = time.perf_counter()
    tau = proxy.optical_depth(o, d, density_multiplier=density_multiplier, backend=backend, device=device,
                              t_min=t_near, t_max=t_far)
    t2 = time.perf_counter()
    h, w = tau.shape
    info = {"method": "qnet", "width": w, "height": h, "rays": int(h * w), "ray_setup_s": t1 - t0,
            "qnet_s": t2 - t1, "tau_max": float(tau.max()), "tau_mean": float(tau.mean()),
            "proxy_floats": int(proxy.n_floats()), "density_multiplier": float(density_multiplier)}
    return tau, info


def render_both(volume, proxy, camera: CameraSpec, interpolation="trilinear", density_multiplier=1.0,
                resolution=None, allow_inside=False, slack=0.1):
    """Q-Net and exact DDA images of the same view, with the error maps and figures."""
    from . import metrics

    proxy.check_matches(volume)
    tau_dda, dinfo = render_dda(volume, camera, interpolation, density_multiplier, resolution, allow_inside)
    tau_q, qinfo = render_qnet(proxy, camera, density_multiplier, resolution)
    info = {"method": "both", "dda": dinfo, "qnet": qinfo,
            "speedup_qnet_vs_dda": dinfo["march_s"] / max(qinfo["qnet_s"], 1e-12),
            "metrics": metrics.summary(tau_q, tau_dda)}
    maps = metrics.error_maps(tau_q, tau_dda, slack=slack)
    return {"dda": tau_dda, "qnet": tau_q}, maps, info
