"""Mantaflow smoke-domain caches, read exactly as Blender renders them.

The bpy layer collects a :class:`DomainSpec` (plain data, JSON-able); everything
else happens here.  Placement follows Blender's fluid modifier:

* The domain's cell grid spans the object-space box ``[p0, p1]`` (the domain
  mesh's bounds when baked) with ``base_res`` cells, so one cell is
  ``(p1 - p0) / base_res`` in object space.
* A non-adaptive domain renders the original mesh, whose (automatic) texture
  space is ``[p0, p1]``: the ``res`` stored cells fill that box.
* An adaptive domain replaces the mesh every frame by the box
  ``p0 + cell * res_min`` .. ``p0 + cell * res_max`` (read from
  ``config/config_####.uni``, not from the VDB), shifted by the object's
  motion since the bake (``obj_shift_f``, in object space).
* With noise on, Blender renders the high-resolution ``density_noise`` grid of
  ``noise/fluid_noise_####.vdb``, ``res * noise_scale`` cells over the same box.
* Cell (i, j, k)'s centre is at ``box_min + (i + 1/2) * box_size / res`` in
  object space; the object's world matrix (rotation, non-uniform scale,
  parenting) takes it to the world.
"""
from __future__ import annotations

import gzip
import numbers
import os
import re
import struct
from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import CacheError, VolumeError
from .vdb import read_grid_dense
from .volume import Volume


def _finite_array(value, shape):
    """``value`` as a finite float64 array of ``shape``, or None."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    return a if a.shape == shape and np.all(np.isfinite(a)) else None


@dataclass
class MantaConfig:
    """The fields of ``config/config_####.uni`` (gzip, little-endian)."""

    active_fields: int
    res: tuple
    dx: float
    dt: float
    p0: tuple
    p1: tuple
    dp0: tuple
    shift: tuple
    obj_shift_f: tuple
    obmat: np.ndarray  # 4x4, the domain's world matrix when this frame was baked
    base_res: tuple
    res_min: tuple
    res_max: tuple
    active_color: tuple
    time_total: float
    cache_id: str

    _FMT = "<i3iff3f3f3f3i3f16f3i3i3i3ff4s"

    @classmethod
    def read(cls, path):
        path = os.fspath(path)
        try:
            with gzip.open(path, "rb") as f:
                raw = f.read()
        except (OSError, EOFError) as exc:
            raise CacheError(f"Mantaflow config {path!r} is unreadable ({exc}); re-bake the simulation.") from None
        size = struct.calcsize(cls._FMT)
        if len(raw) < size:
            raise CacheError(f"Mantaflow config {path!r} is truncated ({len(raw)} of {size} bytes); re-bake the simulation.")
        v = struct.unpack(cls._FMT, raw[:size])
        it = iter(v)

        def take(n):
            return tuple(next(it) for _ in range(n))

        active = take(1)[0]
        res = take(3)
        dx, dt = take(2)
        p0, p1, dp0 = take(3), take(3), take(3)
        shift = take(3)
        obj_shift = take(3)
        obmat = np.array(take(16), dtype=np.float64).reshape(4, 4).T  # stored column-major
        base_res, res_min, res_max = take(3), take(3), take(3)
        color = take(3)
        time_total = take(1)[0]
        cache_id = take(1)[0].decode("ascii", "replace")
        return cls(active, res, dx, dt, p0, p1, dp0, shift, obj_shift, obmat, base_res, res_min, res_max,
                   color, time_total, cache_id)


