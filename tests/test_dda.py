"""dda.march against an independent brute-force integral (tests/reference.py).

Every hard case runs on every available backend and both interpretations of
the grid, with float64 grids, to 1e-9 relative / 1e-12 absolute.  Where the
case allows, the rays are also run through an exactly invertible (dyadic)
index->world matrix so that rays that lie *exactly* on voxel faces in index
space stay exactly on them.
"""
import json
import os
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from reference import box_chord, nearest_index, reference_tau, trilinear_field  # noqa: E402

from qnet_addon.integrators import dda  # noqa: E402
from qnet_addon.integrators.dda import march  # noqa: E402
from qnet_addon.errors import QNetError, VolumeError  # noqa: E402
from qnet_addon.io.volume import Volume  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
RTOL, ATOL = 1e-9, 1e-12

BACKENDS = dda.available_backends()
INTERPS = dda.INTERPOLATIONS

# index -> world matrices whose inverse is exact in binary floating point
IDENTITY = np.eye(4)
DYADIC = np.array([[0.5, 0, 0, 1.0],
                   [0, 0.25, 0, -2.0],
                   [0, 0, 2.0, 0.5],
                   [0, 0, 0, 1.0]])
MATRICES = {"identity": IDENTITY, "dyadic": DYADIC}

backend_p = pytest.mark.parametrize("backend", BACKENDS)
interp_p = pytest.mark.parametrize("interp", INTERPS)
matrix_p = pytest.mark.parametrize("mname", list(MATRICES))


def grid(shape=(6, 5, 7), seed=0, lo=0.5, hi=1.5):
    rng = np.random.default_rng(seed)
    return rng.uniform(lo, hi, shape)


def to_world(m, o_idx, d_idx):
    """Index-space rays -> world rays through matrix m (exact for dyadic m)."""
    o_idx = np.asarray(o_idx, dtype=np.float64)
    d_idx = np.asarray(d_idx, dtype=np.float64)
    return o_idx @ m[:3, :3].T + m[:3, 3], d_idx @ m[:3, :3].T


def check(vol, o, d, interp, backend, **kw):
    tau = march(vol, o, d, interp, backend=backend, **kw)
    ref = reference_tau(vol, o, d, interp, **kw)
    assert tau.shape == ref.shape
    np.testing.assert_allclose(tau, ref, rtol=RTOL, atol=ATOL)
    return tau, ref


def _cartesian(*axes):
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(axes))


# --------------------------------------------------------------------------
# the reference itself
# --------------------------------------------------------------------------

def test_reference_trilinear_field_matches_scipy_map_coordinates():
    from scipy.ndimage import map_coordinates
    g = grid((5, 4, 6), seed=3)
    rng = np.random.default_rng(1)
    p = rng.uniform(-2, 7, (2000, 3))
    padded = np.pad(g, 1)
    mine = trilinear_field(g.astype(np.longdouble), p).astype(np.float64)
    scipy_v = map_coordinates(padded, (p + 1).T, order=1, mode="constant", cval=0.0)
    np.testing.assert_allclose(mine, scipy_v, rtol=1e-13, atol=1e-14)


def test_reference_matches_fine_midpoint_sampling():
    g = grid((4, 3, 5), seed=4)
    vol = Volume(g, IDENTITY)
    rng = np.random.default_rng(2)
    o = rng.uniform(-1, 5, (5, 3))
    d = rng.normal(size=(5, 3))
    n = 400000
    for interp in INTERPS:
        ref = reference_tau(vol, o, d, interp)
        for r in range(5):
            t = (np.arange(n) + 0.5) * (20.0 / n)
            p = o[r] + t[:, None] * d[r]
            if interp == "nearest":
                idx = np.floor(p + 0.5).astype(int)
                ok = np.all((idx >= 0) & (idx < g.shape), axis=1)
                f = np.zeros(n)
                f[ok] = g[tuple(idx[ok].T)]
            else:
                f = trilinear_field(g.astype(np.longdouble), p).astype(np.float64)
            approx = f.sum() * (20.0 / n) * np.linalg.norm(d[r])
            assert abs(approx - ref[r]) <= 1e-3 * max(ref[r], 1.0)


def test_reference_nearest_index_direction_limit_on_planes():
    p = np.array([[1.5, 2.0, -0.5]], dtype=np.longdouble)
    assert nearest_index(p, np.array([1.0, 0, 0], dtype=np.longdouble)).tolist() == [[2, 2, 0]]
    assert nearest_index(p, np.array([-1.0, 0, -1.0], dtype=np.longdouble)).tolist() == [[1, 2, -1]]
    assert nearest_index(p, np.array([0.0, 0, 0], dtype=np.longdouble)).tolist() == [[2, 2, 0]]


# --------------------------------------------------------------------------
# geometry hard cases
# --------------------------------------------------------------------------

@backend_p
@interp_p
@matrix_p
def test_rays_parallel_to_axes(backend, interp, mname):
    m = MATRICES[mname]
    vol = Volume(grid(), m)
    rng = np.random.default_rng(10)
    o, d = [], []
    for a in range(3):
        for s in (1.0, -1.0):
            for _ in range(6):
                p = rng.uniform(-1.3, 7.3, 3)
                p[a] = -4.0 if s > 0 else 11.0
                dd = np.zeros(3)
                dd[a] = s * rng.uniform(0.3, 3.0)
                o.append(p)
                d.append(dd)
    ow, dw = to_world(m, o, d)
    tau, ref = check(vol, ow, dw, interp, backend)
    assert np.count_nonzero(ref) > 10


