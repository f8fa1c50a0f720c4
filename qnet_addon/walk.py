"""The step shared by every compiled grid walk (the voxel DDA and the Q-Net brick lattice).

Amanatides-Woo: of the next plane crossings ``tx``, ``ty``, ``tz`` along the three axes the
nearest comes first; ties go to the lower axis, so every walk breaks them the same way.
Only imported where numba is (the kernels' modules check that first).
"""
from .jit import cached_njit

_njit = cached_njit(__name__)


@_njit(inline="always")
def next_crossing(tx, ty, tz):
    """``(t, axis)`` of the nearest of the three next plane crossings."""
    if tx <= ty and tx <= tz:
        return tx, 0
    if ty <= tz:
        return ty, 1
    return tz, 2
