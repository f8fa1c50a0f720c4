"""The slab test: where rays ``x + t d`` cross axis-aligned planes, and which part of them lies in a box.

One formula for every integrator: the DDA (cells, half-open boxes), the fixed-step baselines, and the Q-Net
closed form (its union box and its bricks' face planes, in NumPy and in torch).  The functions take the array
module as ``xp`` (``numpy`` or ``torch``) and use only what both spell alike (arithmetic, comparisons,
``where``, ``minimum``, ``maximum``, ``stack``), so the torch twin runs this same code on its tensors.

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


def crossings(x, d, planes, parallel_below=EXACT_ZERO, closed_last=False, xp=np):
    """``t`` at which rays cross planes of one axis: ``x``, ``d`` (N, 1), ``planes`` (P,) -> (N, P).

    ``closed_last``: the last plane is a closed upper face (a parallel ray lying in it is inside)."""
    zero = abs(d) < parallel_below
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t = (planes - x) * (1.0 / xp.where(zero, 1.0, d))
    if bool(zero.any()):
        before = planes > x
        if closed_last:
            before[..., -1] = planes[-1] >= x[..., 0]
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
    box = xp.stack([lo, hi], 1)                 # per axis: the lower and the upper face
    closed = np.broadcast_to(np.asarray(closed_hi, dtype=bool), (3,))
    for a in range(3):
        t = crossings(o[:, a:a + 1], d[:, a:a + 1], box[a], parallel_below, bool(closed[a]), xp)
        t0, t1 = narrow(t0, t1, t[:, 0], t[:, 1], xp)
    return t0, t1