@backend_p
@interp_p
@matrix_p
def test_rays_parallel_to_faces(backend, interp, mname):
    m = MATRICES[mname]
    vol = Volume(grid(), m)
    rng = np.random.default_rng(11)
    o = rng.uniform(-2, 8, (60, 3))
    d = rng.normal(size=(60, 3))
    for r in range(60):
        d[r, r % 3] = 0.0
    ow, dw = to_world(m, o, d)
    tau, ref = check(vol, ow, dw, interp, backend)
    assert np.count_nonzero(ref) > 10


@backend_p
@interp_p
@matrix_p
def test_rays_lying_on_interior_voxel_faces(backend, interp, mname):
    """Rays inside a plane x = i + 1/2 (the nearest field's cell faces) or x = i
    (the trilinear field's), along an axis, a diagonal of the face, or a random
    in-plane direction; and rays along the edges where two face planes meet."""
    m = MATRICES[mname]
    vol = Volume(grid(), m)
    off = 0.5 if interp == "nearest" else 0.0
    rng = np.random.default_rng(12)
    o, d = [], []
    for a in range(3):
        b, c = [x for x in range(3) if x != a]
        for plane in (1, 2, 3):
            for dd in ([0, 1, 0], [0, 0, -1], [0, 1, 1], [0, -1, 2], list(rng.normal(size=3))):
                p = rng.uniform(0.2, 3.8, 3)
                p[a] = plane + off
                v = np.zeros(3)
                v[b], v[c] = dd[1], dd[2]
                o.append(p - 10 * v)
                d.append(v)
            # along an edge x_a = plane + off, x_b = plane' + off
            p = np.full(3, 2.2)
            p[a] = plane + off
            p[b] = 2 + off
            p[c] = -3.0
            v = np.zeros(3)
            v[c] = 1.0
            o.append(p)
            d.append(v)
    ow, dw = to_world(m, o, d)
    tau, ref = check(vol, ow, dw, interp, backend)
    assert np.all(ref > 0)


@backend_p
@interp_p
@matrix_p
def test_rays_through_voxel_edges_and_corners(backend, interp, mname):
    """Diagonal rays whose path crosses two or three cell planes at once: (1,1,0)
    through points on the cell edges, (1,1,1) and (1,-1,1) through cell corners."""
    m = MATRICES[mname]
    vol = Volume(grid(), m)
    off = 0.5 if interp == "nearest" else 0.0
    o, d = [], []
    for dd in ([1, 1, 0], [1, -1, 0], [-1, 1, 0], [0, 1, 1], [1, 0, -1]):
        dd = np.array(dd, float)
        for base in ([1, 2, 2], [2, 2, 3], [0, 0, 0], [3, 1, 4]):
            for zshift in (off, 0.3):
                p = np.array(base, float) + off
                free = np.flatnonzero(dd == 0)
                p[free] = p[free] - off + zshift  # on a plane too, or inside a cell
                o.append(p - 8 * dd)
                d.append(dd)
    for dd in ([1, 1, 1], [1, -1, 1], [-1, -1, 1], [2, 2, 2]):
        dd = np.array(dd, float)
        for base in ([1, 1, 1], [2, 3, 2], [0, 0, 0], [4, 3, 5]):
            p = np.array(base, float) + off
            o.append(p - 8 * dd)
            d.append(dd)
    ow, dw = to_world(m, o, d)
    tau, ref = check(vol, ow, dw, interp, backend)
    assert np.count_nonzero(ref) > len(o) // 2


@backend_p
@interp_p
@matrix_p
def test_rays_grazing_the_box_lower_faces_and_edges(backend, interp, mname):
    """Rays tangent to the low faces / edges of the support, rays touching it in a
    single corner point, and rays just inside and just outside a face."""
    m = MATRICES[mname]
    g = grid()
    vol = Volume(g, m)
    n = np.array(g.shape)
    lo = -0.5 if interp == "nearest" else -1.0  # support's lower face
    o, d = [], []
    for a in range(3):
        b, c = [x for x in range(3) if x != a]
        for eps in (0.0, 1e-12, -1e-12, 1e-7, -1e-7):
            p = np.array([2.1, 1.7, 3.3])
            p[a] = lo + eps
            p[b] = -5.0
            v = np.zeros(3)
            v[b] = 1.0
            v[c] = 0.25
            o.append(p)
            d.append(v)
        # along an edge of the support
        p = np.array([2.1, 1.7, 3.3])
        p[a] = lo
        p[b] = lo
        p[c] = -6.0
        v = np.zeros(3)
        v[c] = 1.0
        o.append(p)
        d.append(v)
    # touching the support in its lower corner only
    corner = np.full(3, lo)
    for v in ([1, -1, -1], [-1, 1, -1], [1, 1, -1]):
        v = np.array(v, float)
        o.append(corner - 3 * v)
        d.append(v)
    ow, dw = to_world(m, o, d)
    tau, ref = check(vol, ow, dw, interp, backend)
    assert np.all(tau[-3:] == 0.0)
    tau = tau[:-3]
    assert np.all(tau[2::6] == 0.0) and np.all(tau[4::6] == 0.0)  # just outside
    if interp == "trilinear":
        # the field is 0 on the support's boundary: tangent rays see nothing
        assert np.all(tau[0::6] == 0.0) and np.all(tau[5::6] == 0.0)
    else:
        # a ray in the lower face x = -1/2 lies in voxel 0 (cells are [i-1/2, i+1/2))
        assert np.all(tau[0::6] > 0) and np.all(tau[5::6] > 0)


