"""The jobs behind the operators, as plain functions of plain data (no bpy).

Each ``*_task`` takes what the operator read off Blender (dicts from
``io.blender_domain`` / ``io.blender_camera``, settings as Python values, a model as
bytes) and returns plain data (arrays, dicts, bytes) for the operator to
write back into Blender.  The math is the core's (``qnet_addon``); this file
only sequences calls and words the errors.  Every task takes
``progress(dict)`` and ``cancel`` (a ``threading.Event``) so it runs the same
in a :class:`~.jobs.BackgroundJob` thread and synchronously in batch mode.
"""
from __future__ import annotations

import base64
import io
import json
import os
import threading
import time

import numpy as np

from .errors import JobCancelled, QNetError, cancel_test
from .jit import COMPILING      # the stage a render reports first when its kernels compile

# One cached volume: re-reading the same frame for fit, render and turntable is
# the common case.  Guarded because jobs run in threads.
_VOLUME_CACHE = {}
_CACHE_LOCK = threading.Lock()


def method_label(method):
    """A method's name for people ("Q-Net", "DDA"), from the integrator registry."""
    from . import integrators

    return integrators.get(method).label


#: Extra keyword arguments for ``pool.render`` (a seam for tests, e.g. ``start_method``, ``worker_init``).
POOL_OPTIONS = {}


def clear_cache():
    with _CACHE_LOCK:
        _VOLUME_CACHE.clear()


def load_volume(spec_dict, frame):
    """The cropped density volume of ``frame`` (cached by domain settings + frame)."""
    from .io.mantaflow import DomainSpec, load_domain_volume

    key = json.dumps(spec_dict, sort_keys=True) + f"#{int(frame)}"
    with _CACHE_LOCK:
        vol = _VOLUME_CACHE.get(key)
    if vol is not None:
        return vol
    spec = DomainSpec.from_dict(spec_dict)
    vol = load_domain_volume(spec, int(frame))
    with _CACHE_LOCK:
        _VOLUME_CACHE.clear()
        _VOLUME_CACHE[key] = vol
    return vol


def source_info(vol):
    """What was read: the figures the panel's Source box shows."""
    d = vol.density
    corners = vol.world_corners()
    return {
        "domain": vol.meta.get("domain", ""),
        "frame": vol.meta.get("frame"),
        "grid": vol.meta.get("grid", "density"),
        "resolution": list(vol.meta.get("resolution", d.shape)),
        "shape": [int(v) for v in d.shape],
        "voxels": int(d.size),
        "active_voxels": int(np.count_nonzero(d)),
        "bytes": int(d.nbytes),
        "max_density": float(d.max()) if d.size else 0.0,
        "bounds_world": [corners.min(axis=0).tolist(), corners.max(axis=0).tolist()],
    }


# ----------------------------------------------------------------- models
def model_to_text(proxy):
    """A proxy as base64 text (what the .blend stores)."""
    return base64.b64encode(proxy.to_bytes()).decode("ascii")


def model_from_text(text):
    """The stored model: a Proxy, or a ProxySequence (per-frame proxies)."""
    from .proxy import ProxyError, load_model

    try:
        raw = base64.b64decode(text.encode("ascii"), validate=True)
    except Exception:  # noqa: BLE001
        raise ProxyError("The model stored with this object is damaged; fit again or import a model (.npz).") from None
    return load_model(io.BytesIO(raw))


#: How to fit a frame a stored proxy sequence lacks, in the panel's words.
FIT_FRAME_ADVICE = ("fit a frame range that includes frame {frame} (Fit > Frames: Scene Range or Custom Range), "
                    "or render one of those frames")


def model_for_frame(model, frame):
    """The proxy to render ``frame`` with: a sequence's proxy of that frame (or
    one sentence naming the fitted frames and how to fit this one in the
    panel), a single proxy as it is (:func:`model_for_volume` checks its frame)."""
    from .proxy import ProxySequence

    if isinstance(model, ProxySequence):
        return model.proxy_for(frame, advice=FIT_FRAME_ADVICE.format(frame=int(frame)))
    return model