@dataclass
class DomainSpec:
    """What the bpy side reads off a smoke domain object; plain data.

    ``cache_directory`` may be relative to ``blend_dir`` (Blender's ``//``).
    ``mesh_bounds`` is the object-space bounding box of the domain's own
    (un-evaluated) mesh: the box a non-adaptive domain renders into.
    """

    name: str = "Smoke Domain"
    domain_type: str = "GAS"
    cache_directory: str = ""
    blend_dir: str = ""
    cache_data_format: str = "OPENVDB"
    use_noise: bool = False
    noise_scale: int = 2
    use_adaptive_domain: bool = False
    matrix_world: list = field(default_factory=lambda: np.eye(4).tolist())
    mesh_bounds: list | None = None  # [[minx, miny, minz], [maxx, maxy, maxz]]
    cache_frame_start: int = 1
    cache_frame_end: int = 250

    def __post_init__(self):
        for name in ("name", "domain_type", "cache_directory", "blend_dir", "cache_data_format"):
            v = getattr(self, name)
            if not isinstance(v, str):
                raise VolumeError(f"The domain setting {name} is {v!r} (a {type(v).__name__}); give a string"
                                  f"{' (a folder path, or //folder beside the .blend)' if name == 'cache_directory' else ''}.")
        for name in ("use_noise", "use_adaptive_domain"):
            v = getattr(self, name)
            if not isinstance(v, (bool, np.bool_)):
                raise VolumeError(f"The domain setting {name} is {v!r}; give True or False.")
        for name in ("noise_scale", "cache_frame_start", "cache_frame_end"):
            v = getattr(self, name)
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Integral):
                raise VolumeError(f"The domain setting {name} is {v!r}; give a whole number.")
        if self.noise_scale < 1:
            raise VolumeError(f"The domain setting noise_scale is {self.noise_scale}; give 1 or more.")
        if _finite_array(self.matrix_world, (4, 4)) is None:
            raise VolumeError(f"The domain setting matrix_world is {self.matrix_world!r:.80}; give the object's "
                              "finite 4x4 world matrix.")
        if self.mesh_bounds is not None:
            if _finite_array(self.mesh_bounds, (2, 3)) is None:
                raise VolumeError(f"The domain setting mesh_bounds is {self.mesh_bounds!r:.80}; give None or "
                                  "[[minx, miny, minz], [maxx, maxy, maxz]].")

    def to_dict(self):
        d = asdict(self)
        d["matrix_world"] = np.asarray(self.matrix_world, dtype=float).tolist()
        return d

    @classmethod
    def from_dict(cls, d):
        known = set(cls.__dataclass_fields__)
        if not isinstance(d, dict):
            raise VolumeError(f"The domain settings are a {type(d).__name__}; give a dict (DomainSpec.to_dict).")
        unknown = set(d) - known
        if unknown:
            raise VolumeError(f"Unknown domain settings {sorted(unknown)}; expected some of {sorted(known)}.")
        return cls(**d)

    def resolved_cache_dir(self):
        path = self.cache_directory
        if path.startswith("//"):
            path = os.path.join(self.blend_dir or ".", path[2:])
        return os.path.normpath(os.path.abspath(path))


_FRAME_RE = re.compile(r"_(\d{4,})\.[^.]+$")


def cached_frames(directory, prefix, ext):
    if not os.path.isdir(directory):
        return []
    frames = []
    for name in os.listdir(directory):
        if name.startswith(prefix) and name.endswith(ext):
            m = _FRAME_RE.search(name)
            if m:
                frames.append(int(m.group(1)))
    return sorted(frames)


def frames_text(frames):
    """Frames as runs for people: [1, 2, 3, 7] -> '1-3, 7'; [] -> 'none'."""
    if not frames:
        return "none"
    runs = []
    start = prev = frames[0]
    for f in frames[1:] + [None]:
        if f is not None and f == prev + 1:
            prev = f
            continue
        runs.append(f"{start}" if start == prev else f"{start}-{prev}")
        if f is not None:
            start = prev = f
    return ", ".join(runs)


def check_cache_directory(spec: DomainSpec):
    """The domain's cache directory (absolute), or CacheError when it does not exist."""
    root = spec.resolved_cache_dir()
    if not os.path.isdir(root):
        raise CacheError(f"The cache directory {root!r} of {spec.name!r} does not exist; bake the simulation or point the domain's cache directory at an existing bake.")
    return root


