"""OpenVDB access through OpenVDB's own Python module (never a hand-written parser).

Blender >= 4.4 bundles the module as ``openvdb``; older releases call it
``pyopenvdb``.  Inside Blender either is importable once
``bpy.utils.expose_bundled_modules()`` has run (4.4+) or directly (< 4.4).
Outside Blender -- worker processes, the CLI -- the module that ships inside
the PyPI ``bpy`` wheel is found by locating that wheel's bundled
``site-packages`` folder *without importing bpy*.
"""
from __future__ import annotations

import glob
import importlib
import importlib.util
import os
import sys

import numpy as np

from ..errors import VolumeError

_MODULE = None


def _bundled_site_packages():
    """site-packages folders bundled inside an installed ``bpy`` wheel (not imported)."""
    try:
        spec = importlib.util.find_spec("bpy")
    except (ImportError, ValueError):
        return []
    if spec is None or not spec.submodule_search_locations:
        return []
    found = []
    for root in spec.submodule_search_locations:
        found += sorted(glob.glob(os.path.join(root, "*", "python", "lib", "python3*", "site-packages")))
    return found


def _import_any():
    for name in ("openvdb", "pyopenvdb"):  # Blender >= 4.4 / older
        try:
            return importlib.import_module(name)
        except ImportError:
            pass
    return None


def openvdb_module():
    """Return OpenVDB's Python module (``openvdb`` or ``pyopenvdb``), or raise a clear error."""
    global _MODULE
    if _MODULE is None:
        _MODULE = _import_any()
    for path in ([] if _MODULE is not None else _bundled_site_packages()):
        if path not in sys.path:
            sys.path.append(path)
        _MODULE = _import_any()
        if _MODULE is not None:
            break
    if _MODULE is not None:
        return _MODULE
    raise VolumeError(
        "OpenVDB's Python module is not available; install the bpy module (pip install bpy==5.0.1) "
        "or run inside Blender, which bundles it.")


def grid_names(path):
    vdb = openvdb_module()
    try:
        return [m.name for m in vdb.readAllGridMetadata(os.fspath(path))]
    except Exception as exc:
        raise VolumeError(f"{os.fspath(path)!r} is not a readable OpenVDB file ({exc}); check the file or re-bake the cache.") from None


def read_grid_dense(path, grid="density"):
    """Read one float grid as a dense array over its active-voxel bounding box.

    Returns ``(array float32 (nx, ny, nz), ijk_min (3,) int, metadata dict,
    index_to_vdb_world 4x4)``; ``array[a, b, c]`` is VDB voxel
    ``ijk_min + (a, b, c)``.  An empty grid gives a (0, 0, 0) array.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise VolumeError(f"VDB file {path!r} does not exist; check the path or bake the cache.")
    vdb = openvdb_module()
    names = grid_names(path)
    if grid not in names:
        raise VolumeError(f"{path!r} has no grid named {grid!r} (it has: {', '.join(n for n in names if n) or 'none'}); pick one of those grids.")
    try:
        g = vdb.read(path, grid)
    except Exception as exc:
        raise VolumeError(f"Could not read grid {grid!r} from {path!r} ({exc}); re-bake or re-export the file.") from None
    if g.valueTypeName not in ("float", "double", "half"):
        raise VolumeError(f"Grid {grid!r} in {path!r} holds {g.valueTypeName} values, not scalar densities; pick a scalar grid such as 'density'.")
    try:
        meta = dict(g.metadata)
    except Exception:
        meta = {}
    xform = np.eye(4)
    try:
        # indexToWorld of the unit axes gives the linear part; of the origin the translation.
        o = np.array(g.transform.indexToWorld((0, 0, 0)), dtype=np.float64)
        for a in range(3):
            e = [0, 0, 0]
            e[a] = 1
            xform[:3, a] = np.array(g.transform.indexToWorld(tuple(e)), dtype=np.float64) - o
        xform[:3, 3] = o
    except Exception:
        pass
    if g.activeVoxelCount() == 0:
        return np.zeros((0, 0, 0), dtype=np.float32), np.zeros(3, dtype=np.int64), meta, xform
    lo, hi = g.evalActiveVoxelBoundingBox()
    lo = np.array(lo, dtype=np.int64)
    hi = np.array(hi, dtype=np.int64)
    shape = tuple(int(v) for v in hi - lo + 1)
    arr = np.zeros(shape, dtype=np.float32)
    g.copyToArray(arr, ijk=tuple(int(v) for v in lo))
    return arr, lo, meta, xform
