"""The work of one frame, as a worker runs it: plain functions of plain data.

A sequence is two tasks per frame (:mod:`qnet_addon.distributed.runner` builds
them): :func:`fit_frame` and :func:`render_frame`.

* ``fit_frame(job, frame, previous, data)`` reads the frame and fits its proxy,
  warm-started from ``previous``: the result of the previous frame's
  ``fit_frame`` in the same chunk (a dict), the bytes of its model (a resumed
  run reads them from disk), or None (the chunk's first frame starts cold).
  The fit tasks of one chunk form a chain; chunks run side by side.
* ``render_frame(job, frame, fitted, data)`` renders the fitted proxy and the
  exact DDA from the job's camera and returns the τ images and error maps as
  EXR bytes.  It depends on the frame's fit only, so renders of earlier frames
  run while later frames fit.

Both return dicts of bytes, numbers and strings: nothing is written here.  The
client writes what comes back, all of a frame's files or none, so a worker that
dies half way leaves no file behind, and Dask reruns its task elsewhere.

A frame that cannot be done for a reason in its data (not in the cache,
corrupt, NaN voxels, no smoke: a :class:`~qnet_addon.errors.QNetError`) is not
an error of the task: it returns ``status`` "failed" with the sentence, and the
next frame of its chunk starts from the last model fitted (``carry``).  Any
other exception propagates, so that Dask retries the task.

``data`` is None when the worker reads the cache at ``job["domain"]``'s path,
or the frame's cache files as bytes (:func:`read_frame_files`), which the
worker puts in a private temporary folder for the read.
"""
from __future__ import annotations

import io
import os
import socket
import tempfile
import time

from ..errors import QNetError, VolumeError

#: The images one rendered frame has, as (key, EXR channel): tau of both methods and the error maps.
IMAGES = ("tau_qnet", "tau_dda", "relerr", "Terr")


def read_frame_files(domain, frame):
    """The cache files Blender reads for ``frame`` of ``domain`` (a DomainSpec dict), as
    ``{"vdb": (subfolder, name, bytes), "config": (subfolder, name, bytes)}``: what a worker
    that cannot see the cache is sent.  Raises the cache's sentence when the frame is missing."""
    from ..io.mantaflow import DomainSpec, domain_files

    vdb_path, cfg_path, _ = domain_files(DomainSpec.from_dict(dict(domain)), int(frame))
    out = {"origin": os.path.dirname(os.path.dirname(vdb_path))}
    for role, path in (("vdb", vdb_path), ("config", cfg_path)):
        with open(path, "rb") as f:
            out[role] = (os.path.basename(os.path.dirname(path)), os.path.basename(path), f.read())
    return out


def load_frame(job, frame, data=None):
    """The frame's Volume, read from the cache path or from ``data`` (see the module docstring)."""
    from ..io.mantaflow import DomainSpec, load_domain_volume

    domain = dict(job["domain"])
    if data is not None and "error" in data:       # the client could not read the frame: its sentence
        raise VolumeError(data["error"][1])
    if data is None:
        return load_domain_volume(DomainSpec.from_dict(domain), int(frame))
    with tempfile.TemporaryDirectory(prefix="qnet-frame-") as tmp:
        for sub, name, blob in (data["vdb"], data["config"]):
            os.makedirs(os.path.join(tmp, sub), exist_ok=True)
            with open(os.path.join(tmp, sub, name), "wb") as f:
                f.write(blob)
        try:
            vol = load_domain_volume(DomainSpec.from_dict({**domain, "cache_directory": tmp, "blend_dir": ""}),
                                     int(frame))
        except QNetError as exc:      # name the client's files, not this private copy
            raise type(exc)(str(exc).replace(tmp, data["origin"])) from None
    vol.meta["source"] = os.path.join(data["origin"], data["vdb"][0], data["vdb"][1])
    return vol


class _Threads:
    """Run with ``n`` torch and numba threads (a Dask worker runs one task per thread; the
    defaults would start a thread per core in every task), restored after.  ``load``: the
    library the task is about to use, imported here; the other is set only if loaded."""

    def __init__(self, n, load):
        self.n, self.load = n, load
        self.saved = []

    def __enter__(self):
        import importlib
        import sys

        if not self.n:
            return self
        for name in ("torch", "numba"):
            if name != self.load and name not in sys.modules:
                continue
            try:
                lib = importlib.import_module(name)
            except ImportError:
                continue
            n = int(self.n) if name == "torch" else min(int(self.n), lib.config.NUMBA_NUM_THREADS)
            self.saved.append((lib.set_num_threads, lib.get_num_threads()))
            lib.set_num_threads(n)
        return self

    def __exit__(self, *exc):
        for setter, value in reversed(self.saved):
            setter(value)
        return False


