"""Exact optical depth through a voxel grid: the reference every proxy is measured against.

Two interpretations of the grid, both integrated exactly along each ray:

``nearest``
    Voxels are piecewise constant (the dissertation's reference, §3.3).  An
    Amanatides-Woo traversal visits every voxel the ray crosses and sums
    ``density * segment length``.

``trilinear``
    The trilinearly interpolated field (what Blender's renderer samples).  Cells
    of that field lie between voxel centres; inside a cell the field along a ray
    is a cubic polynomial in t, so two-point Gauss-Legendre quadrature per cell
    segment is exact.

Conventions shared by the whole library:

* index coordinates put voxel (i, j, k)'s centre at (i, j, k);
* outside the stored array the density is 0 (the VDB background);
* rays are world-space ``origin + t * direction`` (any direction length) and are
  integrated over ``t >= 0`` (optionally clipped further by ``t_min``/``t_max``);
* tau is in world units: ``tau = integral of density * |direction| dt``.

Policy for bad voxels: NaN or infinite voxels raise :class:`VolumeError`;
negative voxels are integrated as given (tau is linear in the density), so the
caller decides whether to clamp them.

Rays that miss the grid's bounds are removed by a vectorised slab test before
any traversal and cost nothing more.  The traversal runs in a compiled kernel
when numba is available (``backend="numba"``) and in a vectorised NumPy
lock-step loop otherwise (``backend="numpy"``); both implement the same
algorithm on the same per-ray setup and are tested against the same
brute-force integrals.
"""
from __future__ import annotations

import numpy as np

from .. import slab
from ..errors import QNetError, VolumeError
from ..linalg import as_rays as _as_rays, clip_range, density_multiplier_value, transform_points, transform_vectors
from .fields import DEFAULT_FIELD

INTERPOLATIONS = ("nearest", "trilinear")

# Two-point Gauss-Legendre nodes on [0, 1]: exact for cubics.
_G0 = 0.5 - 0.5 / np.sqrt(3.0)
_G1 = 0.5 + 0.5 / np.sqrt(3.0)

try:  # pragma: no cover - exercised through both backends in the tests
    import numba as _numba
except Exception:  # ImportError, or a numba that does not match this numpy
    _numba = None


def available_backends():
    return ("numba", "numpy") if _numba is not None else ("numpy",)


def default_backend():
    return available_backends()[0]


# --------------------------------------------------------------------------
# Per-ray setup (shared by both backends)
# --------------------------------------------------------------------------

def clip_to_box(o, d, lo, hi, t_min=None, t_max=None):
    """Slab test (:mod:`..slab`) of rays ``o + t d`` (index space) against the box [lo, hi] of cells.

    Returns ``(t0, t1)``, with ``t1 <= t0`` for rays that miss.  Exact for
    direction components of +-0 (the ray is inside the slab or misses it) and
    robust for tiny ones such as 1e-30.  ``t`` is clipped to ``t >= 0``.  The
    box is half-open [lo, hi) like the cells, so a ray lying in an upper face
    sees nothing.
    """
    n = o.shape[0]
    t0 = np.zeros(n) if t_min is None else np.maximum(np.broadcast_to(np.asarray(t_min, np.float64).reshape(-1), (n,)), 0.0)
    t1 = None if t_max is None else np.broadcast_to(np.asarray(t_max, np.float64).reshape(-1), (n,))
    t0, t1 = slab.clip_to_box(o, d, np.asarray(lo, np.float64), np.asarray(hi, np.float64), t0, t1,
                              closed_hi=False, parallel_below=slab.EXACT_ZERO)
    return t0, t1


def _start_cells(p0, d, cell_lo, cell_hi):
    """Cell index containing the first stretch of each ray.

    ``p0`` is the entry point in cell coordinates (cell c spans [c, c+1)).  On
    a cell face the cell ahead of the ray is chosen: floor for d >= 0 and
    ceil - 1 for d < 0.  Clamped into range so that rounding at the box faces
    can never index outside the array.
    """
    fl = np.floor(p0)
    cell = np.where(d < 0.0, np.ceil(p0) - 1.0, fl)
    cell = np.clip(cell, cell_lo, cell_hi)
    return cell.astype(np.int64)


# --------------------------------------------------------------------------
# NumPy lock-step kernels (the fallback when numba is missing)
# --------------------------------------------------------------------------

