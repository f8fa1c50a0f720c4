"""What a sequence run does, before anything runs: chunks, per-frame input keys, output paths, resume.

No Dask here: the plan is plain data, so that the serial run, the Dask run and
the tests share it.
"""
from __future__ import annotations

import hashlib
import json
import math
import os

from .._version import __version__
from .frame_task import IMAGES

#: sequence.json's format name and version.
RUN_FORMAT = "qnet-sequence-run"
RUN_VERSION = 1


def chunks(frames, length):
    """``frames`` (in order) cut into contiguous chunks of ``length`` frames (the last may be shorter).
    Within a chunk each frame starts from the previous frame's model; each chunk starts cold."""
    length = int(length)
    if length < 1:
        raise ValueError("a chunk holds at least one frame")
    return [list(frames[i:i + length]) for i in range(0, len(frames), length)]


def default_chunk(n_frames, workers):
    """One chunk per worker: the fewest cold starts that keep every worker busy (``bench/bench_dask.py``
    measures the choice against shorter chunks)."""
    return max(1, math.ceil(int(n_frames) / max(int(workers), 1)))


def _digest(path):
    h = hashlib.blake2b(digest_size=20)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def frame_key(job, frame):
    """A digest of everything a frame's outputs depend on: its cache files' content, the domain's
    placement, the camera, the fit and render settings and the library version.  A frame whose
    inputs cannot be read gets a key that no finished frame has."""
    from ..errors import QNetError
    from ..io.mantaflow import DomainSpec, domain_files

    domain = {k: v for k, v in dict(job["domain"]).items() if k not in ("cache_directory", "blend_dir")}
    head = json.dumps({"domain": domain, "camera": job.get("camera"), "fit": job.get("fit"),
                       "render": job.get("render"), "frame": int(frame), "library": __version__},
                      sort_keys=True, default=str)
    h = hashlib.blake2b(head.encode(), digest_size=20)
    try:
        vdb, cfg, _ = domain_files(DomainSpec.from_dict(dict(job["domain"])), int(frame))
        for path in (vdb, cfg):
            h.update(os.path.basename(path).encode() + b"\0" + _digest(path).encode())
    except (QNetError, OSError) as exc:
        h.update(f"unreadable: {exc}".encode())
    return h.hexdigest()


def output_paths(out_dir, frame, render=True):
    """``{name: path}`` of one frame's files; ``frame`` is the marker written with them."""
    f = f"{int(frame):04d}"
    paths = {"model": os.path.join(out_dir, "models", f"model_{f}.npz")}
    if render:
        for name in IMAGES:
            paths[name] = os.path.join(out_dir, name, f"{name}_{f}.exr")
    paths["frame"] = os.path.join(out_dir, "frames", f"frame_{f}.json")
    return paths


def finished(out_dir, frame, key, render=True):
    """The marker of ``frame`` when its outputs exist, are the ones the marker lists (by digest) and
    were made from inputs with this ``key``; else None (the frame is to be done)."""
    paths = output_paths(out_dir, frame, render)
    try:
        with open(paths["frame"], encoding="utf-8") as f:
            marker = json.load(f)
    except (OSError, ValueError):
        return None
    if not isinstance(marker, dict) or marker.get("key") != key:
        return None
    listed = marker.get("outputs") or {}
    for name, path in paths.items():
        if name == "frame":
            continue
        rel = os.path.relpath(path, out_dir)
        if listed.get(rel) is None or not os.path.isfile(path):
            return None
        try:
            if _digest(path) != listed[rel]:
                return None
        except OSError:
            return None
    return marker


def blob_digest(data):
    return hashlib.blake2b(data, digest_size=20).hexdigest()