def model_summary(proxy):
    """The figures the panel shows for a model (JSON-able).  Of a sequence: its
    first frame's figures, the fitted ``frames`` and ``frame_range`` (text), and
    ``sequence``: the worst and mean density RMSE (of each frame's peak), the
    frames that missed their target, mean floats and render cost, fit seconds."""
    from .fitting.train import shortfall_text
    from .proxy import ProxySequence

    if isinstance(proxy, ProxySequence):
        per = [model_summary(proxy.proxies[f]) for f in proxy.frames]
        rel = [(s["rmse_rel"], s["frame"]) for s in per if isinstance(s.get("rmse_rel"), (int, float))]
        costs = [s["render_cost"] for s in per if isinstance(s.get("render_cost"), (int, float))]
        seq = {"worst_rmse_rel": max(rel)[0] if rel else None, "worst_frame": max(rel)[1] if rel else None,
               "mean_rmse_rel": sum(r for r, _ in rel) / len(rel) if rel else None,
               "missed_target": [s["frame"] for s in per if s.get("target_met") is False],
               "mean_floats": sum(s["floats"] for s in per) / len(per),
               "mean_render_cost": sum(costs) / len(costs) if costs else None,
               "seconds": sum(float(s.get("seconds") or 0.0) for s in per)}
        return {**per[0], "frames": proxy.frames, "frame_range": proxy.frame_range_text(), "sequence": seq}
    m = proxy.meta
    tr = m.get("training", {}) or {}
    voxels = int(m.get("voxel_floats") or int(np.prod(proxy.shape)))
    floats = int(proxy.n_floats())
    return {
        "domain": m.get("domain", ""), "frame": m.get("frame"), "shape": [int(v) for v in proxy.shape],
        "neurons": m.get("neurons"), "bricks": m.get("bricks"), "nets": len(proxy.nets),
        "method": m.get("method"), "iterations": m.get("iterations"),
        "rmse": tr.get("rmse"), "rmse_rel": tr.get("rmse_rel"), "max_abs": tr.get("max_abs"),
        "max_density": tr.get("max_density"), "target_met": m.get("target_met"),
        "target_rmse": m.get("target_rmse"), "render_cost": m.get("render_cost"),
        "seconds": m.get("seconds"), "floats": floats, "voxel_floats": voxels,
        "compression": (voxels / floats) if floats else 0.0,
        "shortfall": shortfall_text(m), "stopped": (m.get("auto_search") or {}).get("stopped"),
        "brick_edge": (m.get("auto_search") or {}).get("brick_edge"),
    }


def model_for_volume(model_text, vol, frame):
    """The domain's stored model, refused (one sentence) unless it stands for ``vol`` at ``frame``.

    The rule is :meth:`Proxy.check_matches`, the same one the CLI applies."""
    if not model_text:
        raise QNetError(f"'{vol.meta.get('domain')}' has no Q-Net model yet; fit one (Fit Model) or import one.")
    proxy = model_for_frame(model_from_text(model_text), frame)   # a sequence: that frame's proxy
    proxy.check_matches(vol, int(frame))
    return proxy


# -------------------------------------------------------------------- fit
def fit_task(spec_dict, frame, fit_kwargs, progress, cancel, python=None):
    """Read the frame and fit a proxy in a worker process (run by ``python``, None: the default
    interpreter); returns model text + summary + source info."""
    progress({"stage": "reading"})      # no "fraction": the bar follows the fit's elapsed / eta
    vol = load_volume(spec_dict, frame)
    info = source_info(vol)
    if info["active_voxels"] == 0:
        raise QNetError(f"Frame {int(frame)} of '{spec_dict.get('name')}' has no smoke (every voxel is 0); "
                        "pick a frame with smoke.")
    if cancel_test(cancel)():
        raise JobCancelled("The fit was cancelled; nothing was saved.")
    kwargs = dict(fit_kwargs)
    frac = kwargs.pop("target_fraction", None)
    if frac:
        kwargs["target_rmse"] = float(frac) * max(info["max_density"], 1e-30)
    proxy = fit_in_process(vol, kwargs, progress, cancel, python=python)
    return {"model": model_to_text(proxy), "summary": model_summary(proxy), "source": info}


def fit_frames_task(spec_dict, frames, fit_kwargs, progress, cancel, python=None):
    """Fit a frame range (:func:`fitting.sequence.fit_frames`) in one worker process, which reads
    each frame from the cache; returns the model text (a ProxySequence), its summary and the
    per-frame rows (a frame that could not be read has ``error``, its sentence)."""
    from . import procs
    from .fitting import worker
    from .proxy import load_model

    frames = [int(f) for f in frames]
    progress({"stage": "starting", "fraction": 0.0, "frame": frames[0], "frame_index": 1, "frames": len(frames),
              "done": 0})
    with procs.job_dir("qnet_fit_") as job:
        request = {"job_dir": job, "spec": dict(spec_dict), "frames": frames, "kwargs": dict(fit_kwargs),
                   "threads": _fit_threads()}
        out = procs.run("qnet_addon.fitting.worker", request, worker.WHAT, worker.ADVICE, progress=progress,
                        cancel=cancel, job=job, python=python)
        seq = load_model(out["path"])
    return {"model": model_to_text(seq), "summary": model_summary(seq), "rows": out["rows"]}


