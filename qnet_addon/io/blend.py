"""Read scene state out of a .blend without importing bpy in this process.

The CLI and headless users may hand the core a ``.blend``.  The core never
imports bpy, so ``io/blend_child.py`` runs in a child
process (with this interpreter, which must have the bpy module) and returns
the smoke domain and camera as JSON.  The child is isolated: a bpy process
that aborts at exit cannot take this one down, and no state leaks.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile

from ..errors import QNetError

#: The child's entry point (a module of the core, run with ``-m``).
EXTRACTOR = "qnet_addon.io.blend_child"
_CORE_PARENT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def extract(blend, frame=None, domain=None, camera=None, timeout=300):
    """``{"domain": DomainSpec dict, "camera": CameraSpec dict, "frame": int, ...}`` of ``blend``."""
    blend = os.fspath(blend)
    if not os.path.exists(blend):
        raise QNetError(f"The file {blend!r} does not exist; check the path.")
    with tempfile.TemporaryDirectory(prefix="qnet-blend-") as tmp:
        out = os.path.join(tmp, "scene.json")
        cmd = [sys.executable, "-m", EXTRACTOR, os.path.abspath(blend), "--out", out]
        if frame is not None:
            cmd += ["--frame", str(int(frame))]
        if domain:
            cmd += ["--domain", domain]
        if camera:
            cmd += ["--camera", camera]
        try:
            env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [_CORE_PARENT, os.environ.get("PYTHONPATH")])))
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
        except subprocess.TimeoutExpired:
            raise QNetError(f"Reading {blend!r} took longer than {timeout} s; check the file opens in Blender.") from None
        if not os.path.exists(out):
            tail = (proc.stderr or proc.stdout or "").strip().splitlines()[-1:] or ["no output"]
            raise QNetError(f"Reading {blend!r} with the bpy module failed ({tail[0]}); check that `pip install bpy==5.0.1` is done and the file opens.")
        with open(out) as f:
            result = json.load(f)
    if not result.get("ok"):
        raise QNetError(result.get("error", f"Reading {blend!r} failed."))
    return result