def _np_traverse(p0, d, length, cell, n, cell_min, segment_integral):
    """Lock-step Amanatides-Woo over all rays at once: one cell per ray per pass.

    ``segment_integral(rows_cell, p0, d, t, seg)`` returns each active ray's
    integral of the field over its current cell segment [t, t + seg].
    """
    with np.errstate(divide="ignore"):
        inv = np.where(d != 0.0, 1.0 / np.where(d != 0.0, d, 1.0), 0.0)
    step = np.sign(d).astype(np.int64)
    acc = np.zeros(p0.shape[0])
    steps = np.zeros(p0.shape[0], dtype=np.int64)
    idx = np.arange(p0.shape[0])
    t = np.zeros(p0.shape[0])
    cell = cell.copy()
    with np.errstate(invalid="ignore"):
        tnext = np.where(d != 0.0, (cell + (d > 0) - p0) * inv, np.inf)
    while idx.size:
        a = np.argmin(tnext, axis=1)
        rows = np.arange(idx.size)
        end = np.minimum(tnext[rows, a], length)
        seg = np.maximum(end - t, 0.0)
        acc[idx] += segment_integral(cell, p0, d, t, seg)
        steps[idx] += 1
        t = end
        cell[rows, a] += step[rows, a]
        ca = cell[rows, a]
        alive = (end < length) & (ca >= cell_min) & (ca < n[a])
        tnext[rows, a] = (cell[rows, a] + (d[rows, a] > 0) - p0[rows, a]) * inv[rows, a]
        if not alive.all():
            idx, p0, d, length, cell, inv, step, t, tnext = (
                x[alive] for x in (idx, p0, d, length, cell, inv, step, t, tnext))
    return acc, steps


def _np_nearest(grid, p0, d, length, cell):
    flat = grid.reshape(-1)
    strides = np.array([grid.shape[1] * grid.shape[2], grid.shape[2], 1])

    def segment(cell, p0, d, t, seg):
        return flat[cell @ strides] * seg

    return _np_traverse(p0, d, length, cell, np.array(grid.shape), 0, segment)


def _np_trilinear(grid, p0, d, length, cell):
    # Pad with one layer of zeros so that every cell corner in [-1, n] is stored.
    padded = np.pad(grid.astype(np.float64, copy=False), 1)
    flat = padded.reshape(-1)
    sx, sy = padded.shape[1] * padded.shape[2], padded.shape[2]
    strides = np.array([sx, sy, 1])
    corner_offsets = np.array([a * sx + b * sy + c for a in (0, 1) for b in (0, 1) for c in (0, 1)])

    def segment(cell, p0, d, t, seg):
        c = flat[((cell + 1) @ strides)[:, None] + corner_offsets]  # (m, 8) corners, x-major
        total = np.zeros(cell.shape[0])
        for g in (_G0, _G1):  # two-point Gauss-Legendre: exact for the cubic
            f = np.clip(p0 + (t + g * seg)[:, None] * d - cell, 0.0, 1.0)  # local coordinates
            fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
            c00 = c[:, 0] * (1 - fz) + c[:, 1] * fz
            c01 = c[:, 2] * (1 - fz) + c[:, 3] * fz
            c10 = c[:, 4] * (1 - fz) + c[:, 5] * fz
            c11 = c[:, 6] * (1 - fz) + c[:, 7] * fz
            total += (c00 * (1 - fy) + c01 * fy) * (1 - fx) + (c10 * (1 - fy) + c11 * fy) * fx
        return 0.5 * seg * total

    return _np_traverse(p0, d, length, cell, np.array(grid.shape), -1, segment)


# --------------------------------------------------------------------------
# numba kernels (same algorithm, one ray at a time, rays in parallel)
# --------------------------------------------------------------------------

