"""An independent brute-force optical-depth integrator, used only by the tests.

It shares no code with :mod:`qnet_addon.integrators.dda` and uses a different algorithm:
instead of walking cell to cell, each ray collects *every* parameter value at
which it crosses a cell plane, sorts them, and integrates piece by piece.  All
arithmetic is done in ``numpy.longdouble`` (80-bit extended precision on
x86-64), so rounding in the reference is far below the tolerances the tests
use for the float64 DDA.

Fields (the library's conventions):

* index coordinates put voxel (i, j, k)'s centre at (i, j, k); outside the
  stored array the density is 0;
* ``nearest``: piecewise constant, voxel i covers [i - 1/2, i + 1/2) per axis.
  The pieces between consecutive crossings of the planes ``x = i +- 1/2``
  (etc.) are constant, so ``sum(density(midpoint) * length)`` is exact.  The
  voxel holding a midpoint is ``floor(p + 1/2)``; when rounding puts a
  midpoint exactly on a plane although the ray moves across it (tiny
  direction components such as 1e-30) the voxel on the side the ray moves to
  is taken, the limit the true midpoint has.  A ray lying *in* a plane
  (direction component exactly 0) gets the half-open convention: the voxel
  above.
* ``trilinear``: the trilinear interpolation between voxel centres, with the
  missing corners beyond the array taken as 0 (nonzero only on (-1, n)).
  Between consecutive integer planes the field along a ray is a cubic in t,
  integrated here with 6-point Gauss-Legendre (exact for degree 11).

The integration range is ``t >= 0`` intersected with ``[t_min, t_max]`` and,
only to make it finite, with a box two voxels larger than the support on every
side: the zero field outside the array comes from the field lookup itself, not
from the box.  tau is in world units: the index-space integral times
``|direction_world|``.
"""
from __future__ import annotations

import numpy as np

LD = np.longdouble

_GL_X, _GL_W = np.polynomial.legendre.leggauss(6)
# Nodes/weights on [0, 1] in extended precision (leggauss is float64-accurate,
# ample for exactness on cubics to ~1e-16 relative).
GL_NODES = (LD(0.5) * (np.asarray(_GL_X, dtype=LD) + LD(1)))
GL_WEIGHTS = LD(0.5) * np.asarray(_GL_W, dtype=LD)


def _grid_ld(volume):
    return np.asarray(volume.density).astype(LD)


def to_index_space(volume, origins, directions):
    """World rays -> index-space rays (extended precision) and |d_world|."""
    m = np.asarray(volume.index_to_world, dtype=np.float64)
    w2i = np.linalg.inv(m).astype(LD)
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3).astype(LD)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3).astype(LD)
    o_i = o @ w2i[:3, :3].T + w2i[:3, 3]
    d_i = d @ w2i[:3, :3].T
    dlen = np.sqrt(np.sum(d * d, axis=1))
    return o_i, d_i, dlen


def _t_range(o, d, lo, hi, t0, t1):
    """Parameter range of one ray inside the box [lo, hi] (per axis), clipped to [t0, t1]."""
    for a in range(3):
        if d[a] == 0:
            if o[a] < lo[a] or o[a] > hi[a]:
                return LD(1), LD(0)
            continue
        ta = (lo[a] - o[a]) / d[a]
        tb = (hi[a] - o[a]) / d[a]
        if ta > tb:
            ta, tb = tb, ta
        t0 = max(t0, ta)
        t1 = min(t1, tb)
    return t0, t1


def _plane_crossings(o, d, t0, t1, offset):
    """All t in (t0, t1) where the ray crosses a plane x_a = m + offset (m integer)."""
    ts = [np.array([t0, t1], dtype=LD)]
    for a in range(3):
        if d[a] == 0:
            continue
        x0 = o[a] + t0 * d[a]
        x1 = o[a] + t1 * d[a]
        lo, hi = (x0, x1) if x0 <= x1 else (x1, x0)
        m = np.arange(np.floor(lo - offset), np.ceil(hi - offset) + 1, dtype=np.float64).astype(LD)
        planes = m + LD(offset)
        t = (planes - o[a]) / d[a]
        ts.append(t[(t > t0) & (t < t1)])
    t = np.unique(np.concatenate(ts))
    return t


def nearest_index(p, d):
    """Voxel index of points ``p`` (k, 3) of a ray moving along ``d`` (3,)."""
    q = p + LD(0.5)
    idx = np.floor(q)
    on_plane = (q == idx)
    # moving downwards across a plane: the true point is just below it
    idx = np.where(on_plane & (d < 0), idx - 1, idx)
    return idx.astype(np.int64)


def nearest_density(grid, idx):
    n = np.array(grid.shape)
    inside = np.all((idx >= 0) & (idx < n), axis=1)
    out = np.zeros(idx.shape[0], dtype=LD)
    ii = idx[inside]
    out[inside] = grid[ii[:, 0], ii[:, 1], ii[:, 2]]
    return out


