"""Read scene state out of a .blend without importing bpy in this process.

The CLI and headless users may hand the core a ``.blend``.  The core never
imports bpy, so ``io/blend_child.py`` runs in a child process
(``python -m qnet_addon.io.blend_child`` through :func:`qnet_addon.procs.run`,
with this interpreter, which must have the bpy module) and returns the smoke
domain and camera.  The child is isolated: a bpy process that aborts at exit
cannot take this one down, and no state leaks.
"""
from __future__ import annotations

import os

from ..errors import QNetError

#: The child's entry point (a module of the core, run with ``-m``).
EXTRACTOR = "qnet_addon.io.blend_child"
WHAT = "The .blend reader"
ADVICE = ("check that the file opens in Blender, that its smoke domain's cache directory is where the domain "
          "points, and that `pip install bpy==5.0.1` is done")


def extract(blend, frame=None, domain=None, camera=None, timeout=300):
    """``{"domain": DomainSpec dict, "camera": CameraSpec dict, "frame": int, ...}`` of ``blend``."""
    from .. import procs

    blend = os.fspath(blend)
    if not os.path.exists(blend):
        raise QNetError(f"The file {blend!r} does not exist; check the path.")
    request = {"blend": os.path.abspath(blend), "frame": None if frame is None else int(frame),
               "domain": domain, "camera": camera}
    return procs.run(EXTRACTOR, request, WHAT, ADVICE, timeout=timeout)