if _numba is not None:
    from ..jit import cached_njit
    from ..walk import next_crossing

    njit = cached_njit(__name__)   # a cache per module name: the workers' is not Blender's
    prange = _numba.prange

    @njit(cache=True, inline="always")
    def _next_t(c, p, dd, inv):
        if dd > 0.0:
            return (c + 1.0 - p) * inv
        if dd < 0.0:
            return (c - p) * inv
        return np.inf

    @njit(cache=True, inline="always")
    def _slab(o, dd, lo, hi, t0, t1):
        """One axis of the slab test (same arithmetic as :func:`clip_to_box`)."""
        if dd == 0.0:
            if o < lo or o >= hi:
                return 1.0, 0.0
            return t0, t1
        inv = 1.0 / dd
        ta = (lo - o) * inv
        tb = (hi - o) * inv
        if ta > tb:
            ta, tb = tb, ta
        return max(t0, ta), min(t1, tb)

    @njit(cache=True, inline="always")
    def _start(p, dd, lo, hi):
        c = np.ceil(p) - 1.0 if dd < 0.0 else np.floor(p)
        return int(min(max(c, lo), hi))

    @njit(cache=True, inline="always")
    def _corner(grid, i, j, k):
        nx, ny, nz = grid.shape
        if i < 0 or j < 0 or k < 0 or i >= nx or j >= ny or k >= nz:
            return 0.0
        return grid[i, j, k]

    @njit(cache=True, inline="always")
    def _clip01(v):
        return 0.0 if v < 0.0 else (1.0 if v > 1.0 else v)

    @njit(cache=True, inline="always")
    def _advance(c, p, dd, inv, tlim, strict):
        """Step one axis of the DDA over every plane it crosses at t <= tlim (t < tlim when
        ``strict``), with the traversal's own crossing times; returns (cell, planes crossed)."""
        c0 = c
        if dd > 0.0:
            g = np.floor(p + tlim * dd) - 2.0          # a start at most a few planes short
            if g > c:
                c = int(g)
            while True:
                tc = (c + 1.0 - p) * inv
                if tc < tlim or (tc == tlim and not strict):
                    c += 1
                else:
                    break
            return c, c - c0
        if dd < 0.0:
            g = np.ceil(p + tlim * dd) + 1.0
            if g < c:
                c = int(g)
            while True:
                tc = (c - p) * inv
                if tc < tlim or (tc == tlim and not strict):
                    c -= 1
                else:
                    break
            return c, c0 - c
        return c, 0

    @njit(cache=True, inline="always")
    def _block_exit(c, p, dd, inv, cmin, n):
        """Time at which the ray leaves the occupancy block of cell c along one axis."""
        if dd > 0.0:
            plane = cmin + ((((c - cmin) >> _BLOCK_SHIFT) + 1) << _BLOCK_SHIFT)
            return (min(plane, n) - p) * inv
        if dd < 0.0:
            plane = cmin + (((c - cmin) >> _BLOCK_SHIFT) << _BLOCK_SHIFT)
            return (max(plane, cmin) - p) * inv
        return np.inf

    @njit(parallel=True, cache=True)
    def _nb_occupancy(grid, cmin, occ):
        """occ[block] = 1 where some voxel that a cell of the block reads is non-zero.

        Blocks hold 2^_BLOCK_SHIFT cells per axis, cells cmin, cmin+1, ...; a
        nearest cell c reads voxel c, a trilinear cell c (cmin = -1) the voxels
        c and c+1 on each axis (its 1-voxel support)."""
        nx, ny, nz = grid.shape
        bsz = 1 << _BLOCK_SHIFT
        halo = 1 if cmin < 0 else 0
        for bx in prange(occ.shape[0]):
            x0 = max(cmin + bx * bsz, 0)
            x1 = min(cmin + bx * bsz + bsz - 1 + halo, nx - 1)
            for by in range(occ.shape[1]):
                y0 = max(cmin + by * bsz, 0)
                y1 = min(cmin + by * bsz + bsz - 1 + halo, ny - 1)
                for bz in range(occ.shape[2]):
                    z0 = max(cmin + bz * bsz, 0)
                    z1 = min(cmin + bz * bsz + bsz - 1 + halo, nz - 1)
                    hit = 0
                    for i in range(x0, x1 + 1):
                        for j in range(y0, y1 + 1):
                            for k in range(z0, z1 + 1):
                                if grid[i, j, k] != 0.0:
                                    hit = 1
                                    break
                            if hit:
                                break
                        if hit:
                            break
                    occ[bx, by, bz] = hit

    @njit(parallel=True, cache=True, fastmath=False)
    def _nb_march(grid, o, d, tmin, tmax, trilinear, acc, steps, occ, skip):
        """Slab test, start cell and traversal of every ray, rays in parallel.

        ``o`` is in cell coordinates (cell c spans [c, c+1)); the nearest
        field's cells are 0..n-1, the trilinear field's -1..n-1.

        With ``skip``, whole empty blocks of ``occ`` (see :func:`_nb_occupancy`)
        are crossed in one step (HDDA-like): every axis jumps over the planes
        it crosses before the ray leaves the block, with the traversal's own
        crossing times, so the ray re-enters cell stepping at exactly the t,
        cell and step count that stepping through the empty cells would give;
        those cells add exact zeros, so tau is bit for bit the same.
        """
        nx, ny, nz = grid.shape
        cmin = -1 if trilinear else 0
        blo = -1.0 if trilinear else 0.0
        g0 = 0.5 - 0.5 / np.sqrt(3.0)
        g1 = 0.5 + 0.5 / np.sqrt(3.0)
        for r in prange(o.shape[0]):
            dx, dy, dz = d[r, 0], d[r, 1], d[r, 2]
            acc[r] = 0.0
            steps[r] = 0
            if dx == 0.0 and dy == 0.0 and dz == 0.0:
                continue
            t0 = max(tmin[r], 0.0)
            t1 = tmax[r]
            t0, t1 = _slab(o[r, 0], dx, blo, nx, t0, t1)
            t0, t1 = _slab(o[r, 1], dy, blo, ny, t0, t1)
            t0, t1 = _slab(o[r, 2], dz, blo, nz, t0, t1)
            if not (t1 > t0):
                continue
            # Entry point: t is measured from here on.
            px = o[r, 0] + t0 * dx
            py = o[r, 1] + t0 * dy
            pz = o[r, 2] + t0 * dz
            L = t1 - t0
            ix = _start(px, dx, cmin, nx - 1)
            iy = _start(py, dy, cmin, ny - 1)
            iz = _start(pz, dz, cmin, nz - 1)
            invx = 1.0 / dx if dx != 0.0 else 0.0
            invy = 1.0 / dy if dy != 0.0 else 0.0
            invz = 1.0 / dz if dz != 0.0 else 0.0
            sx = 1 if dx > 0.0 else -1
            sy = 1 if dy > 0.0 else -1
            sz = 1 if dz > 0.0 else -1
            tx = _next_t(ix, px, dx, invx)
            ty = _next_t(iy, py, dy, invy)
            tz = _next_t(iz, pz, dz, invz)
            t = 0.0
            s = 0.0
            n = 0
            while True:
                if skip and occ[(ix - cmin) >> _BLOCK_SHIFT, (iy - cmin) >> _BLOCK_SHIFT,
                                (iz - cmin) >> _BLOCK_SHIFT] == 0:
                    te = min(_block_exit(ix, px, dx, invx, cmin, nx),
                             min(_block_exit(iy, py, dy, invy, cmin, ny), _block_exit(iz, pz, dz, invz, cmin, nz)))
                    if te >= L:        # the ray ends in this empty block: count the cells to its end
                        ix, kx = _advance(ix, px, dx, invx, L, True)
                        iy, ky = _advance(iy, py, dy, invy, L, True)
                        iz, kz = _advance(iz, pz, dz, invz, L, True)
                        n += kx + ky + kz + 1
                        break
                    ix, kx = _advance(ix, px, dx, invx, te, False)
                    iy, ky = _advance(iy, py, dy, invy, te, False)
                    iz, kz = _advance(iz, pz, dz, invz, te, False)
                    n += kx + ky + kz
                    if (ix < cmin or ix >= nx or iy < cmin or iy >= ny or iz < cmin or iz >= nz):
                        break          # left the grid (the last plane crossed is its face)
                    t = te
                    tx = _next_t(ix, px, dx, invx)
                    ty = _next_t(iy, py, dy, invy)
                    tz = _next_t(iz, pz, dz, invz)
                    continue
                tn, axis = next_crossing(tx, ty, tz)
                end = tn if tn < L else L
                seg = end - t
                if seg > 0.0:
                    if not trilinear:
                        s += grid[ix, iy, iz] * seg
                    else:
                        c000 = _corner(grid, ix, iy, iz)
                        c001 = _corner(grid, ix, iy, iz + 1)
                        c010 = _corner(grid, ix, iy + 1, iz)
                        c011 = _corner(grid, ix, iy + 1, iz + 1)
                        c100 = _corner(grid, ix + 1, iy, iz)
                        c101 = _corner(grid, ix + 1, iy, iz + 1)
                        c110 = _corner(grid, ix + 1, iy + 1, iz)
                        c111 = _corner(grid, ix + 1, iy + 1, iz + 1)
                        tot = 0.0
                        for gi in range(2):
                            tg = t + (g0 if gi == 0 else g1) * seg
                            fx = _clip01(px + tg * dx - ix)
                            fy = _clip01(py + tg * dy - iy)
                            fz = _clip01(pz + tg * dz - iz)
                            a00 = c000 + (c001 - c000) * fz
                            a01 = c010 + (c011 - c010) * fz
                            a10 = c100 + (c101 - c100) * fz
                            a11 = c110 + (c111 - c110) * fz
                            b0 = a00 + (a01 - a00) * fy
                            b1 = a10 + (a11 - a10) * fy
                            tot += b0 + (b1 - b0) * fx
                        s += 0.5 * seg * tot
                n += 1
                t = end
                if end >= L:
                    break
                if axis == 0:
                    ix += sx
                    if ix < cmin or ix >= nx:
                        break
                    tx = _next_t(ix, px, dx, invx)
                elif axis == 1:
                    iy += sy
                    if iy < cmin or iy >= ny:
                        break
                    ty = _next_t(iy, py, dy, invy)
                else:
                    iz += sz
                    if iz < cmin or iz >= nz:
                        break
                    tz = _next_t(iz, pz, dz, invz)
            acc[r] = s
            steps[r] = n


