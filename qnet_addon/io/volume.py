"""The Volume: a float32 density array and its exact index->world matrix."""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from ..errors import OutputError, VolumeError
from ..integrators.fields import field_pad
from .outputs import plain_permissions, temp_beside

NPZ_KEYS = ("density", "index_to_world")


def atomic_write(path, write):
    """Call ``write(file_object)`` on a temp file beside ``path`` and rename it
    into place, so a failure never leaves a half-written file."""
    if not isinstance(path, (str, os.PathLike)) or not os.fspath(path):
        raise OutputError(f"The output path is {path!r}; give a file name.")
    path = os.fspath(path)
    if os.path.isdir(path):
        raise OutputError(f"{path!r} is a directory; give a file name to write.")
    try:
        fd, tmp = temp_beside(path)
    except OSError as exc:
        raise OutputError(f"{path!r} cannot be written ({exc.strerror or type(exc).__name__}); give a path in a "
                          "folder you can write to.") from None
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        plain_permissions(tmp)
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise OutputError(f"Writing {path!r} failed ({exc.strerror or type(exc).__name__}); the file was not "
                              "changed.") from None
        raise


@dataclass
class Volume:
    """A density grid.

    ``density[i, j, k]`` is the value of voxel (i, j, k), whose centre sits at
    index coordinates (i, j, k); ``index_to_world`` maps homogeneous index
    coordinates to Blender world coordinates.  Outside the array the density is
    0 (the VDB background).
    """

    density: np.ndarray
    index_to_world: np.ndarray
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        d = np.asarray(self.density)
        if d.ndim != 3:
            raise VolumeError(f"A volume's density must be a 3-D array, got shape {d.shape}; pass an (nx, ny, nz) array.")
        if np.iscomplexobj(d):
            raise VolumeError(f"A volume's density is complex ({d.dtype}); give real densities (e.g. the "
                              "array's .real or abs()), not a complex array.")
        if not (np.issubdtype(d.dtype, np.floating) or np.issubdtype(d.dtype, np.integer) or d.dtype == bool):
            raise VolumeError(f"A volume's density has dtype {d.dtype}; give an array of numbers (float32).")
        if not np.issubdtype(d.dtype, np.floating):
            d = d.astype(np.float32)
        self.density = np.ascontiguousarray(d)
        m = np.asarray(self.index_to_world, dtype=np.float64)
        if m.shape != (4, 4):
            raise VolumeError(f"index_to_world must be a 4x4 matrix, got shape {m.shape}.")
        if not np.all(np.isfinite(m)) or not np.allclose(m[3], [0, 0, 0, 1]):
            raise VolumeError("index_to_world must be a finite affine 4x4 matrix with last row (0, 0, 0, 1).")
        if abs(np.linalg.det(m[:3, :3])) < 1e-300:
            raise VolumeError("index_to_world is singular (a zero scale?); give every axis a non-zero voxel size.")
        self.index_to_world = m

    # ------------------------------------------------------------------ info
    @property
    def shape(self):
        return self.density.shape

    @property
    def world_to_index(self):
        return np.linalg.inv(self.index_to_world)

    @property
    def voxel_size(self):
        """World length of one voxel step along each index axis."""
        return np.linalg.norm(self.index_to_world[:3, :3], axis=0)

    def bounds_index(self, interpolation="nearest"):
        """Index-space box outside which the field ``interpolation`` is exactly zero
        (its pad comes from :mod:`..integrators.fields`)."""
        pad = field_pad(interpolation)
        n = np.array(self.density.shape, dtype=np.float64)
        return np.full(3, -pad), n - 1 + pad

    def world_corners(self, interpolation="nearest"):
        lo, hi = self.bounds_index(interpolation)
        c = np.array([[x, y, z, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        return (c @ self.index_to_world.T)[:, :3]

    def check_finite(self):
        """Raise a clear error for NaN/inf voxels (the documented policy)."""
        d = self.density
        if not np.all(np.isfinite(d)):
            bad = int(np.count_nonzero(~np.isfinite(d)))
            raise VolumeError(f"The density grid has {bad} NaN or infinite voxels; re-bake the simulation or clean the grid (e.g. numpy.nan_to_num) before rendering.")

    # ------------------------------------------------------------- cropping
    def cropped(self, threshold=0.0):
        """The same field on the tight bounds of the voxels with |value| > threshold.

        Exact for both the nearest and the trilinear interpretation when
        ``threshold`` is 0: dropped voxels are zero, like the background.
        """
        d = self.density
        mask = np.abs(d) > threshold
        if not mask.any():
            return Volume(d[:0, :0, :0].copy(), self.index_to_world, dict(self.meta))
        lo = []
        hi = []
        for axis in range(3):
            other = tuple(a for a in range(3) if a != axis)
            nz = np.flatnonzero(mask.any(axis=other))
            lo.append(int(nz[0]))
            hi.append(int(nz[-1]) + 1)
        sub = d[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        shift = np.eye(4)
        shift[:3, 3] = lo
        meta = dict(self.meta)
        meta["crop_offset"] = [int(v) + int(o) for v, o in zip(lo, meta.get("crop_offset", [0, 0, 0]))]
        return Volume(np.ascontiguousarray(sub), self.index_to_world @ shift, meta)

    # ------------------------------------------------------------------ I/O
    def write_to(self, f):
        """Write the ``.npz`` (keys ``density`` and ``index_to_world``) to the binary file ``f``."""
        np.savez_compressed(f, density=self.density, index_to_world=self.index_to_world)

    def save(self, path):
        """Write ``.npz`` with keys ``density`` and ``index_to_world`` (atomic)."""
        atomic_write(path, self.write_to)

    @classmethod
    def load(cls, path):
        path = os.fspath(path)
        if not os.path.exists(path):
            raise VolumeError(f"Volume file {path!r} does not exist; export one with `python -m qnet_addon export-volume`.")
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in NPZ_KEYS if k not in z.files]
                if missing:
                    raise VolumeError(f"{path!r} is not a volume file (missing {', '.join(missing)}); export one with `python -m qnet_addon export-volume`.")
                return cls(z["density"], z["index_to_world"], {"source": path})
        except VolumeError:
            raise
        except Exception as exc:  # zipfile.BadZipFile, ValueError, OSError ...
            raise VolumeError(f"{path!r} could not be read as a volume .npz ({exc}); re-export it.") from None

    @classmethod
    def from_vdb(cls, path, grid="density"):
        """A bare ``.vdb`` file's ``grid``, placed by the grid's own transform, cropped.

        (Mantaflow caches carry a scale-only transform; use
        :func:`qnet_addon.io.mantaflow.load_domain_volume` for those so the voxels sit
        where Blender renders them.)
        """
        from .vdb import read_grid_dense

        arr, lo, _, xform = read_grid_dense(path, grid)
        shift = np.eye(4)
        shift[:3, 3] = lo
        return cls(arr, xform @ shift, {"source": os.fspath(path), "grid": grid}).cropped()
