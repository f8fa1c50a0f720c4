"""The slab test: where rays ``x + t d`` cross axis-aligned planes, and which part of them lies in a box.

One formula for every integrator: the DDA (cells, half-open boxes), the fixed-step baselines, and the Q-Net
closed form (its union box and its bricks' face planes, in NumPy and in torch).  The functions take the array
module as ``xp`` (``numpy`` or ``torch``) and use only what both spell alike (arithmetic, comparisons,
``where``, ``minimum``, ``maximum``), so the torch twin runs this same code on its tensors.

Conventions (the same everywhere):

* a ray crosses the plane ``x = p`` at ``t = (p - x) * (1 / d)``;
* a direction component with ``|d| < parallel_below`` is parallel to the plane: it never crosses it, and its
  ``t`` is ``-inf`` when the ray is already past the plane (``x > p``; also ``x == p`` unless the plane is a
  *closed upper face*) and ``+inf`` when it is before it;
* a box's slab on one axis is ``[min(t_lo, t_hi), max(t_lo, t_hi)]``, intersected over the three axes; a ray
  misses where ``t1 <= t0`` (or a ``t`` is NaN).

``EXACT_ZERO`` as ``parallel_below`` means "parallel only when the component is exactly 0" (the DDA, whose
stepping is exact for any non-zero component); ``PARALLEL_BELOW`` keeps ``1 / d`` finite (the closed form).
"""
from __future__ import annotations

import numpy as np

#: ``|d| < EXACT_ZERO`` holds exactly for d == 0 (+0 or -0): the smallest positive float64 is 5e-324.
EXACT_ZERO = 5e-324
#: Components below this are treated as parallel by the closed form, per float type (``1 / d`` stays finite).
PARALLEL_BELOW = {"float64": 1e-300, "float32": 1e-37}

_INF = float("inf")


def parallel(d, parallel_below=EXACT_ZERO, xp=np):
    """``(zero, inv)`` of direction components ``d``: which are parallel, and ``1 / d`` (1 where parallel)."""
    zero = abs(d) < parallel_below
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return zero, 1.0 / xp.where(zero, 1.0, d)


def crossing(x, p, zero, inv, closed=False, xp=np):
    """``t`` at which rays at ``x`` with ``(zero, inv) = parallel(d)`` cross the plane ``p`` (a scalar: x and the
    result (N,)) or the planes ``p`` (P,) (x (N, 1), result (N, P)).  ``closed``: the plane, or the last of
    the planes, is a closed upper face (a parallel ray lying in it is inside)."""
    with np.errstate(invalid="ignore", over="ignore"):
        t = (p - x) * inv
    if bool(zero.any()):
        if getattr(p, "ndim", 0) == 0:
            before = (p >= x) if closed else (p > x)
        else:
            before = p > x
            if closed:
                before[..., -1] = p[-1] >= x[..., 0]
        t = xp.where(zero, xp.where(before, _INF, -_INF), t)
    return t


def narrow(t0, t1, ta, tb, xp=np):
    """``[t0, t1]`` narrowed to the slab between the crossings ``ta`` and ``tb`` (None: unbounded)."""
    near = xp.minimum(ta, tb)
    far = xp.maximum(ta, tb)
    return (near if t0 is None else xp.maximum(t0, near)), (far if t1 is None else xp.minimum(t1, far))


def clip_to_box(o, d, lo, hi, t0=None, t1=None, closed_hi=True, parallel_below=EXACT_ZERO, xp=np):
    """The part ``[t0, t1]`` of rays ``o + t d`` (N, 3) inside the box ``[lo, hi]`` (3,), axis by axis.

    ``t0``/``t1`` (N,) bound the range beforehand (None: unbounded; the caller clamps t >= 0 where it wants
    it).  ``closed_hi`` (bool or 3 bools): whether a parallel ray lying in an upper face is inside (the
    DDA's cells are half-open, ``False``; the proxy's outer faces are closed)."""
    closed = np.broadcast_to(np.asarray(closed_hi, dtype=bool), (3,))
    for a in range(3):
        x = o[:, a]
        zero, inv = parallel(d[:, a], parallel_below, xp)
        ta = crossing(x, lo[a], zero, inv, False, xp)
        tb = crossing(x, hi[a], zero, inv, bool(closed[a]), xp)
        t0, t1 = narrow(t0, t1, ta, tb, xp)
    return t0, t1