_WARM_KERNELS = []


def _warm_kernels(vol, proxy, camera, settings):
    """Load the compiled kernels once per process with a 2 x 2 render, so that a frame's render
    time is the render's, not numba's cache load; the load's seconds (0.0 after the first)."""
    from ..render import render_both

    if _WARM_KERNELS:
        return 0.0
    t0 = time.perf_counter()
    render_both(vol, proxy, camera, settings.get("interpolation"), 1.0, (2, 2), backend=settings.get("backend"))
    _WARM_KERNELS.append(True)
    return time.perf_counter() - t0


def _where():
    return f"{socket.gethostname()}:{os.getpid()}"


def _carry_of(previous):
    """The model bytes a frame starts from (see :func:`fit_frame`)."""
    if previous is None or isinstance(previous, (bytes, bytearray)):
        return previous
    return previous.get("carry")


def _failed(frame, exc, carry, stage, t0):
    return {"frame": int(frame), "status": "failed", "stage": stage, "error": " ".join(str(exc).split()),
            "error_type": type(exc).__name__, "carry": carry, "worker": _where(),
            "seconds": time.perf_counter() - t0}


def fit_frame(job, frame, previous=None, data=None):
    """Read and fit ``frame``; see the module docstring.  Returns ``{"frame", "status": "fitted",
    "model": bytes, "carry": bytes, "row": {...}, "worker", "seconds"}`` or a "failed" dict.

    The frame goes through :func:`fitting.sequence.fit_frames` (a range of one frame, warm-started
    from ``previous``), the loop of ``fit --frames`` and the panel: the same target per frame's
    peak, the same metadata and the same row."""
    from ..fitting.sequence import fit_frames
    from ..proxy import load_model

    t0 = time.perf_counter()
    carry = _carry_of(previous)
    warm = load_model(io.BytesIO(carry)) if carry is not None else None
    try:
        with _Threads(job.get("threads"), "torch"):
            done = fit_frames(lambda f: load_frame(job, f, data), [int(frame)], job["fit"], warm=warm,
                              meta=job.get("meta"))
    except VolumeError as exc:     # the frame's data (a range of one frame raises its reading error)
        return _failed(frame, exc, carry, "reading", t0)
    except QNetError as exc:
        return _failed(frame, exc, carry, "fitting", t0)
    model = done.sequence.proxies[int(frame)].to_bytes()
    return {"frame": int(frame), "status": "fitted", "model": model, "carry": model, "row": done.rows[0],
            "worker": _where(), "seconds": time.perf_counter() - t0}


def render_frame(job, frame, fitted, data=None):
    """Render the fitted frame (Q-Net and exact DDA) at the job's camera; see the module docstring.
    Returns the fit's dict with ``images`` ({name: EXR bytes}) and ``render`` (times, errors) added;
    a frame whose fit failed comes back as it was."""
    from ..io.camera import CameraSpec
    from ..io.imageio import exr_bytes
    from ..proxy import load_model
    from ..render import render_both

    if fitted.get("status") != "fitted":
        return dict(fitted)
    t0 = time.perf_counter()
    out = {k: v for k, v in fitted.items() if k != "carry"}
    settings = dict(job["render"])
    try:
        vol = load_frame(job, frame, data)
        proxy = load_model(io.BytesIO(fitted["model"]))
        camera = CameraSpec.from_dict(job["camera"])
        with _Threads(job.get("threads"), "numba"):
            load_s = _warm_kernels(vol, proxy, camera, settings)
            taus, maps, info = render_both(vol, proxy, camera,
                                           settings.get("interpolation"), settings.get("density_multiplier", 1.0),
                                           settings.get("resolution"), slack=settings.get("slack", 0.1),
                                           backend=settings.get("backend"))
    except QNetError as exc:
        failed = _failed(frame, exc, None, "rendering", t0)
        failed.pop("carry")
        return {**out, **failed}
    pick = {"tau_qnet": taus["qnet"], "tau_dda": taus["dda"], "relerr": maps["relative_error"],
            "Terr": maps["T_error"]}
    import numpy as np

    out["images"] = {k: exr_bytes({"Y": np.asarray(pick[k], dtype=np.float32)}) for k in IMAGES}
    m = info["metrics"]
    out["render"] = {"qnet_s": info["qnet"]["qnet_s"], "dda_s": info["dda"]["march_s"],
                     "speedup_qnet_vs_dda": info["speedup_qnet_vs_dda"],
                     "size": [int(taus["qnet"].shape[1]), int(taus["qnet"].shape[0])],
                     "metrics": m, "kernel_load_s": load_s, "worker": _where(), "seconds": time.perf_counter() - t0}
    return out