def _lengths(v):
    """Euclidean row norms without over- or underflow for any finite magnitude."""
    m = np.max(np.abs(v), axis=1)
    safe = np.where(m > 0.0, m, 1.0)
    return m * np.sqrt(np.sum((v / safe[:, None]) ** 2, axis=1))


_BLOCK_SHIFT = 3                                   # occupancy blocks of 8^3 cells
_NO_OCCUPANCY = np.ones((1, 1, 1), dtype=np.uint8)  # passed when skipping is off
_OCCUPANCY_CACHE = {}                              # (id(grid), cmin) -> (weakref(grid), key, occupancy)


def occupancy(grid, interpolation, cache=False):
    """The coarse occupancy grid the numba DDA skips through: uint8 per block of
    2^_BLOCK_SHIFT cells per axis, 1 where some voxel that a cell of the block
    reads is non-zero (for trilinear cells, including their 1-voxel support).

    ``cache=True`` keeps the result for this array object (the caller promises
    not to change it in place), as render workers do with a shared grid."""
    import weakref
    grid = np.asarray(grid)
    cmin = -1 if interpolation == "trilinear" else 0
    key = (grid.__array_interface__["data"][0], grid.shape, grid.strides, grid.dtype.str, cmin)
    if cache:
        hit = _OCCUPANCY_CACHE.get((id(grid), cmin))
        if hit is not None and hit[0]() is grid and hit[1] == key:
            return hit[2]
    nb = tuple(((n - cmin) + (1 << _BLOCK_SHIFT) - 1) >> _BLOCK_SHIFT for n in grid.shape)
    occ = np.zeros(nb, dtype=np.uint8)
    _nb_occupancy(grid, cmin, occ)
    if cache:
        if len(_OCCUPANCY_CACHE) > 16:
            for k in [k for k, v in _OCCUPANCY_CACHE.items() if v[0]() is None]:
                del _OCCUPANCY_CACHE[k]
        _OCCUPANCY_CACHE[(id(grid), cmin)] = (weakref.ref(grid), key, occ)
    return occ


