"""Fitting a frame range: one proxy per frame, each warm-started from the one before.

bpy-free, and the one loop behind ``fit --frames`` (:mod:`qnet_addon.cli`), the
panel's frame-range fit (:func:`qnet_addon.tasks.fit_frames_task`, through the
fit worker) and, per chunk, a distributed runner: a chunk is ``(frames, warm)``,
and :attr:`FrameRangeFit.last` is the ``warm`` of the chunk after it.

:func:`fit_frames` reads each frame, fits it (``fitting.train.fit`` unless told
otherwise) starting from the previous frame's proxy, and returns a
:class:`FrameRangeFit`: the :class:`~qnet_addon.proxy.ProxySequence` of the
frames it fitted plus one row of figures per frame.

* A frame that cannot be fitted for a reason in its data (not in the cache,
  no smoke, NaN voxels: a :class:`~qnet_addon.errors.VolumeError`) is skipped
  and reported: its row holds the sentence, a ``"frame failed"`` progress
  report carries it, and the next frame starts from the last proxy fitted.
  When no frame of the range could be fitted, the first frame's error is raised.
* Any other error (a bad setting, a worker that died) stops the range.
* ``cancel`` is polled before each frame and by the fit itself inside it;
  a cancel raises :class:`~qnet_addon.errors.FitCancelled` and returns nothing,
  so nothing half-done is kept.

Progress reports are the fit's own (``stage``, ``iteration``, ``rmse``, ...)
with the frame added (``frame``, ``frame_index`` k of ``frames`` n, ``done``
frames finished) and the clock made the range's: ``elapsed`` since the range
started, ``eta`` the estimated time left for the whole range, ``fraction`` of
the range done; the frame's own clock is ``frame_elapsed`` / ``frame_eta``.
After each frame one report has ``stage`` "fitted" (or "frame failed") and
``row``, that frame's figures.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

from ..errors import FitCancelled, VolumeError, cancel_test
from .train import shortfall_text

#: The row of a fitted frame: what the panel, the CLI and a farm's log show per frame.
ROW_KEYS = ("frame", "seconds", "load_seconds", "rmse", "rmse_rel", "max_density", "target_rmse", "target_met",
            "floats", "voxels", "nets", "render_cost", "warm_started", "warm_start_kept", "shortfall")
#: How the CLI and the panel say that a warm-started frame was fitted cold (``warm_start_kept`` False).
FITTED_COLD = "fitted cold: the previous frame's nets were still too far from the target after a round"


@dataclass
class FrameRangeFit:
    """What :func:`fit_frames` returns."""

    sequence: object                       # ProxySequence of the fitted frames
    rows: list = field(default_factory=list)   # one dict per requested frame, in order

    @property
    def fitted(self):
        return [r["frame"] for r in self.rows if "error" not in r]

    @property
    def failed(self):
        """``[{"frame", "error", "error_type"}]`` of the frames that could not be fitted."""
        return [r for r in self.rows if "error" in r]

    @property
    def last(self):
        """The proxy of the last frame fitted: the warm start of the chunk that follows."""
        return self.sequence.proxies[self.fitted[-1]]


def frame_row(frame, proxy, volume, fit_seconds, load_seconds, warm_started):
    """The figures of one fitted frame (JSON-able)."""
    m = proxy.meta
    tr = m.get("training") or {}
    return {"frame": int(frame), "seconds": float(fit_seconds), "load_seconds": float(load_seconds),
            "rmse": tr.get("rmse"), "rmse_rel": tr.get("rmse_rel"), "max_density": tr.get("max_density"),
            "target_rmse": m.get("target_rmse"), "target_met": m.get("target_met"),
            "floats": int(proxy.n_floats()), "voxels": int(volume.density.size), "nets": len(proxy.nets),
            "render_cost": m.get("render_cost"), "warm_started": bool(warm_started),
            "warm_start_kept": _warm_kept(m) if warm_started else None,
            "shortfall": shortfall_text(m)}


def _warm_kept(meta):
    """Whether a warm-started frame's proxy grew from the warm start (False: the fit gave the warm
    units up and the cold search's model stands; see train.WARM_ROUNDS)."""
    given_up = (meta.get("auto_search") or {}).get("warm_start_given_up")
    return True if given_up is None else bool(given_up["kept"])


def _loader(source):
    """``source`` as a function frame -> Volume: a DomainSpec (or its dict) reads the baked cache."""
    if callable(source):
        return source
    from ..io.mantaflow import DomainSpec, load_domain_volume

    spec = source if isinstance(source, DomainSpec) else DomainSpec.from_dict(dict(source))
    return lambda frame: load_domain_volume(spec, int(frame))


def _train_fit(volume, kwargs, progress, cancel, warm_start):
    from .train import fit

    return fit(volume, progress=progress, cancel=cancel, warm_start=warm_start, **kwargs)