def fit_frames_message(name, result):
    """What the panel reports after a frame-range fit (:func:`fit_frames_task`'s result):
    ``(level, text)``, level "WARNING" when a frame missed its target or could not be
    fitted (never silent), else "INFO"."""
    from .fitting.sequence import FITTED_COLD
    from .io.mantaflow import frames_text

    rows, seq = result["rows"], result["summary"]["sequence"]
    fitted = [r for r in rows if "error" not in r]
    failed = [r for r in rows if "error" in r]
    secs = sum(float(r.get("seconds") or 0.0) + float(r.get("load_seconds") or 0.0) for r in fitted)
    n = len(fitted)
    text = f"Fitted '{name}' frames {result['summary']['frame_range']} ({n} frame{'s' if n != 1 else ''}) in {secs:.1f} s"
    if seq.get("worst_rmse_rel") is not None:
        text += (f": density RMSE at most {100 * seq['worst_rmse_rel']:.2f} % of the frame's maximum "
                 f"(frame {seq['worst_frame']}), mean {100 * seq['mean_rmse_rel']:.2f} %")
    text += f", {seq['mean_floats']:.0f} floats a frame on average."
    level = "INFO"
    missed = [r["frame"] for r in fitted if r.get("target_met") is False]
    if missed:
        level = "WARNING"
        why = next((r["shortfall"] for r in fitted if r.get("target_met") is False and r.get("shortfall")),
                   "the time budget ran out; give the fit more time or a larger target error")
        text += (f" Frame{'s' if len(missed) > 1 else ''} {frames_text(missed)} did NOT meet the target error "
                 f"({'the first: ' if len(missed) > 1 else ''}{why}).")
    cold = [r["frame"] for r in fitted if r.get("warm_start_kept") is False]
    if cold:
        text += (f" Frame{'s' if len(cold) > 1 else ''} {frames_text(cold)} {'were' if len(cold) > 1 else 'was'} "
                 f"{FITTED_COLD}.")
    if failed:
        level = "WARNING"
        which = frames_text([r["frame"] for r in failed])
        first = failed[0]["error"].rstrip(".")
        text += (f" Frame{'s' if len(failed) > 1 else ''} {which} could not be fitted"
                 f"{' (the first: ' if len(failed) > 1 else ' ('}{first}).")
    return level, text


def _fit_threads():
    return max(1, (os.cpu_count() or 2) - 1)     # leave Blender's UI a core


def fit_in_process(vol, kwargs, progress, cancel, python=None):
    """``fitting.train.fit(vol, **kwargs)`` in a child process (``python -m qnet_addon.fitting.worker``,
    through :func:`procs.run`: cancel, reaping and "worker died" are the launcher's)."""
    from . import procs
    from .fitting import worker
    from .proxy import load_proxy

    with procs.job_dir("qnet_fit_") as job:
        np.savez(os.path.join(job, "volume.npz"), density=vol.density, index_to_world=vol.index_to_world)
        request = {"job_dir": job, "kwargs": kwargs, "meta": json.loads(json.dumps(vol.meta, default=str)),
                   "threads": _fit_threads()}
        out = procs.run("qnet_addon.fitting.worker", request, worker.WHAT, worker.ADVICE, progress=progress,
                        cancel=cancel, job=job, python=python)
        return load_proxy(out)


# ----------------------------------------------------------------- render
def _compile_pending(methods, backend):
    """Names of the cached numba kernels the methods will run that must be compiled first."""
    from . import integrators
    try:
        chosen = integrators.resolve(integrators.expand_methods(methods), backend)
    except Exception:  # noqa: BLE001 - the render itself says what is wrong with the methods
        return []
    return integrators.pending_compiles(chosen.values())