@backend_p
@matrix_p
def test_nearest_rays_on_upper_box_faces_see_nothing(backend, mname):
    """Half-open cells [i-1/2, i+1/2): the plane x = n - 1/2 is outside the grid,
    exactly like the interior face x = i + 1/2 belongs to voxel i + 1."""
    m = MATRICES[mname]
    g = grid()
    vol = Volume(g, m)
    n = np.array(g.shape)
    o, d = [], []
    for a in range(3):
        b, c = [x for x in range(3) if x != a]
        p = np.array([2.1, 1.7, 3.3])
        p[a] = n[a] - 0.5
        p[b] = -5.0
        v = np.zeros(3)
        v[b] = 1.0
        v[c] = 0.25
        o.append(p)
        d.append(v)
    ow, dw = to_world(m, o, d)
    tau, ref = check(vol, ow, dw, "nearest", backend)
    assert np.all(ref == 0.0)


@backend_p
@matrix_p
def test_trilinear_rays_on_stored_boundary_faces(backend, mname):
    """Tangent to the faces x = 0 and x = n-1 of the stored voxel centres, where
    the trilinear field is the 2-D bilinear field of the boundary slice."""
    m = MATRICES[mname]
    g = grid()
    vol = Volume(g, m)
    n = np.array(g.shape)
    o, d = [], []
    for a in range(3):
        b, c = [x for x in range(3) if x != a]
        for plane in (0.0, n[a] - 1.0, n[a] * 1.0):
            p = np.array([2.1, 1.7, 3.3])
            p[a] = plane
            p[b] = -5.0
            v = np.zeros(3)
            v[b] = 1.0
            v[c] = -0.2
            o.append(p)
            d.append(v)
    ow, dw = to_world(m, o, d)
    tau, ref = check(vol, ow, dw, "trilinear", backend)
    assert np.all(ref[0::3] > 0) and np.all(ref[1::3] > 0) and np.all(ref[2::3] == 0)


@backend_p
@interp_p
def test_rays_starting_inside_the_volume(backend, interp):
    vol = Volume(grid(), DYADIC)
    rng = np.random.default_rng(13)
    o_idx = rng.uniform(0, 4, (80, 3))
    d_idx = rng.normal(size=(80, 3))
    ow, dw = to_world(DYADIC, o_idx, d_idx)
    tau, ref = check(vol, ow, dw, interp, backend)
    assert np.all(ref > 0)
    # the part behind the origin is not counted: forward + backward = full line
    back, _ = check(vol, ow, -dw, interp, backend)
    full = reference_tau(vol, ow - 50 * dw, dw, interp)
    np.testing.assert_allclose(tau + back, full, rtol=RTOL, atol=ATOL)


@backend_p
@interp_p
def test_zero_length_segments(backend, interp):
    vol = Volume(grid(), DYADIC)
    ow, dw = to_world(DYADIC, [[2.0, 2.0, 2.0], [1.5, 1.5, 1.5], [-3, 2, 2]], [[1.0, 0.3, 0.2]] * 3)
    for tm in (0.0, 0.7, 5.0):
        tau, ref = check(vol, ow, dw, interp, backend, t_min=tm, t_max=tm)
        assert np.all(tau == 0.0)
    # t_max < t_min
    tau, _ = check(vol, ow, dw, interp, backend, t_min=2.0, t_max=1.0)
    assert np.all(tau == 0.0)
    # zero direction vector: a zero-length ray, also with t_max = inf
    z = np.zeros_like(dw)
    for sign in (1.0, -1.0):
        tau, _ = check(vol, ow, sign * z, interp, backend)
        assert np.all(tau == 0.0)


@backend_p
@interp_p
def test_back_facing_segments(backend, interp):
    """Volume entirely behind the origin -> 0, whatever t_max."""
    vol = Volume(grid(), DYADIC)
    rng = np.random.default_rng(14)
    target = rng.uniform(0, 4, (30, 3))
    d_idx = rng.normal(size=(30, 3))
    d_idx /= np.linalg.norm(d_idx, axis=1, keepdims=True)
    o_idx = target + 20 * d_idx  # past the volume, looking away from it
    ow, dw = to_world(DYADIC, o_idx, d_idx)
    tau, _ = check(vol, ow, dw, interp, backend)
    assert np.all(tau == 0.0)
    # with a window that only covers negative t
    tau, _ = check(vol, ow, -dw, interp, backend, t_min=-100.0, t_max=-1.0)
    assert np.all(tau == 0.0)
    # the same rays reversed do see the volume
    tau, _ = check(vol, ow, -dw, interp, backend)
    assert np.all(tau > 0)