def domain_files(spec: DomainSpec, frame: int):
    """Paths of the cache files Blender reads for ``frame``, checked to exist."""
    if not isinstance(spec, DomainSpec):
        raise VolumeError(f"The domain is a {type(spec).__name__}; give a DomainSpec (DomainSpec.from_dict).")
    if isinstance(frame, (bool, np.bool_)) or not isinstance(frame, numbers.Integral):
        raise VolumeError(f"The frame is {frame!r} (a {type(frame).__name__}); give a whole number, e.g. 40.")
    frame = int(frame)
    if spec.domain_type != "GAS":
        raise CacheError(f"Object {spec.name!r} is a {spec.domain_type.lower()} domain, not a gas (smoke) domain; pick a smoke domain.")
    if spec.cache_data_format != "OPENVDB":
        raise CacheError(
            f"The cache of {spec.name!r} is in {spec.cache_data_format} format; set the domain's Cache > Format Volumes "
            f"to OpenVDB and bake again.")
    root = check_cache_directory(spec)
    sub, prefix, grid = ("noise", "fluid_noise_", "density_noise") if spec.use_noise else ("data", "fluid_data_", "density")
    vdb_dir = os.path.join(root, sub)
    frames = cached_frames(vdb_dir, prefix, ".vdb")
    if not frames:
        other = cached_frames(vdb_dir, prefix, ".uni")
        if other:
            raise CacheError(
                f"The cache of {spec.name!r} holds UNI files, not OpenVDB; set Cache > Format Volumes to OpenVDB and bake again.")
        what = "noise" if spec.use_noise else "data"
        raise CacheError(f"The cache directory {root!r} has no baked {what} frames; bake the simulation first.")
    vdb_path = os.path.join(vdb_dir, f"{prefix}{frame:04d}.vdb")
    if not os.path.exists(vdb_path):
        raise CacheError(f"Frame {frame} is not in the cache of {spec.name!r} (cached frames: {frames_text(frames)}); bake it or pick a cached frame.")
    cfg_path = os.path.join(root, "config", f"config_{frame:04d}.uni")
    if not os.path.exists(cfg_path):
        raise CacheError(f"The cache of {spec.name!r} lacks config/config_{frame:04d}.uni for frame {frame}; bake the simulation again.")
    return vdb_path, cfg_path, grid


def domain_box(spec: DomainSpec, cfg: MantaConfig):
    """Object-space box (min, max) that the cached cells fill, as Blender renders it."""
    p0 = np.array(cfg.p0, dtype=np.float64)
    p1 = np.array(cfg.p1, dtype=np.float64)
    if not spec.use_adaptive_domain:
        if spec.mesh_bounds is not None:
            b = np.asarray(spec.mesh_bounds, dtype=np.float64)
            return b[0], b[1]
        return p0, p1
    cell = (p1 - p0) / np.array(cfg.base_res, dtype=np.float64)
    lo = p0 + cell * np.array(cfg.res_min, dtype=np.float64)
    hi = p0 + cell * np.array(cfg.res_max, dtype=np.float64)
    # Shift between where the domain was baked (obmat) and where it is now, in object space.
    M = np.asarray(spec.matrix_world, dtype=np.float64)
    shift_world = cfg.obmat[:3, 3] - M[:3, 3]
    shift_local = np.linalg.inv(M)[:3, :3] @ shift_world
    return lo + shift_local, hi + shift_local