def render_images(camera, methods, volume=None, proxy=None, interpolation=None, density_multiplier=1.0,
                  resolution=None, workers=None, schedule="dynamic", chunk=4096, cancel=None, progress=None,
                  render_pool=None, backend=None):
    """{method: (H, W) tau} (row 0 = top), timings {method: seconds}, stats.

    The one place that chooses the renderer: the core's process pool when it
    is there (``render_pool``: a ``pool.RenderPool`` whose workers are reused),
    else :func:`render.render_method` in this process.  Both call the same
    registry entries with the camera's clip range, so they give the same image.
    """
    if progress:
        pending = _compile_pending(methods, backend)
        if pending:
            # the workers' first call compiles them (10-50 s) before any pixel comes back
            progress({"stage": COMPILING, "fraction": 0.0, "compiling": pending})
    try:
        from . import pool
    except ImportError:
        pool = None
    if pool is not None:
        def pool_progress(done, total):
            if progress:
                progress({"stage": "rendering", "fraction": done / max(total, 1), "pixels": done})
        common = dict(volume=volume, proxy=proxy, interpolation=interpolation,
                      density_multiplier=density_multiplier, resolution=resolution, schedule=schedule, chunk=chunk,
                      cancel=cancel, progress=pool_progress, backend=backend)
        if render_pool is not None:          # workers kept across renders (turntable views)
            opts = {k: v for k, v in POOL_OPTIONS.items() if k not in pool.POOL_ARGS}
            r = render_pool.render(camera, list(methods), **common, **opts)
        else:
            r = pool.render(camera, list(methods), workers=workers or None, **common, **POOL_OPTIONS)
        t = dict(r.timings)
        per_method = t.get("method_s") or {}
        timings = {m: float(per_method.get(m, t.get("render_s", 0.0))) for m in methods}
        stats = dict(r.stats or {})
        stats.update(renderer="pool", workers=r.workers, schedule=r.schedule, chunk=r.chunk,
                     wall_s=t.get("wall_s"), setup_s=t.get("setup_s"), render_s=t.get("render_s"),
                     backends=dict(r.meta.get("backends", {})), threads=r.workers,
                     fallback=_fallbacks(r.meta.get("backends", {})))
        return dict(r.images), timings, stats
    from . import integrators
    from .render import render_method

    methods = integrators.expand_methods(methods)
    chosen = integrators.resolve(methods, backend)
    images, timings = {}, {}
    is_cancelled = cancel_test(cancel)
    for i, m in enumerate(methods):
        if is_cancelled():
            raise JobCancelled("The render was cancelled; no image was produced.")
        if progress:
            progress({"stage": f"rendering {chosen[m].label}", "fraction": i / len(methods)})
        t0 = time.perf_counter()
        source = volume if chosen[m].source == "volume" else proxy
        tau, _ = render_method(m, source, camera, interpolation, density_multiplier, resolution,
                               backend=chosen[m].backend)
        timings[m] = time.perf_counter() - t0
        images[m] = np.asarray(tau, dtype=np.float64)
    from .jit import numba_threads

    backends_run = {m: e.backend for m, e in chosen.items()}
    return images, timings, {"renderer": "single-process", "backends": backends_run,
                             "threads": numba_threads() or 1, "fallback": _fallbacks(backends_run)}


def _fallbacks(backends_run):
    """``{method: why}`` for each method that ran on a backend other than its best one (e.g. the
    NumPy DDA because numba does not import here: "numba not importable: ...")."""
    from . import integrators

    out = {}
    for m, b in backends_run.items():
        best = integrators.entries(m)[0]
        if best.backend != b:
            out[m] = best.unavailable() or f"the {b} backend was asked for"
    return out


def backend_lines(summary):
    """What the panel says about the backends of a render (:func:`render_summary`), one line each:
    "DDA: numba (2 worker processes)", "DDA: NumPy fallback: numba not importable: ..."."""
    names = {"numba": "numba", "numpy": "NumPy", "torch": "PyTorch"}
    lines = []
    threads = summary.get("threads")
    pooled = summary.get("renderer") == "pool"
    for m, b in (summary.get("backends") or {}).items():
        try:
            label = method_label(m)
        except QNetError:
            label = m
        why = (summary.get("fallback") or {}).get(m)
        if why:
            lines.append(f"{label}: {names.get(b, b)} fallback: {why}")
        elif isinstance(threads, int) and threads > 0:
            unit = ("worker process" if pooled else "thread") + ("es" if pooled and threads != 1 else
                                                                  "s" if threads != 1 else "")
            lines.append(f"{label}: {names.get(b, b)} ({threads} {unit})")
        else:
            lines.append(f"{label}: {names.get(b, b)}")
    return lines