@backend_p
@interp_p
@matrix_p
def test_direction_components_signed_zero_and_1e_30(backend, interp, mname):
    m = MATRICES[mname]
    vol = Volume(grid(), m)
    off = 0.5 if interp == "nearest" else 0.0
    o, d = [], []
    for x0 in (1.3, 2 + off, -0.5, -1.0, 5.0):   # inside a cell, on a plane, on the support faces
        for dx in (0.0, -0.0, 1e-30, -1e-30):
            for dz in (0.0, -0.0, 1e-30, -1e-30):
                o.append([x0, -4.0, 2.0 + off])
                d.append([dx, 1.0, dz])
    ow, dw = to_world(m, o, d)
    dw[np.asarray(d) == 0] = np.asarray(d)[np.asarray(d) == 0]  # keep the sign bits of the zeros
    assert np.signbit(dw).any()
    tau, ref = check(vol, ow, dw, interp, backend)
    tau = tau.reshape(5, 4, 4)
    # +0.0 and -0.0 are the same direction
    assert np.array_equal(tau[:, 0, :], tau[:, 1, :]) and np.array_equal(tau[:, :, 0], tau[:, :, 1])
    # inside a cell, dx = +-1e-30 is indistinguishable from 0
    np.testing.assert_allclose(tau[0], tau[0, :1, :] * np.ones((4, 1)), rtol=1e-14)
    if interp == "trilinear":  # continuous field: the same everywhere
        np.testing.assert_allclose(tau, tau[:, :1, :1] * np.ones_like(tau), rtol=1e-12, atol=1e-15)


@backend_p
@interp_p
def test_very_long_rays(backend, interp):
    """Origins 1e6 units away with t_max = inf; tau does not depend on |d|."""
    m = np.array([[0.5, 0, 0, 3.0], [0, 0.5, 0, -1.0], [0, 0, 0.5, 2.0], [0, 0, 0, 1]])
    vol = Volume(grid(), m)
    rng = np.random.default_rng(15)
    target_idx = rng.uniform(0, 4, (40, 3))
    u = rng.normal(size=(40, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    target = target_idx @ m[:3, :3].T + m[:3, 3]
    o = target - 1e6 * u
    tau, ref = check(vol, o, u, interp, backend, t_max=np.inf)
    assert np.all(ref > 0)
    for s in (1e-6, 1e6):
        ts = march(vol, o, u * s, interp, backend=backend)
        np.testing.assert_allclose(ts, tau, rtol=RTOL, atol=ATOL)
    # axis-parallel from 1e6 away
    o2 = np.array([[-1e6, 0.2, 2.6], [1e6, 0.3, 3.1], [4.1, 1e6, 2.9]])
    d2 = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, -1.0, 0]])
    tau2, _ = check(vol, o2, d2, interp, backend, t_max=np.inf)
    assert np.all(tau2 > 0)
    for s in (1e-6, 1e6):
        np.testing.assert_allclose(march(vol, o2, d2 * s, interp, backend=backend),
                                   march(vol, o2, d2, interp, backend=backend), rtol=RTOL, atol=ATOL)


