"""Per-pixel optical depth images from a camera: the jobs behind the CLI and the operators."""
from __future__ import annotations

import time

import numpy as np

from . import integrators
from .io.camera import CameraSpec
from .errors import CameraInside, QNetError, VolumeError


def check_renderable(volume, allow_inside=False, camera=None, interpolation=None):
    """Raise one clear sentence for volumes and cameras that cannot give a meaningful image.

    ``interpolation``: the field rendered (None: the default field); its pad
    (:mod:`.integrators.fields`) decides whether the camera sits inside the
    box where the field is non-zero."""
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
        lo, hi = volume.bounds_index(integrators.DEFAULT_FIELD if interpolation is None else interpolation)
        if np.all(idx[:3] > lo) and np.all(idx[:3] < hi):
            raise CameraInside("The camera is inside the smoke volume's bounds; move it outside the volume "
                               "(or pass allow_inside / --allow-inside to integrate from the camera onwards).")


#: Bytes per pixel of the rays and results of an in-process render (origins, directions, clip ranges,
#: pixel indices, tau and steps).
RAY_BYTES_PER_PIXEL = 160


def camera_rays(camera: CameraSpec, resolution=None):
    """Rays of ``camera`` at its own size or at ``resolution = (W, H)``, the size checked first
    (:func:`.limits.check_image_size`)."""
    from .limits import check_image_size

    if resolution is not None:
        w, h = (int(v) for v in resolution)
        check_image_size(w, h, RAY_BYTES_PER_PIXEL)
        camera = camera.with_resolution(w, h)
    else:
        check_image_size(*camera.image_size(), RAY_BYTES_PER_PIXEL)
    return camera.rays()


def render_method(method, source, camera: CameraSpec, interpolation=None, density_multiplier=1.0,
                  resolution=None, allow_inside=False, backend=None, warm=False, **options):
    """Optical depth image (H, W) of ``camera`` by the registered integrator ``method``
    (:mod:`.integrators`; ``backend`` None: the best available), plus timings and counts.

    ``source`` is what the method integrates from: a Volume (checked with
    :func:`check_renderable` for the entry's field) or a proxy.  The camera's clip
    range limits every method alike.

    ``warm``: first integrate one image row, timed as ``warmup_s``, so that
    ``integrate_s`` is the frame time of loaded kernels (a compiled kernel's first
    call loads or compiles it and starts its threads: 0.26 s against 0.013 s for the
    sample's DDA at 160x120)."""
    entry = integrators.get(method, backend)
    field = entry.field(interpolation)
    if entry.source == "volume":
        check_renderable(source, allow_inside, camera, field)
    t0 = time.perf_counter()
    o, d, t_near, t_far = camera_rays(camera, resolution)
    warmup_s = None
    if warm:
        r = o.shape[0] // 2
        tw = time.perf_counter()
        entry.integrate(source, o[r:r + 1], d[r:r + 1], interpolation=field, density_multiplier=density_multiplier,
                        t_min=_row(t_near, r), t_max=_row(t_far, r), return_steps=entry.steps, **options)
        warmup_s = time.perf_counter() - tw
    t1 = time.perf_counter()
    out = entry.integrate(source, o, d, interpolation=field, density_multiplier=density_multiplier,
                          t_min=t_near, t_max=t_far, return_steps=entry.steps, **options)
    tau, steps = out if entry.steps else (out, None)
    t2 = time.perf_counter()
    h, w = tau.shape
    info = {"method": entry.method, "backend": entry.backend, "interpolation": field, "width": w, "height": h,
            "rays": int(h * w), "ray_setup_s": t1 - t0, "integrate_s": t2 - t1,
            "tau_max": float(tau.max()), "tau_mean": float(tau.mean()),
            "density_multiplier": float(density_multiplier)}
    if warmup_s is not None:
        info["warmup_s"] = warmup_s
    if steps is not None:
        info.update(rays_hit=int(np.count_nonzero(steps)), voxel_steps=int(steps.sum()))
    if entry.source == "proxy":
        info["proxy_floats"] = int(source.n_floats())
    return tau, info


def _row(clip, r):
    return clip if clip is None or np.ndim(clip) == 0 else clip[r:r + 1]


def render_dda(volume, camera: CameraSpec, interpolation=None, density_multiplier=1.0,
               resolution=None, allow_inside=False, backend=None, warm=False):
    """Optical depth image (H, W) by exact DDA, plus timings and counts (``march_s``)."""
    tau, info = render_method("dda", volume, camera, interpolation, density_multiplier, resolution,
                              allow_inside, backend, warm=warm)
    info["march_s"] = info["integrate_s"]
    return tau, info


def render_qnet(proxy, camera: CameraSpec, density_multiplier=1.0, resolution=None, backend=None, device=None,
                warm=False):
    """Optical depth image (H, W) from the proxy's closed form, plus timings (``qnet_s``)."""
    options = {} if device is None else {"device": device}
    tau, info = render_method("qnet", proxy, camera, None, density_multiplier, resolution, backend=backend,
                              warm=warm, **options)
    info["qnet_s"] = info["integrate_s"]
    return tau, info


def render_both(volume, proxy, camera: CameraSpec, interpolation=None, density_multiplier=1.0,
                resolution=None, allow_inside=False, slack=0.1, backend=None):
    """Q-Net and exact DDA images of the same view, with the error maps and figures.

    ``backend``: None, one name for both, or ``{"dda": ..., "qnet": ...}``.  Both
    methods are timed with loaded kernels (``warm``), so ``speedup_qnet_vs_dda``
    compares frame times; each one's first-call cost is ``kernel_load_s``."""
    from . import metrics

    proxy.check_matches(volume)
    chosen = integrators.resolve(integrators.COMPARE, backend)
    tau_dda, dinfo = render_dda(volume, camera, interpolation, density_multiplier, resolution, allow_inside,
                                chosen["dda"].backend, warm=True)
    tau_q, qinfo = render_qnet(proxy, camera, density_multiplier, resolution, chosen["qnet"].backend, warm=True)
    info = {"method": "both", "dda": dinfo, "qnet": qinfo,
            "speedup_qnet_vs_dda": dinfo["march_s"] / max(qinfo["qnet_s"], 1e-12),
            "kernel_load_s": {"dda": dinfo["warmup_s"], "qnet": qinfo["warmup_s"]},
            "metrics": metrics.summary(tau_q, tau_dda)}
    maps = metrics.error_maps(tau_q, tau_dda, slack=slack)
    return {"dda": tau_dda, "qnet": tau_q}, maps, info