def error_overlay(tau, tau_ref, slack=0.1, vmax=0.1, alpha=0.65, colormap="magma"):  # legend: state.LEGEND_MAP
    """Colour-mapped relative error blended over the reference transmittance: (H, W, 3)."""
    from . import metrics

    rel = metrics.error_maps(tau, tau_ref, slack)["relative_error"]
    rgb = metrics.colormap(rel, 0.0, vmax, colormap)
    return metrics.overlay(np.exp(-np.asarray(tau_ref, dtype=np.float64)), rgb, alpha), rel


def render_task(spec_dict, frame, camera_dict, model_text, settings, progress, cancel):
    """Read the frame, check the model, render the chosen methods, compare them."""
    from . import integrators, metrics
    from .io.camera import CameraSpec

    methods = integrators.expand_methods(settings["methods"])
    progress({"stage": "reading", "fraction": 0.0})
    camera = CameraSpec.from_dict(camera_dict)
    vol = load_volume(spec_dict, frame)
    proxy = None
    if any(integrators.get(m).source == "proxy" for m in methods):
        proxy = model_for_volume(model_text, vol, frame)
    from . import pool

    # The session's pool when the application keeps one (Blender: operators/session_pool.py), so a
    # single render skips the workers' start-up; otherwise workers for this render only.
    pool_args = {k: v for k, v in POOL_OPTIONS.items() if k in pool.POOL_ARGS and k != "workers"}
    with pool.SESSION.use(settings.get("workers"), **pool_args) as session_pool:
        images, timings, stats = render_images(
            camera, methods, volume=vol, proxy=proxy, interpolation=settings.get("interpolation"),
            density_multiplier=settings.get("density_multiplier", 1.0), resolution=settings.get("resolution"),
            workers=settings.get("workers"), schedule=settings.get("schedule", "dynamic"),
            chunk=settings.get("chunk", 4096), cancel=cancel, progress=progress, backend=settings.get("backend"),
            render_pool=session_pool)
    out = {"images": images, "timings": timings, "stats": stats, "source": source_info(vol),
           "frame": int(frame), "domain": spec_dict.get("name")}
    ref, approx = integrators.COMPARE
    if approx in images and ref in images:
        slack = float(settings.get("slack", 0.1))
        out["summary"] = metrics.summary(images[approx], images[ref])
        out["overlay"], out["rel_error"] = error_overlay(images[approx], images[ref], slack,
                                                         vmax=float(settings.get("error_max", 0.1)))
        out["slack"] = slack
    return out


def render_summary(result):
    """The JSON-able figures of a render for the panel (no arrays)."""
    st = result.get("stats", {})
    s = {"timings": {k: float(v) for k, v in result["timings"].items()},
         "wall_s": st.get("wall_s"), "renderer": st.get("renderer"), "workers": st.get("workers"),
         "frame": result.get("frame"), "domain": result.get("domain"),
         "size": list(next(iter(result["images"].values())).shape[::-1]),
         "backends": dict(st.get("backends") or {}), "threads": st.get("threads"),
         "fallback": dict(st.get("fallback") or {})}
    if "summary" in result:
        s["metrics"] = result["summary"]
        s["slack"] = result.get("slack", 0.1)
    return s


# ------------------------------------------------------------- output paths
def expand_frame_path(path, frame, blend_dir=""):
    """Blender-style output path: ``//`` relative to the .blend, ``#`` runs -> zero-padded frame."""
    import re

    if path.startswith("//"):
        path = os.path.join(blend_dir or os.getcwd(), path[2:])
    path = re.sub(r"#+", lambda m: f"{int(frame):0{len(m.group(0))}d}", path)
    return os.path.abspath(os.path.expanduser(path))


def exr_channels(images, overlay=None, rel_error=None, transmittance=False):
    """EXR channels for a result set: one per method (+ the error overlay's RGB)."""
    ch = {}
    for m, tau in images.items():
        v = np.exp(-tau) if transmittance else tau
        ch[method_label(m).replace("-", "")] = np.asarray(v, dtype=np.float32)
    if rel_error is not None:
        ch["RelError"] = np.asarray(rel_error, dtype=np.float32)
    if overlay is not None:
        for i, c in enumerate("RGB"):
            ch[f"Error.{c}"] = np.asarray(overlay[..., i], dtype=np.float32)
    return ch