@backend_p
@interp_p
@pytest.mark.parametrize("scale", [1e-170, 1e160])
def test_extreme_direction_magnitudes(backend, interp, scale):
    """'Any direction length': |d| whose square under- or overflows float64
    still gives the tau of the unit direction (the integral does not depend on |d|)."""
    vol = Volume(grid(), DYADIC)
    rng = np.random.default_rng(35)
    target = rng.uniform(0, 4, (10, 3)) @ DYADIC[:3, :3].T + DYADIC[:3, 3]
    u = rng.normal(size=(10, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = target - 20 * u
    base = march(vol, o, u, interp, backend=backend)
    assert np.all(base > 0)
    with np.errstate(over="ignore", under="ignore"):
        tau = march(vol, o, u * scale, interp, backend=backend)
    np.testing.assert_allclose(tau, base, rtol=RTOL, atol=ATOL)


# --------------------------------------------------------------------------
# grid shapes and values
# --------------------------------------------------------------------------

def _rays_around(shape, count, seed):
    rng = np.random.default_rng(seed)
    n = np.array(shape, float)
    target = rng.uniform(-0.5, 1, (count, 3)) * np.maximum(n, 1)
    d = rng.normal(size=(count, 3))
    return target - 10 * d, d


@backend_p
@interp_p
@pytest.mark.parametrize("shape", [(1, 4, 5), (3, 1, 2), (5, 1, 1), (1, 1, 6), (1, 1, 1)])
def test_one_voxel_thick_grids(backend, interp, shape):
    vol = Volume(grid(shape, seed=16), DYADIC)
    o, d = _rays_around(shape, 60, 17)
    ow, dw = to_world(DYADIC, o, d)
    tau, ref = check(vol, ow, dw, interp, backend)
    assert np.count_nonzero(ref) > 5
    # and through the single layer along its thin axis
    thin = int(np.argmin(shape))
    dd = np.zeros(3)
    dd[thin] = 1.0
    p = np.zeros(3)
    p[thin] = -3.0
    ow, dw = to_world(DYADIC, [p], [dd])
    tau, _ = check(vol, ow, dw, interp, backend)
    if shape[thin] == 1:
        # one voxel: nearest -> value * voxel length; trilinear tent -> the same
        voxel_len = np.linalg.norm(DYADIC[:3, thin])
        np.testing.assert_allclose(tau[0], vol.density[0, 0, 0] * voxel_len, rtol=1e-12)


@backend_p
@interp_p
def test_empty_grids(backend, interp):
    o, d = _rays_around((4, 4, 4), 20, 18)
    tau = march(Volume(np.zeros((4, 3, 5)), IDENTITY), o, d, interp, backend=backend)
    assert tau.shape == (20,) and np.all(tau == 0.0)
    tau = march(Volume(np.zeros((0, 0, 0)), IDENTITY), o, d, interp, backend=backend)
    assert tau.shape == (20,) and np.all(tau == 0.0)
    tau = march(Volume(np.zeros((0, 3, 2)), IDENTITY), o[:3], d[:3], interp, backend=backend)
    assert np.all(tau == 0.0)
    ref = reference_tau(Volume(np.zeros((0, 0, 0)), IDENTITY), o, d, interp)
    assert np.all(ref == 0.0)


@backend_p
@interp_p
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_and_inf_voxels_raise_volume_error(backend, interp, bad):
    g = grid()
    g[2, 1, 3] = bad
    vol = Volume(g, IDENTITY)
    with pytest.raises(VolumeError, match="NaN or infinite") as exc:
        march(vol, [[-2.0, 1, 1]], [[1.0, 0, 0]], interp, backend=backend)
    assert "1 NaN or infinite" in str(exc.value)
    # even if no ray comes near the bad voxel
    with pytest.raises(VolumeError):
        march(vol, [[-20.0, -20, -20]], [[-1.0, 0, 0]], interp, backend=backend)


@backend_p
@interp_p
def test_negative_voxels_integrated_as_given(backend, interp):
    g1 = grid(seed=19, lo=-1.0, hi=1.0)
    g2 = grid(seed=20, lo=-2.0, hi=0.5)
    rng = np.random.default_rng(21)
    o = rng.uniform(-3, 9, (60, 3))
    d = rng.normal(size=(60, 3))
    t1, _ = check(Volume(g1, DYADIC), o, d, interp, backend)
    t2, _ = check(Volume(g2, DYADIC), o, d, interp, backend)
    assert np.any(t1 < 0) and np.any(t2 < 0)
    t12 = march(Volume(2.0 * g1 - 3.0 * g2, DYADIC), o, d, interp, backend=backend)
    np.testing.assert_allclose(t12, 2.0 * t1 - 3.0 * t2, rtol=1e-9, atol=1e-11)
    tn = march(Volume(-g1, DYADIC), o, d, interp, backend=backend)
    np.testing.assert_allclose(tn, -t1, rtol=1e-14, atol=1e-15)


@backend_p
@interp_p
def test_float32_and_float64_grids_and_rays(backend, interp):
    g64 = grid(seed=22)
    g32 = g64.astype(np.float32)
    rng = np.random.default_rng(23)
    o = rng.uniform(-3, 9, (60, 3))
    d = rng.normal(size=(60, 3))
    # float32 grid: integrated as stored, to the same accuracy
    t32, _ = check(Volume(g32, DYADIC), o, d, interp, backend)
    t64, _ = check(Volume(g64, DYADIC), o, d, interp, backend)
    assert np.max(np.abs(t32 - t64) / np.maximum(t64, 1e-9)) < 1e-6
    # float32 rays = their float64 cast
    o32, d32 = o.astype(np.float32), d.astype(np.float32)
    for vol in (Volume(g32, DYADIC), Volume(g64, DYADIC)):
        a = march(vol, o32, d32, interp, backend=backend)
        b = march(vol, o32.astype(np.float64), d32.astype(np.float64), interp, backend=backend)
        assert a.dtype == np.float64
        assert np.array_equal(a, b)
        a = march(vol, o32, d32, interp, backend=backend, t_min=np.float32(0.1), t_max=np.full(60, 7.3, np.float32))
        b = march(vol, o32.astype(np.float64), d32.astype(np.float64), interp, backend=backend,
                  t_min=float(np.float32(0.1)), t_max=np.full(60, 7.3, np.float32).astype(np.float64))
        assert np.array_equal(a, b)


def _rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _rst(rot, scale, trans):
    m = np.eye(4)
    m[:3, :3] = rot @ np.diag(scale)
    m[:3, 3] = trans
    return m


@backend_p
@interp_p
def test_rotated_scaled_translated_index_to_world(backend, interp):
    rot = _rotation([0.3, -0.5, 0.8], 0.77)
    scale = np.array([0.1, 0.37, 2.3])
    trans = np.array([1.5, -7.0, 3.25])
    m = _rst(rot, scale, trans)
    shape = (7, 5, 4)
    rng = np.random.default_rng(24)
    # random grid against the reference
    centre = m[:3, :3] @ (np.array(shape) / 2) + trans
    u = rng.normal(size=(80, 3))
    target = centre + rng.uniform(-1, 1, (80, 3)) * 2.0
    o = target - 20 * u
    check(Volume(grid(shape, seed=25), m), o, u, interp, backend)
    # density 1 everywhere: tau = world chord of the support box, computed in
    # the box's own (rotated) frame: world -> box frame is rot^T, a pure rotation
    vol1 = Volume(np.ones(shape), m)
    tau = march(vol1, o, u, interp, backend=backend)
    o_box = (o - trans) @ rot        # rows: rot^T (o - trans)
    d_box = u @ rot
    if interp == "nearest":
        lo = -0.5 * scale
        hi = (np.array(shape) - 0.5) * scale
        chord = box_chord(lo, hi, o_box, d_box)
        np.testing.assert_allclose(tau, chord, rtol=RTOL, atol=ATOL)
    else:
        inner = box_chord(np.zeros(3), (np.array(shape) - 1) * scale, o_box, d_box)
        outer = box_chord(-scale, np.array(shape) * scale, o_box, d_box)
        # tapering ring: strictly between the inner and outer chords
        assert np.all(tau >= inner - 1e-12) and np.all(tau <= outer + 1e-12)
        assert np.any(tau > inner + 1e-3)
    assert np.count_nonzero(tau) > 20


@backend_p
@interp_p
def test_density_multiplier_scales_linearly(backend, interp):
    vol = Volume(grid(seed=26), DYADIC)
    rng = np.random.default_rng(27)
    o = rng.uniform(-3, 9, (50, 3))
    d = rng.normal(size=(50, 3))
    base = march(vol, o, d, interp, backend=backend)
    for k in (0.0, 0.37, 3.0, 1e5, -2.0):
        tk, ref = check(vol, o, d, interp, backend, density_multiplier=k)
        np.testing.assert_allclose(tk, k * base, rtol=1e-14, atol=1e-300)


@backend_p
@interp_p
def test_t_min_t_max_clipping(backend, interp):
    vol = Volume(grid(seed=28), DYADIC)
    rng = np.random.default_rng(29)
    o_idx = rng.uniform(-4, 9, (60, 3))
    target = rng.uniform(0, 4, (60, 3))
    ow, tw = to_world(DYADIC, o_idx, target)
    tw = tw + DYADIC[:3, 3]
    dw = tw - ow
    a = rng.uniform(-0.5, 1.2, 60)
    b = a + rng.uniform(0, 1.5, 60)
    check(vol, ow, dw, interp, backend, t_min=a, t_max=b)
    check(vol, ow, dw, interp, backend, t_min=None, t_max=b)
    check(vol, ow, dw, interp, backend, t_min=a, t_max=None)
    check(vol, ow, dw, interp, backend, t_min=0.5, t_max=1.0)  # scalars broadcast
    # additivity over a partition of [0, inf)
    s = np.abs(a)
    full = march(vol, ow, dw, interp, backend=backend)
    p1 = march(vol, ow, dw, interp, backend=backend, t_max=s)
    p2 = march(vol, ow, dw, interp, backend=backend, t_min=s, t_max=s + 0.4)
    p3 = march(vol, ow, dw, interp, backend=backend, t_min=s + 0.4)
    np.testing.assert_allclose(p1 + p2 + p3, full, rtol=1e-12, atol=1e-12)
    # batch-shaped rays and windows
    t = march(vol, ow.reshape(6, 10, 3), dw.reshape(6, 10, 3), interp, backend=backend,
              t_min=a.reshape(6, 10), t_max=b.reshape(6, 10))
    assert t.shape == (6, 10)


# --------------------------------------------------------------------------
# trilinear field: analytic checks
# --------------------------------------------------------------------------

@backend_p
def test_trilinear_constant_grid_exact_inside_and_tapers_outside(backend):
    c = 0.7
    shape = (6, 5, 7)
    vol = Volume(np.full(shape, c), DYADIC)
    n = np.array(shape, float)
    rng = np.random.default_rng(30)
    # segments inside [0, n-1]^3 (all 8 corners stored): c * chord exactly
    o_idx = rng.uniform(0.2, 3.8, (60, 3))
    d_idx = rng.normal(size=(60, 3))
    ow, dw = to_world(DYADIC, o_idx, d_idx)
    inner = box_chord(np.zeros(3), n - 1, o_idx, d_idx) / np.linalg.norm(d_idx, axis=1) * np.linalg.norm(dw, axis=1)
    tmax = box_chord(np.zeros(3), n - 1, o_idx, d_idx) / np.linalg.norm(d_idx, axis=1)
    tau, _ = check(vol, ow, dw, "trilinear", backend, t_max=tmax)
    np.testing.assert_allclose(tau, c * inner, rtol=1e-12)
    # an axis line through the interior: (n-1) full voxels + a half-voxel ramp each side
    for a in range(3):
        p = np.array([2.3, 1.6, 3.1])
        p[a] = -5.0
        v = np.zeros(3)
        v[a] = 1.0
        ow, dw = to_world(DYADIC, [p], [v])
        L = np.linalg.norm(DYADIC[:3, a])
        tau, _ = check(vol, ow, dw, "trilinear", backend)
        np.testing.assert_allclose(tau, c * n[a] * L, rtol=1e-12)
        # on x in [-1, -1/2] the field is c (x + 1): integral c/8; on [-1/2, 0]: 3c/8
        tau, _ = check(vol, ow, dw, "trilinear", backend, t_min=4.0, t_max=4.5)
        np.testing.assert_allclose(tau, c / 8 * L, rtol=1e-12)
        tau, _ = check(vol, ow, dw, "trilinear", backend, t_min=4.5, t_max=5.0)
        np.testing.assert_allclose(tau, 3 * c / 8 * L, rtol=1e-12)
        # beyond x = n the field is exactly 0
        tau, _ = check(vol, ow, dw, "trilinear", backend, t_min=5.0 + n[a], t_max=20.0)
        assert tau[0] == 0.0
    # the edge ring: along the line y = -1/2, z = -1/2 the field is c/4
    ow, dw = to_world(DYADIC, [[-5.0, -0.5, -0.5]], [[1.0, 0, 0]])
    tau, _ = check(vol, ow, dw, "trilinear", backend, t_min=5.0, t_max=5.0 + n[0] - 1)
    np.testing.assert_allclose(tau, c / 4 * (n[0] - 1) * 0.5, rtol=1e-12)


@backend_p
def test_trilinear_linear_function_grid_matches_analytic_integral(backend):
    shape = (6, 5, 7)
    a = np.array([0.3, -0.2, 0.15])
    b = 2.0
    ijk = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1)
    g = ijk @ a + b
    vol = Volume(g, DYADIC)
    n = np.array(shape, float)
    rng = np.random.default_rng(31)
    o_idx = rng.uniform(0.1, 3.9, (80, 3))
    d_idx = rng.normal(size=(80, 3))
    t1 = box_chord(np.zeros(3), n - 1, o_idx, d_idx) / np.linalg.norm(d_idx, axis=1)
    t0 = rng.uniform(0, 0.5, 80) * t1
    ow, dw = to_world(DYADIC, o_idx, d_idx)
    tau, _ = check(vol, ow, dw, "trilinear", backend, t_min=t0, t_max=t1)
    # integral of a.(o + t d) + b over [t0, t1] times |d_world|
    exact = ((o_idx @ a + b) * (t1 - t0) + (d_idx @ a) * (t1 ** 2 - t0 ** 2) / 2) * np.linalg.norm(dw, axis=1)
    np.testing.assert_allclose(tau, exact, rtol=1e-11, atol=1e-13)


@pytest.mark.skipif(len(BACKENDS) < 2, reason="only one DDA backend is available here")
@interp_p
def test_numba_and_numpy_backends_agree_on_random_rays(interp):
    rot = _rotation([1, 2, 3], 0.4)
    m = _rst(rot, [0.2, 0.3, 0.25], [0.1, 0.2, -0.3])
    vol = Volume(grid((17, 13, 19), seed=32, lo=-0.2, hi=2.0).astype(np.float32), m)
    rng = np.random.default_rng(33)
    centre = m[:3, :3] @ np.array([8.0, 6.0, 9.0]) + m[:3, 3]
    d = rng.normal(size=(4000, 3))
    o = centre + rng.normal(size=(4000, 3)) * 2 - 10 * d
    t_min = rng.uniform(0, 5, 4000)
    a = march(vol, o, d, interp, backend="numba", t_min=t_min)
    b = march(vol, o, d, interp, backend="numpy", t_min=t_min)
    assert np.count_nonzero(a) > 1000
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    sa = march(vol, o, d, interp, backend="numba", return_steps=True)[1]
    sb = march(vol, o, d, interp, backend="numpy", return_steps=True)[1]
    assert np.array_equal(sa, sb)


def test_bad_arguments_raise_qnet_errors():
    vol = Volume(grid(), IDENTITY)
    with pytest.raises(QNetError):
        march(vol, [[0, 0, 0]], [[1, 0, 0]], "cubic")
    with pytest.raises(QNetError):
        march(vol, [[0, 0]], [[1, 0]])
    with pytest.raises(QNetError):
        march(vol, [[0, np.nan, 0]], [[1, 0, 0]])
    with pytest.raises(QNetError):
        march(vol, [[0, 0, 0]], [[1, 0, 0]], backend="cuda")


# --------------------------------------------------------------------------
# the real sample
# --------------------------------------------------------------------------

PLUME = ROOT / "samples" / "plume"


def _plume_volume():
    from qnet_addon.io.mantaflow import DomainSpec, load_domain_volume
    scene = json.loads((PLUME / "scene.json").read_text())
    truth = json.loads((PLUME / "blender_truth.json").read_text())
    frame = int(scene.get("frame_most_smoke", scene["frames_kept"][0]))
    spec = DomainSpec(name=scene.get("domain_object", "Domain"), cache_directory=scene["cache_directory"],
                      blend_dir=str(PLUME), use_noise=bool(scene["use_noise"]),
                      noise_scale=int(scene.get("noise_scale", 2)),
                      use_adaptive_domain=bool(scene["use_adaptive_domain"]),
                      matrix_world=truth["frames"][str(frame)]["domain_matrix_world"])
    return load_domain_volume(spec, frame), frame


@pytest.mark.skipif(not all((PLUME / f).exists() for f in ("plume_cache", "scene.json", "blender_truth.json")),
                    reason="samples/plume has not been baked")
@backend_p
@interp_p
def test_plume_sample_matches_brute_force_per_ray(backend, interp):
    vol, frame = _plume_volume()
    assert vol.density.size > 0 and np.all(np.isfinite(vol.density))
    corners = vol.world_corners(interp)
    lo, hi = corners.min(0), corners.max(0)
    rng = np.random.default_rng(34)
    k = 300
    target = lo + rng.uniform(0, 1, (k, 3)) * (hi - lo)
    d = rng.normal(size=(k, 3))
    o = target - 3 * np.linalg.norm(hi - lo) * d / np.linalg.norm(d, axis=1, keepdims=True)
    tau = march(vol, o, d, interp, backend=backend)
    ref = reference_tau(vol, o, d, interp)
    assert np.count_nonzero(ref) > 100
    rel = np.abs(tau - ref) / np.maximum(np.abs(ref), 1e-300)
    # the done-means: 1e-5 relative per ray (rays that hit nothing: both exactly 0)
    assert np.all((rel <= 1e-5) | ((tau == 0) & (ref == 0))), float(rel[ref > 0].max())


# --------------------------------------------------------------------------
# empty-space skipping (numba backend)
# --------------------------------------------------------------------------

def _sparse_grid(shape, seed):
    """Mostly zeros: a blob, and single voxels on and beside the occupancy blocks' faces and corners."""
    rng = np.random.default_rng(seed)
    g = np.zeros(shape)
    g[3:9, 10:13, 5:15] = rng.uniform(0.2, 2.0, (6, 3, 10))
    b = 1 << dda._BLOCK_SHIFT
    for _ in range(12):
        p = [int(rng.choice([b - 2, b - 1, b, 2 * b - 2, 2 * b - 1, 2 * b, 0, n - 1])) % n for n in shape]
        g[tuple(p)] = rng.uniform(0.5, 3.0)
    return g


@pytest.mark.skipif("numba" not in BACKENDS, reason="numba is not available here")
def test_occupancy_marks_every_block_a_voxel_can_influence():
    """A block is empty only if no cell in it reads a non-zero voxel: nearest cell c reads voxel c,
    trilinear cell c (c = -1 .. n-1) reads voxels c and c+1 on each axis."""
    b = 1 << dda._BLOCK_SHIFT
    shape = (2 * b + 3, b + 1, 5)
    rng = np.random.default_rng(40)
    for _ in range(40):
        g = np.zeros(shape)
        v = tuple(int(rng.integers(0, n)) for n in shape)
        g[v] = 1.0
        for interp, cmin in (("nearest", 0), ("trilinear", -1)):
            occ = dda.occupancy(g, interp)
            want = np.zeros_like(occ)
            for cells in np.ndindex(*[n - cmin for n in shape]):
                c = [ci + cmin for ci in cells]
                reads = all(vj in ((cj,) if cmin == 0 else (cj, cj + 1)) for vj, cj in zip(v, c))
                if reads:
                    want[tuple(ci >> dda._BLOCK_SHIFT for ci in cells)] = 1
            assert np.array_equal(occ, want), (interp, v)


@pytest.mark.skipif("numba" not in BACKENDS, reason="numba is not available here")
@interp_p
@matrix_p
def test_empty_space_skipping_is_bit_exact(interp, mname):
    """Skipping whole empty blocks gives the same tau bit for bit and the same step counts as
    stepping through every cell: random rays, rays lying in block faces (with zero direction
    components), rays starting and ending (t_min / t_max) inside empty blocks."""
    m = MATRICES[mname]
    shape = (27, 21, 19)
    vol = Volume(_sparse_grid(shape, seed=41), m)
    rng = np.random.default_rng(42)
    n = 6000
    b = 1 << dda._BLOCK_SHIFT
    face = (b * np.arange(4) - 0.5) if interp == "nearest" else (b * np.arange(4) - 1.0)   # block faces, index space
    o_idx = rng.uniform(-4, np.array(shape) + 3, (n, 3))
    d_idx = rng.normal(size=(n, 3))
    aim = rng.uniform(size=n) < 0.4                                 # at the blob
    d_idx[aim] = rng.uniform([3, 10, 5], [9, 13, 15], (aim.sum(), 3)) - o_idx[aim]
    for j in range(3):
        on = rng.uniform(size=n) < 0.3
        o_idx[on, j] = rng.choice(face, on.sum())
        d_idx[on & (rng.uniform(size=n) < 0.5), j] = 0.0
    d_idx[rng.uniform(size=(n, 3)) < 0.05] = -0.0
    ow, dw = to_world(m, o_idx, d_idx)
    t_min = np.where(rng.uniform(size=n) < 0.3, rng.uniform(0, 20, n), 0.0)
    t_max = np.where(rng.uniform(size=n) < 0.3, t_min + rng.uniform(0, 15, n), np.inf)
    a, sa = march(vol, ow, dw, interp, backend="numba", t_min=t_min, t_max=t_max, return_steps=True, skip_empty=True)
    c, sc = march(vol, ow, dw, interp, backend="numba", t_min=t_min, t_max=t_max, return_steps=True, skip_empty=False)
    assert np.count_nonzero(a) > 500
    assert np.array_equal(a, c)
    assert np.array_equal(sa, sc)
    assert dda.occupancy(vol.density, interp).mean() < 0.8       # there was something to skip
    few = np.flatnonzero(a)[:150]
    ref = reference_tau(vol, ow[few], dw[few], interp, t_min=t_min[few], t_max=t_max[few])
    np.testing.assert_allclose(a[few], ref, rtol=RTOL, atol=ATOL)


@pytest.mark.skipif("numba" not in BACKENDS, reason="numba is not available here")
def test_occupancy_is_kept_only_when_the_caller_promises_a_fixed_grid():
    g = _sparse_grid((20, 20, 20), seed=43)
    vol = Volume(g, IDENTITY)
    o, d = np.array([[-1.0, 11.0, 9.0]]), np.array([[1.0, 0.0, 0.0]])
    first = march(vol, o, d, "nearest", check_finite=False)
    assert dda.occupancy(vol.density, "nearest", cache=True) is dda.occupancy(vol.density, "nearest", cache=True)
    vol.density[:] = 0.0
    vol.density[15, 11, 9] = 1.0            # changed in place: the default (checking) call recomputes
    assert march(vol, o, d, "nearest") == pytest.approx(1.0)
    assert first != march(vol, o, d, "nearest")