def load_domain_volume(spec: DomainSpec, frame: int, crop=True):
    """The density Blender renders for ``frame`` of the domain, as a :class:`Volume`."""
    vdb_path, cfg_path, grid = domain_files(spec, frame)
    cfg = MantaConfig.read(cfg_path)
    res = np.array(cfg.res, dtype=np.int64)
    if spec.use_noise:
        res = res * int(spec.noise_scale)
    arr, ijk_lo, meta, _ = read_grid_dense(vdb_path, grid)
    if arr.size:
        hi = ijk_lo + np.array(arr.shape) - 1
        if np.any(ijk_lo < 0) or np.any(hi >= res):
            raise CacheError(
                f"Grid {grid!r} of frame {frame} reaches voxels {ijk_lo.tolist()}..{hi.tolist()} outside the cached "
                f"resolution {res.tolist()}; the config and VDB files do not match, bake again.")
    lo, hi_box = domain_box(spec, cfg)
    cell = (hi_box - lo) / res
    # Cell (i, j, k)'s centre: lo + (i + 1/2) * cell, then the object's world matrix.
    obj = np.eye(4)
    obj[:3, :3] = np.diag(cell)
    obj[:3, 3] = lo + (ijk_lo + 0.5) * cell
    M = np.asarray(spec.matrix_world, dtype=np.float64)
    vol = Volume(arr, M @ obj, {
        "source": vdb_path, "grid": grid, "frame": int(frame), "domain": spec.name,
        "resolution": res.tolist(), "vdb_offset": ijk_lo.tolist(),
        "box_object": [lo.tolist(), hi_box.tolist()],
        "adaptive": bool(spec.use_adaptive_domain), "noise": bool(spec.use_noise),
    })
    if arr.size and not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise VolumeError(f"Frame {frame} of {spec.name!r} has {bad} NaN or infinite voxels in {grid!r}; re-bake the simulation.")
    return vol.cropped() if crop else vol


def domain_spec_from_cache(directory, frame=None):
    """A DomainSpec for a bare cache folder (no .blend): the domain as it was baked, read off the
    folder and its config (the bake's world matrix, noise when ``noise/`` has frames, adaptive
    when the cached resolution differs from the base).  The domain's own mesh is not in the
    cache: the box is the config's p0..p1, which is Blender's default for a cube domain."""
    root = os.path.normpath(os.path.abspath(os.fspath(directory)))
    if not os.path.isdir(root):
        raise CacheError(f"The cache folder {root!r} does not exist; give a baked domain's cache directory "
                         "(the folder holding config/ and data/).")
    data = cached_frames(os.path.join(root, "data"), "fluid_data_", ".vdb")
    noise = cached_frames(os.path.join(root, "noise"), "fluid_noise_", ".vdb")
    configs = cached_frames(os.path.join(root, "config"), "config_", ".uni")
    if not (data or noise) or not configs:
        raise CacheError(f"{root!r} is not a baked Mantaflow cache (no data/*.vdb or config/*.uni); give the "
                         "domain's cache directory, or the .blend.")
    pick = frame if frame is not None and frame in configs else configs[0]
    cfg = MantaConfig.read(os.path.join(root, "config", f"config_{pick:04d}.uni"))
    noise_scale = 2
    if noise:   # the noise factor: the noise grid's resolution over the cached one
        from .vdb import openvdb_module

        path = os.path.join(root, "noise", f"fluid_noise_{(pick if pick in noise else noise[0]):04d}.vdb")
        try:
            metas = {m.name: dict(m.metadata) for m in openvdb_module().readAllGridMetadata(path)}
            hi = metas["density_noise"]["file_base_resolution"]
            noise_scale = max(1, int(round(hi[0] / max(cfg.res[0], 1))))
        except Exception as exc:
            raise CacheError(f"The noise grid {path!r} is unreadable ({exc}); re-bake the simulation.") from None
    adaptive = tuple(cfg.res) != tuple(cfg.base_res)
    return DomainSpec(name=os.path.basename(os.path.dirname(root)) or "Smoke Domain", cache_directory=root,
                      use_noise=bool(noise), noise_scale=noise_scale, use_adaptive_domain=adaptive,
                      matrix_world=np.asarray(cfg.obmat, dtype=float).tolist())