def trilinear_field(grid, p):
    """The trilinear field at index-space points ``p`` (k, 3), corners beyond the array = 0."""
    p = np.asarray(p, dtype=LD)
    n = np.array(grid.shape)
    base = np.floor(p)
    f = p - base
    base = base.astype(np.int64)
    out = np.zeros(p.shape[0], dtype=LD)
    for cx in (0, 1):
        wx = f[:, 0] if cx else 1 - f[:, 0]
        for cy in (0, 1):
            wy = f[:, 1] if cy else 1 - f[:, 1]
            for cz in (0, 1):
                wz = f[:, 2] if cz else 1 - f[:, 2]
                c = base + np.array([cx, cy, cz])
                inside = np.all((c >= 0) & (c < n), axis=1)
                v = np.zeros(p.shape[0], dtype=LD)
                ci = c[inside]
                v[inside] = grid[ci[:, 0], ci[:, 1], ci[:, 2]]
                out += wx * wy * wz * v
    return out


def _one_ray(grid, o, d, t0, t1, interpolation):
    n = np.array(grid.shape, dtype=np.float64)
    if interpolation == "nearest":
        lo, hi, offset = np.full(3, -2.5), n + 1.5, 0.5
    else:
        lo, hi, offset = np.full(3, -3.0), n + 2.0, 0.0
    t0, t1 = _t_range(o, d, lo.astype(LD), hi.astype(LD), t0, t1)
    if not t1 > t0:
        return LD(0)
    t = _plane_crossings(o, d, t0, t1, offset)
    a, b = t[:-1], t[1:]
    seg = b - a
    keep = seg > 0
    a, b, seg = a[keep], b[keep], seg[keep]
    if a.size == 0:
        return LD(0)
    if interpolation == "nearest":
        mid = LD(0.5) * (a + b)
        p = o[None, :] + mid[:, None] * d[None, :]
        return np.sum(nearest_density(grid, nearest_index(p, d)) * seg)
    total = LD(0)
    for x, w in zip(GL_NODES, GL_WEIGHTS):
        tg = a + x * seg
        p = o[None, :] + tg[:, None] * d[None, :]
        total += w * np.sum(trilinear_field(grid, p) * seg)
    return total


def reference_tau(volume, origins, directions, interpolation="nearest", density_multiplier=1.0,
                  t_min=None, t_max=None, dtype=np.float64):
    """Brute-force tau for each ray (same signature and meaning as ``dda.march``).

    Returns float64 (or extended precision with ``dtype=np.longdouble``),
    shaped like the ray batch.
    """
    if interpolation not in ("nearest", "trilinear"):
        raise ValueError(interpolation)
    o_arr = np.asarray(origins, dtype=np.float64)
    d_arr = np.asarray(directions, dtype=np.float64)
    o_arr, d_arr = np.broadcast_arrays(o_arr, d_arr)
    shape = o_arr.shape[:-1]
    grid = _grid_ld(volume)
    o_i, d_i, dlen = to_index_space(volume, o_arr, d_arr)
    nr = o_i.shape[0]
    tmin = np.zeros(nr) if t_min is None else np.broadcast_to(np.asarray(t_min, dtype=np.float64).reshape(-1), (nr,))
    tmax = np.full(nr, np.inf) if t_max is None else np.broadcast_to(np.asarray(t_max, dtype=np.float64).reshape(-1), (nr,))
    out = np.zeros(nr, dtype=LD)
    if grid.size:
        for r in range(nr):
            if dlen[r] == 0:
                continue
            t0 = max(LD(0), LD(tmin[r]))
            t1 = LD(tmax[r])
            if not t1 > t0:
                continue
            out[r] = _one_ray(grid, o_i[r], d_i[r], t0, t1, interpolation) * dlen[r]
    out = out * LD(density_multiplier)
    return out.astype(dtype).reshape(shape)


def box_chord(lo, hi, origins, directions, t_min=0.0, t_max=np.inf):
    """Length ``(t1 - t0) * |direction|`` of each ray's part inside the axis box [lo, hi].

    Slab intersection (extended precision) for analytic chord checks; ``t`` is
    limited to ``max(t_min, 0) <= t <= t_max``.
    """
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    out = np.zeros(o.shape[0])
    for r in range(o.shape[0]):
        t0, t1 = _t_range(o[r].astype(LD), d[r].astype(LD), np.asarray(lo, dtype=LD), np.asarray(hi, dtype=LD),
                          LD(max(t_min, 0.0)), LD(t_max))
        if t1 > t0:
            out[r] = float((t1 - t0) * np.sqrt(np.sum(d[r].astype(LD) ** 2)))
    return out
