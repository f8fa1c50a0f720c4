"""Row-independent small linear algebra.

BLAS (gemv/gemm) may round a row differently depending on where it sits in a
batch and how many rows there are.  Renders split rays into chunks of any size
(static or dynamic schedules, one ray or a whole image), and every chunking
must give the same image bit for bit, so per-ray products go through these
elementwise forms whose rounding depends on the row alone.
"""
import math
import numbers

import numpy as np

from .errors import QNetError


def as_rays(origins, directions):
    """World rays as float64 ``(N, 3)`` origins and directions plus the broadcast
    ray shape ``(...)``; one sentence for a wrong last axis or a NaN/inf ray."""
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    if o.shape[-1:] != (3,) or d.shape[-1:] != (3,):
        raise QNetError(f"Ray origins and directions must have a last axis of length 3, got {o.shape} and {d.shape}.")
    try:
        o, d = np.broadcast_arrays(o, d)
    except ValueError:
        raise QNetError(f"Ray origins {o.shape} and directions {d.shape} do not match; give one direction per "
                        "origin (or one origin or direction for all rays).") from None
    shape = o.shape[:-1]
    o = o.reshape(-1, 3)
    d = d.reshape(-1, 3)
    if not (np.all(np.isfinite(o)) and np.all(np.isfinite(d))):
        raise QNetError("Some ray origins or directions are NaN or infinite; pass finite rays.")
    return o, d, shape


def density_multiplier_value(value) -> float:
    """``value`` as the float every integrator scales the density by; one sentence unless finite."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(float(value)):
        raise QNetError(f"The density multiplier is {value!r}; give a finite number.")
    return float(value)


def clip_range(t, shape, name):
    """``t`` (None, one value or one per ray) as a flat float64 array over the rays of ``shape``;
    one sentence for a shape that does not fit or a NaN (inf is allowed: no clip)."""
    if t is None:
        return None
    try:
        a = np.broadcast_to(np.asarray(t, dtype=np.float64), shape).reshape(-1)
    except (TypeError, ValueError):
        raise QNetError(f"{name} has shape {np.shape(t)}, which does not fit the rays' shape {shape}; "
                        "give one number or one per ray.") from None
    if np.isnan(a).any():
        raise QNetError(f"Some {name} values are NaN; give numbers (inf is allowed).")
    return a


def matmul3(a, b):
    """``a @ b`` for ``a`` (N, 3) and ``b`` (3, H), row-independent."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    out = a[:, 0:1] * b[0]
    out += a[:, 1:2] * b[1]
    out += a[:, 2:3] * b[2]
    return out


def transform_points(p, m):
    """Affine ``m`` (4, 4) applied to points ``p`` (N, 3), row-independent."""
    return matmul3(p, np.asarray(m, dtype=np.float64)[:3, :3].T) + np.asarray(m, dtype=np.float64)[:3, 3]


def transform_vectors(v, m):
    """The linear part of ``m`` (4, 4) applied to vectors ``v`` (N, 3), row-independent."""
    return matmul3(v, np.asarray(m, dtype=np.float64)[:3, :3].T)


def rowdot(g, w):
    """``g @ w`` for ``g`` (N, H) and ``w`` (H,), row-independent."""
    return (g * w).sum(axis=1)
