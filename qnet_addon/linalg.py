"""Row-independent small linear algebra.

BLAS (gemv/gemm) may round a row differently depending on where it sits in a
batch and how many rows there are.  Renders split rays into chunks of any size
(static or dynamic schedules, one ray or a whole image), and every chunking
must give the same image bit for bit, so per-ray products go through these
elementwise forms whose rounding depends on the row alone.
"""
import numpy as np

from .errors import QNetError


def as_rays(origins, directions):
    """World rays as float64 ``(N, 3)`` origins and directions plus the broadcast
    ray shape ``(...)``; one sentence for a wrong last axis or a NaN/inf ray."""
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    if o.shape[-1:] != (3,) or d.shape[-1:] != (3,):
        raise QNetError(f"Ray origins and directions must have a last axis of length 3, got {o.shape} and {d.shape}.")
    o, d = np.broadcast_arrays(o, d)
    shape = o.shape[:-1]
    o = o.reshape(-1, 3)
    d = d.reshape(-1, 3)
    if not (np.all(np.isfinite(o)) and np.all(np.isfinite(d))):
        raise QNetError("Some ray origins or directions are NaN or infinite; pass finite rays.")
    return o, d, shape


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