# --------------------------------------------------------------------------
# Public entry point
# --------------------------------------------------------------------------

def march(volume, origins, directions, interpolation=None, density_multiplier=1.0,
          t_min=None, t_max=None, backend=None, return_steps=False, check_finite=True, skip_empty=True):
    """Exact optical depth along each ray through ``volume``.

    Parameters
    ----------
    volume : Volume
    origins, directions : array_like (..., 3)
        World-space rays ``origin + t * direction``; any direction length.
    interpolation : "nearest" | "trilinear" | None
        None: the library's default field (:data:`.fields.DEFAULT_FIELD`, trilinear).
    density_multiplier : float
        tau is computed for ``grid value * density_multiplier``.
    t_min, t_max : array_like (...) or None
        Optional clip range of the ray parameter (e.g. camera clipping);
        the integral is always over ``t >= 0``.
    backend : "numba" | "numpy" | None
    return_steps : bool
        Also return the number of cells each ray crossed (for benchmarks; the
        same count with and without ``skip_empty``, up to rays that leave the
        grid exactly through an edge or corner).
    check_finite : bool
        Scan the grid for NaN/inf first (the documented policy).  Callers that
        march one grid many times (render workers) check once and pass False;
        that also promises the grid does not change, so its occupancy grid
        (see ``skip_empty``) is computed once and kept.
    skip_empty : bool
        numba backend: cross blocks of 8^3 cells whose field is zero in one
        step (empty-space skipping through a coarse occupancy grid, exact:
        tau is bit for bit the one without skipping).

    Returns
    -------
    tau : ndarray (...) float64, in world units.
    """
    if interpolation is None:
        interpolation = DEFAULT_FIELD
    if interpolation not in INTERPOLATIONS:
        raise QNetError(f"Unknown interpolation {interpolation!r}; use 'nearest' or 'trilinear'.")
    backend = backend or default_backend()
    if backend not in available_backends():
        raise QNetError(f"DDA backend {backend!r} is not available here; use one of {available_backends()}.")
    grid = np.asarray(volume.density)
    if grid.dtype not in (np.float32, np.float64):
        grid = grid.astype(np.float32)
    if check_finite and not np.all(np.isfinite(grid)):
        bad = int(np.count_nonzero(~np.isfinite(grid)))
        raise VolumeError(f"The density grid has {bad} NaN or infinite voxels; re-bake the simulation or clean the grid before rendering.")
    o_w, d_w, shape = _as_rays(origins, directions)
    density_multiplier = density_multiplier_value(density_multiplier)
    t_min = clip_range(t_min, shape, "t_min")
    t_max = clip_range(t_max, shape, "t_max")
    tau = np.zeros(o_w.shape[0])
    steps = np.zeros(o_w.shape[0], dtype=np.int64)
    if grid.size == 0 or o_w.shape[0] == 0:
        return (tau.reshape(shape), steps.reshape(shape)) if return_steps else tau.reshape(shape)

    w2i = np.linalg.inv(volume.index_to_world)
    o = transform_points(o_w, w2i)
    d = transform_vectors(d_w, w2i)
    n = np.array(grid.shape, dtype=np.float64)
    if interpolation == "nearest":
        # Cell c of the piecewise-constant field spans [c - 1/2, c + 1/2).
        shift = 0.5
        lo, hi = np.zeros(3), n
        cell_lo = 0
    else:
        # Cell c of the trilinear field spans [c, c + 1); the field is zero
        # beyond the ring of cells that touch the array, [-1, n].
        shift = 0.0
        lo, hi = np.full(3, -1.0), n
        cell_lo = -1
    o = o + shift
    scale = _lengths(d_w) * float(density_multiplier)
    if backend == "numba":
        n_rays = o.shape[0]
        # Writable copies: numba compiles a read-only array (np.broadcast_to's) as another type,
        # and every such variant costs the kernel a compile of its own (about 17 s each, cold).
        tmin = np.zeros(n_rays) if t_min is None else np.array(np.broadcast_to(np.asarray(t_min, np.float64).reshape(-1), (n_rays,)))
        tmax = np.full(n_rays, np.inf) if t_max is None else np.array(np.broadcast_to(np.asarray(t_max, np.float64).reshape(-1), (n_rays,)))
        acc = np.empty(n_rays)
        occ = occupancy(grid, interpolation, cache=not check_finite) if skip_empty else _NO_OCCUPANCY
        _nb_march(grid, np.ascontiguousarray(o), np.ascontiguousarray(d), tmin, tmax,
                  interpolation == "trilinear", acc, steps, occ, bool(skip_empty))
        tau = acc * scale
    else:
        t0, t1 = clip_to_box(o, d, lo, hi, t_min, t_max)
        # A zero direction is a zero-length ray: tau = 0.
        hit = np.flatnonzero((t1 > t0) & np.any(d != 0.0, axis=1))
        if hit.size:
            dh = d[hit]
            th = t0[hit]
            p0 = o[hit] + th[:, None] * dh  # entry point: t is measured from here on
            length = t1[hit] - th
            cell = _start_cells(p0, dh, cell_lo, n - 1)
            if interpolation == "nearest":
                acc, st = _np_nearest(grid, p0, dh, length, cell)
            else:
                acc, st = _np_trilinear(grid, p0, dh, length, cell)
            tau[hit] = acc * scale[hit]
            steps[hit] = st
    tau = tau.reshape(shape)
    return (tau, steps.reshape(shape)) if return_steps else tau