def fit_frames(source, frames, fit_kwargs, progress=None, cancel=None, warm=None, *, fit=None, meta=None,
               on_frame=None):
    """Fit every frame of ``frames`` (in order), each warm-started from the previous frame's proxy.

    source:     a DomainSpec or its dict (frames come from its baked cache), or a
                function frame -> Volume.
    fit_kwargs: keyword arguments of ``fitting.train.fit`` (neurons, bricks, seconds
                per frame, target_rmse, ...); ``target_fraction`` instead of
                ``target_rmse`` sets each frame's target to that fraction of its
                own peak density.
    warm:       the proxy the first frame starts from (the previous chunk's
                :attr:`FrameRangeFit.last`), or None for a cold first frame.
    fit:        ``fit(volume, kwargs, progress, cancel, warm_start) -> Proxy``;
                default ``fitting.train.fit`` in this process.
    meta:       extra metadata for every frame's proxy and the sequence (e.g. ``source``).
    on_frame:   ``on_frame(row, proxy, volume)`` after each frame (proxy and volume
                None for a frame that failed).

    Returns a :class:`FrameRangeFit`; see the module docstring for errors,
    cancel and progress.
    """
    from ..proxy import ProxySequence
    from ..render import check_renderable

    frames = [int(f) for f in frames]
    if not frames:
        raise VolumeError("No frames to fit; give a frame range such as 30-40.")
    if len(set(frames)) != len(frames):
        raise VolumeError(f"The frames to fit repeat a frame ({frames}); give each frame once.")
    load, fit = _loader(source), fit or _train_fit
    is_cancelled = cancel_test(cancel)
    report = progress or (lambda info: None)
    kwargs = dict(fit_kwargs)
    fraction = kwargs.pop("target_fraction", None)
    extra = dict(meta or {})
    n, t0 = len(frames), time.perf_counter()
    proxies, rows, first_error = {}, [], None
    last = warm                          # what the next frame starts from: the last proxy fitted
    durations = []                       # wall seconds of each frame fitted (read + fit)
    budget = float(kwargs.get("seconds") or 0.0)

    def clock(k, frame_elapsed=None, frame_eta=None, finished=False):
        """(elapsed, eta, fraction) of the range while frame k (1-based) is ``frame_elapsed`` into
        its fit with ``frame_eta`` left (None: not started), or has ``finished``.  Frames to come
        take the mean of those finished; before any has, this frame's own total, or the budget."""
        started = frame_elapsed is not None
        fe, feta = (float(frame_elapsed), float(frame_eta or 0.0)) if started else (0.0, 0.0)
        if durations:
            per_frame = sum(durations) / len(durations)
        else:
            per_frame = (fe + feta) or budget
        if finished:
            inside, here = 1.0, 0.0
        elif started:
            inside, here = (min(fe / (fe + feta), 1.0) if fe + feta > 0 else 0.0), feta
        else:
            inside, here = 0.0, per_frame
        return time.perf_counter() - t0, here + (n - k) * per_frame, (k - 1 + inside) / n

    for k, f in enumerate(frames, start=1):
        where = {"frame": f, "frame_index": k, "frames": n, "done": k - 1}
        if is_cancelled():
            raise FitCancelled(f"The fit was cancelled before frame {f} ({k} of {n}); nothing was saved.")
        t_frame = time.perf_counter()
        elapsed, eta, frac = clock(k)
        report({**where, "stage": "reading", "elapsed": elapsed, "eta": eta, "fraction": frac,
                "frame_elapsed": 0.0, "frame_eta": None})
        try:
            vol = load(f)
            check_renderable(vol)            # an empty frame: one sentence naming it
        except VolumeError as exc:
            first_error = first_error or exc
            row = {"frame": f, "error": str(exc), "error_type": type(exc).__name__}
            rows.append(row)
            elapsed, eta, frac = clock(k, finished=True)
            report({**where, "done": k, "stage": "frame failed", "row": row, "elapsed": elapsed, "eta": eta,
                    "fraction": frac})
            if on_frame is not None:
                on_frame(row, None, None)
            continue
        load_s = time.perf_counter() - t_frame
        frame_kwargs = dict(kwargs)
        if fraction:
            frame_kwargs["target_rmse"] = float(fraction) * max(float(vol.density.max()), 1e-30)
        warm_start = last

        def frame_progress(p, k=k, where=where, load_s=load_s):
            fe, feta = float(p.get("elapsed") or 0.0) + load_s, float(p.get("eta") or 0.0)
            elapsed, eta, frac = clock(k, fe, feta)
            report({**p, **where, "elapsed": elapsed, "eta": eta, "fraction": frac,
                    "frame_elapsed": fe, "frame_eta": feta})

        t_fit = time.perf_counter()
        proxy = fit(vol, frame_kwargs, frame_progress, cancel, warm_start)
        fit_s = time.perf_counter() - t_fit
        proxy.meta.update({**extra, "frame": f, "warm_started": warm_start is not None})
        if vol.meta.get("domain") is not None:
            proxy.meta.setdefault("domain", vol.meta["domain"])
        proxies[f] = last = proxy
        row = frame_row(f, proxy, vol, fit_s, load_s, warm_start is not None)
        rows.append(row)
        durations.append(time.perf_counter() - t_frame)
        elapsed, eta, frac = clock(k, finished=True)
        report({**where, "done": k, "stage": "fitted", "row": row, "elapsed": elapsed, "eta": eta,
                "fraction": frac, "rmse": row["rmse"]})
        if on_frame is not None:
            on_frame(row, proxy, vol)
    if not proxies:
        raise first_error
    fitted = [r["frame"] for r in rows if "error" not in r]
    seq_meta = {**extra, "frames": fitted, "frames_requested": frames,
                "frames_failed": [r["frame"] for r in rows if "error" in r],
                "seconds_per_frame": kwargs.get("seconds"), "warm_start": "previous frame's hidden units",
                "warm_first": warm is not None}
    domain = next((p.meta.get("domain") for p in proxies.values() if p.meta.get("domain")), None)
    if domain is not None:
        seq_meta.setdefault("domain", domain)
    return FrameRangeFit(ProxySequence(proxies, meta=seq_meta), rows)
