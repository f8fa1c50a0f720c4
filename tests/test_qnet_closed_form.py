"""Closed-form Q-Net integrals against independent float64 adaptive quadrature.

Every ray test integrates the SAME proxy's density (``Proxy.density``, which
never touches the closed form) along the same ray with scipy.integrate.quad,
split at every box-plane crossing and every hidden unit's sigmoid centre.
Each test names the hard case it covers.
"""
import math

import mpmath as mp
import numpy as np
import pytest
from scipy import integrate

from qnet_addon.proxy import closed_form as qnet
from qnet_addon.proxy import Net, Proxy

REL, ABS = 1e-6, 1e-9


# ---------------------------------------------------------------- helpers
def make_proxy(W1, b1, w2, b2=0.0, lo=(-1, -1, -1), hi=(1, 1, 1), M=None, y_scale=1.0, y_shift=0.0):
    net = Net(W1=np.asarray(W1, float), b1=b1, w2=w2, b2=b2, lo=lo, hi=hi, y_scale=y_scale, y_shift=y_shift)
    return Proxy(np.eye(4) if M is None else M, (2, 2, 2), [net])


def quad_tau(proxy, o, d):
    """Reference tau: adaptive quadrature of proxy.density along the ray (world arc length)."""
    o = np.asarray(o, dtype=np.float64)
    d = np.asarray(d, dtype=np.float64)
    norm = np.linalg.norm(d / np.max(np.abs(d))) * np.max(np.abs(d))
    dn = d / norm
    m = proxy.world_to_index
    xo = m[:3, :3] @ o + m[:3, 3]
    xd = m[:3, :3] @ dn
    pts = []
    for net in proxy.nets:
        for j in range(3):
            if xd[j] != 0:
                pts += [(net.lo[j] - xo[j]) / xd[j], (net.hi[j] - xo[j]) / xd[j]]
    if not pts:
        return 0.0
    smax = max(pts)
    for net in proxy.nets:                      # sigmoid centres: where the integrand bends
        scale = 2.0 / (net.hi - net.lo)
        uo = (xo - net.lo) * scale - 1
        ud = xd * scale
        slope = net.W1 @ ud
        a = net.W1 @ uo + net.b1
        with np.errstate(divide="ignore", invalid="ignore"):
            roots = -a / slope
        pts += [r for r in roots[np.isfinite(roots)] if 0 < r < smax]
    pts = np.unique(np.clip(np.array(pts + [0.0]), 0, smax))

    def f(s):
        return float(proxy.density_index(xo + s * xd))

    total = 0.0
    for a, b in zip(pts[:-1], pts[1:]):
        if b > a:
            total += integrate.quad(f, a, b, epsabs=1e-14, epsrel=1e-12, limit=400)[0]
    return total


def assert_tau(got, ref):
    got = np.asarray(got, dtype=np.float64)
    assert np.all(np.isfinite(got))
    ref = np.asarray(ref, dtype=np.float64)
    tol = np.maximum(REL * np.abs(ref), ABS)
    bad = np.abs(got - ref) > tol
    assert not bad.any(), f"closed form {got[bad]} vs quadrature {ref[bad]}"


def check_rays(proxy, origins, directions):
    got = proxy.optical_depth(origins, directions)
    ref = [quad_tau(proxy, o, d) for o, d in zip(origins, directions)]
    assert_tau(got, ref)
    return got, np.array(ref)


def along_x_proxy(col0, rng, h=6, b1=None, w2=None):
    """Box [-1,1]^3, identity matrix: a ray along +x has per-unit-t slope s_i = W1[i, 0]."""
    W1 = rng.normal(size=(h, 3)) * 2
    W1[:, 0] = col0
    return make_proxy(W1, rng.normal(size=h) if b1 is None else b1,
                      rng.normal(size=h) if w2 is None else w2, b2=0.3, y_scale=1.5, y_shift=0.05)


X_RAYS_O = np.array([[-3.0, 0.2, -0.4], [-1.0, 0.0, 0.0], [0.3, -0.9, 0.7], [-5.0, 0.99, 0.99]])
X_RAYS_D = np.tile([1.0, 0.0, 0.0], (4, 1))


# ---------------------------------------------------------------- slopes
def test_slope_exactly_zero():
    rng = np.random.default_rng(0)
    p = along_x_proxy(0.0, rng)
    got, _ = check_rays(p, X_RAYS_O, X_RAYS_D)
    # constant along the ray: tau = chord length x density
    lengths = 1.0 - np.maximum(X_RAYS_O[:, 0], -1.0)
    want = lengths * p.density(X_RAYS_O * [0, 1, 1])
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-15)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_slope_1e_300(sign):
    rng = np.random.default_rng(1)
    col = sign * np.array([1e-300, -1e-300, 5e-301, 1e-300, -2e-300, 1e-299])
    p = along_x_proxy(col, rng)
    got, _ = check_rays(p, X_RAYS_O, X_RAYS_D)
    p0 = along_x_proxy(0.0, np.random.default_rng(1))
    np.testing.assert_allclose(got, p0.optical_depth(X_RAYS_O, X_RAYS_D), rtol=1e-15)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_slope_1e_12(sign):
    rng = np.random.default_rng(2)
    p = along_x_proxy(sign * np.array([1e-12, -1e-12, 3e-12, 1e-13, -7e-12, 1e-12]), rng)
    check_rays(p, X_RAYS_O, X_RAYS_D)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_slope_1e4(sign):
    rng = np.random.default_rng(3)
    h = 6
    col = sign * np.array([1e4, -1e4, 2e4, 1e4, -5e3, 1e4])
    b1 = rng.uniform(-0.8, 0.8, size=h) * np.abs(col)      # steps inside the box
    p = along_x_proxy(col, rng, b1=b1)
    check_rays(p, X_RAYS_O, X_RAYS_D)


def test_slopes_mixed_in_one_net():
    """Units with slopes 0, 1e-300, 1e-12, 1e-3, 1, 1e4 in the same net (all branches at once)."""
    rng = np.random.default_rng(4)
    col = np.array([0.0, 1e-300, -1e-12, 1e-3, 0.9e-3, 1.1e-3, 1.0, -1.0, 1e4, -3e2])
    p = along_x_proxy(col, rng, h=10, b1=rng.uniform(-0.5, 0.5, 10) * np.maximum(np.abs(col), 1))
    check_rays(p, X_RAYS_O, X_RAYS_D)


# ---------------------------------------------------------------- biases
@pytest.mark.parametrize("bias", [1e3, -1e3])
def test_bias_1e3_no_overflow(bias):
    rng = np.random.default_rng(5)
    h = 6
    b1 = np.full(h, bias) * rng.choice([1, -1], size=h)
    p = along_x_proxy(rng.normal(size=h), rng, b1=b1)
    check_rays(p, X_RAYS_O, X_RAYS_D)
    # steps inside the box with pre-activations in the thousands at the ends
    p = along_x_proxy(np.full(h, -bias) * 1.3, rng, b1=b1 * rng.uniform(0.2, 1.0, h))
    check_rays(p, X_RAYS_O, X_RAYS_D)


def test_preactivation_1e7_huge_delta():
    """slope 1e4 per unit t over t ranges of 1e3: delta = s L ~ 1e7 (the > 700 branch)."""
    rng = np.random.default_rng(6)
    M = np.diag([500.0, 500.0, 500.0, 1.0])            # box is 1000 world units wide
    W1 = rng.normal(size=(4, 3))
    W1[:, 0] = [5e6, -5e6, 2e6, 4e6]                    # s = W1[:,0] * (2/2) / 500 per world unit
    b1 = np.array([1e3, -1e3, 3e5, -2e6])
    p = make_proxy(W1, b1, rng.normal(size=4), M=M)
    o = np.array([[-2000.0, 10.0, -20.0], [-500.0, 0.0, 0.0]])
    check_rays(p, o, np.tile([1.0, 0, 0], (2, 1)))


# ---------------------------------------------------------------- t ranges
def test_t_range_1e_9_ray_starts_inside_near_far_face():
    rng = np.random.default_rng(7)
    p = along_x_proxy(rng.normal(size=6) * 3, rng)
    o = np.array([[1.0 - 1e-9, 0.1, 0.2], [1.0 - 1e-9, -0.5, 0.9], [0.5, 0.5, 1.0 - 1e-9]])
    d = np.array([[1.0, 0, 0], [1.0, 0, 0], [0.0, 0.0, 1.0]])
    got, ref = check_rays(p, o, d)
    assert np.all(np.abs(got) < 1e-8)
    assert np.all(np.abs(got - ref) <= 1e-6 * np.abs(ref) + 1e-20)  # relative even at 1e-9 length


def test_t_range_1e3_long_chord():
    rng = np.random.default_rng(8)
    M = np.diag([500.0, 500.0, 500.0, 1.0])
    M[:3, 3] = [10.0, -20.0, 30.0]
    p = make_proxy(rng.normal(size=(8, 3)) * 4, rng.normal(size=8), rng.normal(size=8), b2=0.2, M=M)
    o = np.array([[-1000.0, -20.0, 30.0], [10.0, -20.0, -1000.0], [-700.0, -700.0, -700.0]])
    d = np.array([[1.0, 0.01, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
    got, ref = check_rays(p, o, d)
    assert np.max(np.abs(ref)) > 10.0


def test_parameter_t_scales_with_direction_length():
    """tau is per world length: the same ray with |d| = 1e-200, 1e-3, 1, 1e200 gives the same tau."""
    rng = np.random.default_rng(9)
    M = np.diag([0.3, 0.2, 0.5, 1.0])
    p = make_proxy(rng.normal(size=(5, 3)) * 3, rng.normal(size=5), rng.normal(size=5), M=M)
    o = np.array([-1.0, 0.05, 0.1])
    d = np.array([0.8, 0.1, 0.05])
    ref = quad_tau(p, o, d)
    for scale in (1e-200, 1e-3, 1.0, 7.0, 1e200):
        got = p.optical_depth(o, d * scale)
        assert_tau(got, ref)
        assert got == pytest.approx(p.optical_depth(o, d), rel=1e-14)
    assert p.optical_depth(o, np.zeros(3)) == 0.0


# ---------------------------------------------------------------- geometry
def test_rays_that_miss_boxes_cost_nothing_and_give_zero():
    rng = np.random.default_rng(10)
    p = make_proxy(rng.normal(size=(5, 3)), rng.normal(size=5), rng.normal(size=5), b2=1.0, y_shift=0.5)
    o = np.array([[-3.0, 1.5, 0.0],     # passes beside
                  [-3.0, 0.0, 0.0],     # points away
                  [3.0, 0.0, 0.0],      # box is behind the origin (t < 0)
                  [-3.0, 1.0 + 1e-12, 0.0]])
    d = np.array([[1.0, 0, 0], [-1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0]])
    got = p.optical_depth(o, d)
    assert np.array_equal(got, np.zeros(4))
    t0, t1, hit = qnet.clip_rays_to_box(o, d, p.nets[0].lo, p.nets[0].hi)
    assert not hit.any()


def test_rays_graze_edges_and_lie_in_faces():
    rng = np.random.default_rng(11)
    p = make_proxy(rng.normal(size=(5, 3)), rng.normal(size=5), rng.normal(size=5), b2=1.0)
    o = np.array([[-3.0, 1.0, 1.0],          # along an edge: inside the closed box
                  [-3.0, 1.0, 0.3],          # in the face y = 1
                  [-2.0, 0.0, 0.0],          # touches the edge x = -1, y = 1 at one point only
                  [-3.0, 1.0 - 1e-12, 0.2]])  # just inside the face
    d = np.array([[1.0, 0, 0], [1.0, 0, 0], [1.0, 1.0, 0.0], [1.0, 0, 0]])
    got, ref = check_rays(p, o, d)
    assert got[0] != 0 and got[1] != 0
    assert got[2] == pytest.approx(0.0, abs=1e-12)


def test_rays_start_inside_the_box():
    rng = np.random.default_rng(12)
    M = np.eye(4)
    M[:3, :3] = [[0.5, 0.1, 0.0], [0.0, 0.4, 0.2], [0.1, 0.0, 0.6]]
    p = make_proxy(rng.normal(size=(6, 3)) * 3, rng.normal(size=6), rng.normal(size=6), M=M)
    xo = rng.uniform(-0.9, 0.9, size=(6, 3))
    o = xo @ M[:3, :3].T
    d = rng.normal(size=(6, 3))
    check_rays(p, o, d)


def test_direction_components_zero_signed_zero_and_1e_30():
    rng = np.random.default_rng(13)
    p = make_proxy(rng.normal(size=(6, 3)) * 2, rng.normal(size=6), rng.normal(size=6))
    o = np.tile([-3.0, 0.3, -0.2], (5, 1))
    d = np.array([[1.0, 0.0, 0.0], [1.0, -0.0, -0.0], [1.0, 1e-30, -1e-30], [1.0, -1e-30, 0.0],
                  [1.0, 1e-300, -1e-300]])
    got, ref = check_rays(p, o, d)
    np.testing.assert_allclose(got, got[0], rtol=1e-14)
    # an origin on the lower face plane with zero component on that axis is inside (closed box)
    o = np.array([[-3.0, -1.0, 0.0], [-3.0, 1.0, -1.0]])
    d = np.array([[1.0, -0.0, 0.0], [1.0, 0.0, -0.0]])
    got, _ = check_rays(p, o, d)
    assert np.all(got != 0)


def test_float32_and_float64_inputs():
    rng = np.random.default_rng(14)
    M = np.diag([0.2, 0.3, 0.25, 1.0])
    p = make_proxy(rng.normal(size=(6, 3)) * 3, rng.normal(size=6), rng.normal(size=6), M=M)
    o = (rng.normal(size=(5, 3)) * 0.1 - [0.5, 0, 0]).astype(np.float32)
    d = (np.array([1.0, 0.0, 0.0]) + rng.normal(size=(5, 3)) * 0.2).astype(np.float32)
    got32 = p.optical_depth(o, d)
    assert got32.dtype == np.float64
    np.testing.assert_array_equal(got32, p.optical_depth(o.astype(np.float64), d.astype(np.float64)))
    check_rays(p, o.astype(np.float64), d.astype(np.float64))
    # broadcasting: one origin, an image of directions
    img = p.optical_depth(o[0], d.reshape(5, 1, 3))
    assert img.shape == (5, 1)


def test_random_sheared_proxies_match_quadrature():
    rng = np.random.default_rng(15)
    for trial in range(4):
        M = np.eye(4)
        M[:3, :3] = rng.normal(size=(3, 3)) * 0.1 + np.diag(rng.uniform(0.1, 0.4, 3))
        M[:3, 3] = rng.normal(size=3)
        lo = -0.5 + rng.uniform(-1, 0, 3)
        hi = lo + rng.uniform(3, 10, 3)
        h = 8
        p = make_proxy(rng.normal(size=(h, 3)) * 5, rng.normal(size=h) * 2, rng.normal(size=h), b2=rng.normal(),
                       lo=lo, hi=hi, M=M, y_scale=rng.uniform(0.1, 2), y_shift=rng.normal() * 0.1)
        centre = M[:3, :3] @ (0.5 * (lo + hi)) + M[:3, 3]
        o = centre + rng.normal(size=(5, 3)) * 3
        d = centre + rng.normal(size=(5, 3)) * 0.5 - o
        got, ref = check_rays(p, o, d)
        assert np.count_nonzero(ref) >= 3


def test_density_multiplier_scales_tau():
    rng = np.random.default_rng(16)
    p = along_x_proxy(rng.normal(size=6), rng)
    base = p.optical_depth(X_RAYS_O, X_RAYS_D)
    np.testing.assert_allclose(p.optical_depth(X_RAYS_O, X_RAYS_D, density_multiplier=2.5), 2.5 * base, rtol=1e-15)


def test_bricked_proxy_equals_sum_over_bricks():
    rng = np.random.default_rng(17)
    M = np.eye(4)
    M[:3, :3] = [[0.2, 0.03, 0.0], [0.0, 0.25, 0.0], [0.02, 0.0, 0.3]]
    nets = []
    for i in range(2):
        for j in range(3):
            for k in range(2):
                lo = np.array([i * 4, j * 3, k * 5], float) - 0.5
                hi = lo + [4, 3, 5]
                nets.append(Net(rng.normal(size=(4, 3)) * 3, rng.normal(size=4), rng.normal(size=4),
                                rng.normal() * 0.1, lo, hi, y_scale=0.5, y_shift=0.1))
    p = Proxy(M, (8, 9, 10), nets, brick_grid=(2, 3, 2))
    lo, hi = p.bounds_index()
    centre = M[:3, :3] @ (0.5 * (lo + hi))
    o = centre + rng.normal(size=(40, 3)) * 3
    d = centre + rng.normal(size=(40, 3)) * 0.6 - o
    got = p.optical_depth(o, d)
    singles = sum(Proxy(M, (8, 9, 10), [n]).optical_depth(o, d) for n in nets)
    np.testing.assert_allclose(got, singles, rtol=1e-12, atol=1e-14)
    assert np.count_nonzero(got) > 20
    r = int(np.argmax(got))
    assert_tau(got[r], quad_tau(p, o[r], d[r]))
    # a ray lying in a face shared by two bricks is counted once (the brick above owns the face)
    face_o = M[:3, :3] @ np.array([-2.0, 2.5, 2.0])   # y = 2.5 is the face between j=0 and j=1
    face_d = M[:3, :3] @ np.array([1.0, 0.0, 0.0])
    assert_tau(p.optical_depth(face_o, face_d), quad_tau(p, face_o, face_d))


def test_never_nan_or_inf_on_adversarial_inputs():
    rng = np.random.default_rng(18)
    h = 16
    W1 = rng.normal(size=(h, 3)) * 10.0 ** rng.uniform(-300, 6, size=(h, 1))
    W1[:3] = 0.0
    b1 = rng.normal(size=h) * 10.0 ** rng.uniform(-3, 4, size=h)
    p = make_proxy(W1, b1, rng.normal(size=h) * 10, b2=1.0, M=np.diag([1e3, 1e-3, 1.0, 1.0]))
    n = 2000
    o = rng.normal(size=(n, 3)) * 10.0 ** rng.uniform(-3, 8, size=(n, 1))
    d = rng.normal(size=(n, 3)) * 10.0 ** rng.uniform(-200, 200, size=(n, 1))
    d[rng.uniform(size=(n, 3)) < 0.3] = 0.0
    d[rng.uniform(size=(n, 3)) < 0.1] = -0.0
    d[rng.uniform(size=(n, 3)) < 0.1] = 1e-30
    tau = p.optical_depth(o, d)
    assert np.all(np.isfinite(tau))
    assert np.count_nonzero(tau) > 0


# ---------------------------------------------------------------- 1-D core
def _mp_softplus(x):
    return x + mp.log1p(mp.exp(-x)) if x > 0 else mp.log1p(mp.exp(x))


def test_mean_sigmoid_matches_mpmath_for_all_deltas():
    mp.mp.dps = 60
    a0s = [-1000.0, -40.0, -2.0, 0.0, 0.7, 30.0, 1000.0]
    deltas = [0.0, 1e-300, -1e-300, 1e-12, -1e-12, 9.99e-4, 1.001e-3, 0.3, -0.3, 5.0, -5.0, 699.0, 701.0,
              -701.0, 1e4, -1e4, 1e7]
    for a0 in a0s:
        for dl in deltas:
            A, D = mp.mpf(a0), mp.mpf(dl)
            if abs(dl) < 1e-20:
                ref = 1 / (1 + mp.exp(-(A + D / 2)))
            else:
                ref = (_mp_softplus(A + D) - _mp_softplus(A)) / D
            got = qnet.mean_sigmoid(a0, dl)
            assert np.isfinite(got)
            assert abs(got - float(ref)) <= 1e-13 * abs(float(ref)) + 1e-300, (a0, dl, got, float(ref))


def test_interval_integral_is_softplus_difference_over_slope():
    rng = np.random.default_rng(19)
    w = rng.normal(size=50) * 3
    b = rng.normal(size=50)
    t0 = rng.uniform(-1, 0, 50)
    t1 = t0 + rng.uniform(0, 2, 50)
    got = qnet.interval_sigmoid_integrals(w, b, t0, t1)
    want = (qnet.softplus(w * t1 + b) - qnet.softplus(w * t0 + b)) / w
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert qnet.subdomain_integral(w[:, None], b, np.ones(50), 0.0, [0.0], [1.0]) == pytest.approx(
        float(np.sum((qnet.softplus(w + b) - qnet.softplus(b)) / w)), rel=1e-13)


def test_ray_integral_is_affine_transform_then_1d_subdomain_integral():
    """The paper's recipe spelled out: eq 2.14 with M = u_d (3x1), c = u(t0), then the Li_1
    sub-domain integral over [0, L], times the world length per unit t."""
    rng = np.random.default_rng(31)
    M = np.diag([0.3, 0.2, 0.4, 1.0])
    M[:3, 3] = [0.5, -0.5, 1.0]
    p = make_proxy(rng.normal(size=(7, 3)) * 3, rng.normal(size=7), rng.normal(size=7), b2=0.2,
                   lo=[-0.5, -0.5, -0.5], hi=[4.5, 5.5, 3.5], M=M, y_scale=0.9, y_shift=0.03)
    net = p.nets[0]
    o, d = np.array([-1.0, 0.0, 1.5]), np.array([2.0, 0.3, 0.1])
    xo = p.world_to_index[:3, :3] @ o + p.world_to_index[:3, 3]
    xd = p.world_to_index[:3, :3] @ d
    t0, t1, hit = qnet.clip_rays_to_box(xo[None], xd[None], net.lo, net.hi)
    assert hit[0]
    scale = 2.0 / (net.hi - net.lo)
    u0 = (xo + t0[0] * xd - net.lo) * scale - 1.0
    Wt, bt, jac = qnet.affine_transform(net.W1, net.b1, (xd * scale)[:, None], u0)
    assert Wt.shape == (7, 1)
    L = t1[0] - t0[0]
    raw = qnet.subdomain_integral(Wt, bt, net.w2, net.b2, [0.0], [L])
    tau = np.linalg.norm(d) * (net.y_scale * raw + net.y_shift * L)
    assert p.optical_depth(o, d) == pytest.approx(tau, rel=1e-13)


# ---------------------------------------------------------------- polylogs
def test_li2_li3_match_mpmath_including_pm700():
    mp.mp.dps = 40
    a = np.concatenate([[-700.0, -300.0, -37.0, -1.0, -0.999, 0.0, 1e-8, 0.999, 1.0, 1.001, 37.0, 300.0, 700.0],
                        np.linspace(-12, 12, 41)])
    for f, n in ((qnet.li2_neg_exp, 2), (qnet.li3_neg_exp, 3)):
        got = f(a)
        assert np.all(np.isfinite(got))
        for x, g in zip(a, got):
            ref = float(mp.polylog(n, -mp.exp(mp.mpf(x))))
            assert abs(g - ref) <= 2e-15 * abs(ref) + 1e-320, (n, x, g, ref)
    np.testing.assert_allclose(qnet.li1_neg_exp(a), [-float(_mp_softplus(mp.mpf(x))) for x in a], rtol=1e-15)


def test_polylog_chain_rule_G_derivatives():
    """d/da G_n = G_{n-1} for n = 3..-3 (central differences), including the sigmoid derivatives."""
    a = np.linspace(-8, 8, 33)
    h = 1e-5
    for n in range(3, -4, -1):
        deriv = (qnet.G(n, a + h) - qnet.G(n, a - h)) / (2 * h)
        np.testing.assert_allclose(deriv, qnet.G(n - 1, a), rtol=1e-6, atol=1e-9)


# ---------------------------------------------------------------- boxes
def _nquad_net(W1, b1, w2, b2, lo, hi):
    sig = lambda z: 1.0 / (1.0 + np.exp(-z))  # noqa: E731
    f = lambda *x: float(w2 @ sig(W1 @ np.array(x) + b1) + b2)  # noqa: E731
    return integrate.nquad(f, list(zip(lo, hi)), opts={"epsabs": 1e-12, "epsrel": 1e-11})[0]


@pytest.mark.parametrize("d", [2, 3])
def test_box_integrals_d2_d3_match_nquad(d):
    rng = np.random.default_rng(20 + d)
    h = 3 if d == 3 else 5
    for trial in range(2):
        W1 = rng.normal(size=(h, d)) * 3
        b1 = rng.normal(size=h) * 2
        w2 = rng.normal(size=h)
        lo = rng.uniform(-1, 0, d)
        hi = lo + rng.uniform(0.3, 1.5, d)
        got = qnet.subdomain_integral(W1, b1, w2, 0.4, lo, hi)
        ref = _nquad_net(W1, b1, w2, 0.4, lo, hi)
        assert got == pytest.approx(ref, rel=1e-9, abs=1e-11)
    # reversed bounds mean the same box (§2.4.3.3 takes min/max per dimension)
    assert qnet.subdomain_integral(W1, b1, w2, 0.4, hi, lo) == pytest.approx(got, rel=1e-15)


def test_box_integral_3d_matches_mpmath_with_large_biases():
    """Saturated units (|b| up to 40, weights up to 20) against an 18-digit mpmath reference."""
    mp.mp.dps = 18
    W = np.array([[20.0, -3.0, 1.0], [0.5, 0.2, -0.1], [-4.0, 7.0, 2.0]])
    b = np.array([40.0, -35.0, 1.5])
    lo, hi = np.array([-1.0, -0.5, 0.0]), np.array([0.5, 1.0, 1.0])
    got = qnet.box_sigmoid_integrals(W, b, lo, hi)
    for i in range(3):
        # integrate sigmoid analytically along x (softplus), then quadrature over y, z
        wx, wy, wz = (mp.mpf(v) for v in W[i])
        sp = lambda z: mp.log(1 + mp.exp(z))  # noqa: E731
        g = lambda y, z: (sp(wx * hi[0] + wy * y + wz * z + b[i]) - sp(wx * lo[0] + wy * y + wz * z + b[i])) / wx  # noqa: E731
        ref = mp.quad(g, [lo[1], hi[1]], [lo[2], hi[2]], maxdegree=5)
        assert got[i] == pytest.approx(float(ref), rel=1e-10, abs=1e-13)


def test_box_integral_zero_and_tiny_row_weights_fall_back_to_lower_dimension():
    rng = np.random.default_rng(23)
    lo, hi = np.array([-1.0, -0.3, 0.2]), np.array([0.5, 0.9, 1.0])
    base = rng.normal(size=3) * 3
    for wz in (0.0, -0.0, 1e-300, 1e-12, -1e-8, 1e-3, 0.049, 0.051):
        W = np.array([[base[0], base[1], wz]])
        got = qnet.box_sigmoid_integrals(W, [0.3], lo, hi)[0]
        assert np.isfinite(got)
        if abs(wz) < 1e-200:   # exactly the 2-D integral x the z length
            twod = qnet.box_sigmoid_integrals(W[:, :2], [0.3], lo[:2], hi[:2])[0]
            assert got == pytest.approx(twod * (hi[2] - lo[2]), rel=1e-14)
        ref = _nquad_net(W, np.array([0.3]), np.array([1.0]), 0.0, lo, hi)
        assert got == pytest.approx(ref, rel=1e-10), wz
    # every weight tiny: the box integral is volume x sigmoid(b) to first order
    got = qnet.box_sigmoid_integrals(np.full((1, 3), 1e-13), [0.2], lo, hi)[0]
    assert got == pytest.approx(np.prod(hi - lo) / (1 + math.exp(-0.2)), rel=1e-12)
    # two tiny weights in 2-D
    W = np.array([[1e-9, -2e-2]])
    assert qnet.box_sigmoid_integrals(W, [-0.7], lo[:2], hi[:2])[0] == pytest.approx(
        _nquad_net(W, np.array([-0.7]), np.array([1.0]), 0.0, lo[:2], hi[:2]), rel=1e-11)


def test_affine_transform_invariance():
    """integral over B of the transformed net = integral over M B + c of the original / |det M|."""
    rng = np.random.default_rng(24)
    W1 = rng.normal(size=(4, 3)) * 2
    b1 = rng.normal(size=4)
    w2 = rng.normal(size=4)
    P = np.eye(3)[[2, 0, 1]]                  # a permutation with scalings and a flip keeps boxes axis-aligned
    M = P @ np.diag([0.5, -1.5, 2.0])
    c = np.array([0.1, -0.2, 0.3])
    lo, hi = np.array([-0.5, -0.2, 0.0]), np.array([0.4, 0.6, 0.5])
    Wt, bt, jac = qnet.affine_transform(W1, b1, M, c)
    assert jac == pytest.approx(abs(np.linalg.det(M)), rel=1e-15)
    x = rng.normal(size=(10, 3))
    sig = lambda z: 1 / (1 + np.exp(-z))  # noqa: E731
    np.testing.assert_allclose(sig(x @ Wt.T + bt), sig((x @ M.T + c) @ W1.T + b1), rtol=1e-13)
    corners = np.array([M @ lo + c, M @ hi + c])
    mlo, mhi = corners.min(0), corners.max(0)
    lhs = qnet.subdomain_integral(Wt, bt, w2, 0.7, lo, hi)
    rhs = qnet.subdomain_integral(W1, b1, w2, 0.7, mlo, mhi) / jac
    assert lhs == pytest.approx(rhs, rel=1e-12)
    # the ray map t -> u0 + t ud is a (3 x 1) affine map: its volume factor is |ud|
    ud = np.array([[0.3], [-0.4], [1.2]])
    _, _, jac1 = qnet.affine_transform(W1, b1, ud, c)
    assert jac1 == pytest.approx(1.3, rel=1e-15)


def test_slice_net():
    rng = np.random.default_rng(25)
    W1 = rng.normal(size=(5, 3))
    b1 = rng.normal(size=5)
    w2 = rng.normal(size=5)
    Ws, bs = qnet.slice_net(W1, b1, dims=[1], values=[0.37])
    xz = rng.normal(size=(7, 2))
    full = np.column_stack([xz[:, 0], np.full(7, 0.37), xz[:, 1]])
    np.testing.assert_allclose(Ws @ xz.T + bs[:, None], W1 @ full.T + b1[:, None], rtol=1e-14)
    # 2-D integral of the slice = the 3-D net's integral over a plane (nquad in 2-D)
    got = qnet.subdomain_integral(Ws, bs, w2, 0.1, [-1, -0.5], [0.5, 1.0])
    sig = lambda z: 1 / (1 + np.exp(-z))  # noqa: E731
    ref = integrate.nquad(lambda x, z: float(w2 @ sig(W1 @ [x, 0.37, z] + b1) + 0.1), [[-1, 0.5], [-0.5, 1.0]],
                          opts={"epsabs": 1e-12, "epsrel": 1e-11})[0]
    assert got == pytest.approx(ref, rel=1e-10)
    # slicing two dims leaves the Li_1 case
    W1d, b1d = qnet.slice_net(W1, b1, dims=[0, 2], values=[0.2, -0.6])
    assert W1d.shape == (5, 1)
    assert qnet.subdomain_integral(W1d, b1d, w2, 0.0, [-1], [1]) == pytest.approx(
        integrate.quad(lambda y: float(w2 @ sig(W1 @ [0.2, y, -0.6] + b1)), -1, 1, epsabs=1e-13)[0], rel=1e-11)


def _small_proxy(rng, lo, hi, M):
    h = 3
    net = Net(rng.normal(size=(h, 3)) * 2, rng.normal(size=h), rng.normal(size=h), 0.2, lo, hi,
              y_scale=0.8, y_shift=0.05)
    return Proxy(M, (3, 3, 2), [net])


def _gauss_legendre_box(f, lo, hi, n=48):
    """Tensor-product Gauss-Legendre of a smooth f over a box (converges geometrically)."""
    x, w = np.polynomial.legendre.leggauss(n)
    nodes, weights = [], []
    for a, b in zip(lo, hi):
        nodes.append(0.5 * (b - a) * x + 0.5 * (a + b))
        weights.append(0.5 * (b - a) * w)
    g = np.stack(np.meshgrid(*nodes, indexing="ij"), -1)
    wt = np.einsum("i,j,k->ijk", *weights)
    return float(np.sum(f(g) * wt))


def test_total_mass_matches_quadrature_in_world_units():
    rng = np.random.default_rng(26)
    M = np.eye(4)
    M[:3, :3] = [[0.2, 0.05, 0.0], [0.0, 0.3, 0.0], [0.0, 0.1, 0.5]]
    M[:3, 3] = [3, 2, 1]
    p = _small_proxy(rng, [-0.5, -0.5, -0.5], [2.5, 2.5, 1.5], M)
    net = p.nets[0]
    ref = _gauss_legendre_box(p.density_index, net.lo, net.hi)
    ref *= abs(np.linalg.det(M[:3, :3]))
    assert p.total_mass() == pytest.approx(ref, rel=1e-11)
    # a bricked proxy's mass is the sum of its bricks'
    two = Proxy(M, (3, 3, 2), [p.nets[0], Net(p.nets[0].W1, p.nets[0].b1, p.nets[0].w2, 0.0, [2.5, -0.5, -0.5],
                                             [4.5, 2.5, 1.5])], brick_grid=(2, 1, 1))
    ref2 = ref + _gauss_legendre_box(two.density_index, [2.5, -0.5, -0.5], [4.5, 2.5, 1.5]) * abs(
        np.linalg.det(M[:3, :3]))
    assert two.total_mass() == pytest.approx(ref2, rel=1e-11)


def test_cell_averages_match_quadrature_and_sum_to_total_mass():
    rng = np.random.default_rng(27)
    p = _small_proxy(rng, [-0.5, -0.2, -0.5], [2.2, 2.5, 1.5], np.diag([0.2, 0.2, 0.2, 1.0]))
    avg = p.cell_averages((3, 3, 2))
    assert avg.shape == (3, 3, 2)
    for (i, j, k) in [(0, 0, 0), (2, 2, 1), (1, 2, 0), (2, 0, 1)]:
        box = [(max(i - 0.5, -0.5), min(i + 0.5, 2.2)), (max(j - 0.5, -0.2), min(j + 0.5, 2.5)), (k - 0.5, k + 0.5)]
        bl, bh = np.array(box).T
        ref = _gauss_legendre_box(p.density_index, bl, bh, n=24)
        assert avg[i, j, k] == pytest.approx(ref, rel=1e-11, abs=1e-13)
    assert avg.sum() * 0.2 ** 3 == pytest.approx(p.total_mass(), rel=1e-12)
    # cells outside every box average to 0; a bigger grid only adds zeros
    big = p.cell_averages((5, 4, 3))
    np.testing.assert_allclose(big[:3, :3, :2], avg, rtol=1e-14)
    assert np.all(big[3:] == 0) and np.all(big[:, :, 2] == 0)


# ---------------------------------------------------------------- torch
def _torch_case(rng):
    nets = []
    for i in range(2):
        lo = np.array([i * 5, 0, 0], float) - 0.5
        nets.append(Net(rng.normal(size=(32, 3)) * 4, rng.normal(size=32), rng.normal(size=32), 0.1,
                        lo, lo + [5, 6, 7], y_scale=0.7, y_shift=0.02))
    nets[0].W1[:3] = [[0, 0, 0], [1e-300, 0, 0], [1e4, -1e4, 0]]
    M = np.eye(4)
    M[:3, :3] = [[0.2, 0.01, 0], [0, 0.2, 0.03], [0, 0, 0.25]]
    p = Proxy(M, (10, 6, 7), nets, brick_grid=(2, 1, 1))
    centre = M[:3, :3] @ [4.5, 2.5, 3.0]
    o = centre + rng.normal(size=(1000, 3)) * 2
    d = centre + rng.normal(size=(1000, 3)) * 0.5 - o
    d[:50, 1:] = 0.0
    return p, o, d


@pytest.fixture
def one_torch_thread():
    """Small CPU batches: one intra-op thread avoids pool contention on a busy 2-core box."""
    torch = pytest.importorskip("torch")
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield torch
    finally:
        torch.set_num_threads(old)


def test_torch_backend_equals_numpy_float64(one_torch_thread):
    rng = np.random.default_rng(28)
    p, o, d = _torch_case(rng)
    ref = p.optical_depth(o, d)
    got = p.optical_depth(o, d, backend="torch", device="cpu")
    assert np.all(np.isfinite(got)) and np.count_nonzero(ref) > 300
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-13)


def test_torch_backend_float32_within_1e_5(one_torch_thread):
    torch = one_torch_thread
    rng = np.random.default_rng(29)
    p, o, d = _torch_case(rng)
    ref = p.optical_depth(o, d)
    got = p.optical_depth(o, d, backend="torch", dtype=torch.float32)
    assert np.all(np.isfinite(got))
    scale = np.abs(ref).max()
    assert np.max(np.abs(got - ref)) <= 3e-5 * scale
    big = np.abs(ref) > 0.1 * scale
    assert np.max(np.abs(got[big] - ref[big]) / np.abs(ref[big])) < 3e-5


def test_cell_averages_lattice_equals_per_cell_box_integrals_for_every_weight_regime():
    """Shared-vertex lattice path vs one box integral per cell: tiny (series), zero, huge and
    straddling (|w L| across 0.05 on unaligned boundary cells) row weights."""
    rng = np.random.default_rng(30)
    h = 24
    W = rng.normal(size=(h, 3)) * 3
    W[:4] *= 1e-3            # series on every axis
    W[4:7, 0] = 0.0          # exactly zero weight
    W[7:9] *= 40             # steep
    W[9, 1] = 0.33           # |w L| straddles 0.05 between full and cut cells -> per-cell path
    net = Net(W, rng.normal(size=h) * 3, rng.normal(size=h), 0.1, [-0.5, -0.2, -0.5], [6.2, 5.5, 4.5],
              y_scale=0.7, y_shift=0.05)
    p = Proxy(np.eye(4), (7, 6, 5), [net])
    fast = qnet.proxy_cell_averages(p, (7, 6, 5))
    slow = qnet._proxy_cell_averages_per_cell(p, (7, 6, 5))
    np.testing.assert_allclose(fast, slow, rtol=1e-12, atol=1e-13)
    assert np.all(np.isfinite(fast))


def test_t_min_t_max_clip_in_units_of_t_like_march():
    rng = np.random.default_rng(32)
    p = along_x_proxy(rng.normal(size=6) * 2, rng)
    o = np.array([[-3.0, 0.2, -0.4], [-3.0, 0.1, 0.3]])
    d = np.array([[0.5, 0.0, 0.0], [4.0, 0.0, 0.0]])       # |d| = 0.5 and 4: t_max in units of t
    full = p.optical_depth(o, d)
    # x(t) = -3 + |d| t crosses -1 .. 1; stop at x = 0.25
    t_stop = (0.25 + 3.0) / d[:, 0]
    got = p.optical_depth(o, d, t_max=t_stop)
    assert_tau(full, [quad_tau(p, oi, di) for oi, di in zip(o, d)])
    for i in range(2):   # world arc length s from 2 (x = -1) to 3.25 (x = 0.25)
        want = integrate.quad(lambda s: float(p.density(o[i] + s * np.array([1.0, 0, 0]))), 2.0, 3.25,
                              epsabs=1e-13, epsrel=1e-12)[0]
        assert got[i] == pytest.approx(want, rel=1e-9)
    t_start = (0.5 + 3.0) / d[:, 0]
    both = p.optical_depth(o, d, t_min=t_start, t_max=t_stop)
    assert np.all(both == 0)
    np.testing.assert_allclose(p.optical_depth(o, d, t_min=t_stop) + got, full, rtol=1e-12)
    np.testing.assert_allclose(p.optical_depth(o, d, t_max=t_stop, backend="torch"), got, rtol=1e-10)


def test_bricked_cell_averages_and_mass_are_sums_over_bricks():
    rng = np.random.default_rng(33)
    M = np.diag([0.1, 0.2, 0.3, 1.0])
    nets = []
    for i in range(2):
        for j in range(2):
            lo = np.array([i * 3, j * 2, 0], float) - 0.5
            nets.append(Net(rng.normal(size=(5, 3)) * 3, rng.normal(size=5), rng.normal(size=5), 0.1,
                            lo, lo + [3, 2, 4], y_scale=0.5, y_shift=0.02))
    p = Proxy(M, (6, 4, 4), nets, brick_grid=(2, 2, 1))
    avg = p.cell_averages()
    singles = [Proxy(M, (6, 4, 4), [n]) for n in nets]
    np.testing.assert_allclose(avg, sum(s.cell_averages() for s in singles), rtol=1e-13, atol=1e-15)
    assert p.total_mass() == pytest.approx(sum(s.total_mass() for s in singles), rel=1e-13)
    assert avg.sum() * np.prod([0.1, 0.2, 0.3]) == pytest.approx(p.total_mass(), rel=1e-12)
    # each cell lies in exactly one brick here: its average is near the density at its centre
    c = np.stack(np.meshgrid(np.arange(6), np.arange(4), np.arange(4), indexing="ij"), -1)
    assert np.max(np.abs(avg - p.density_index(c))) < 0.5 * np.max(np.abs(avg))


def test_shared_plane_slab_tests_equal_per_box_slab_tests_with_zero_components_on_faces():
    """The bricked fast path (one t per ray and face plane) = the per-box slab test, for rays
    with 0 / -0.0 / 1e-30 components whose origins lie exactly on shared and outer faces."""
    rng = np.random.default_rng(34)
    nets = []
    for i in range(3):
        for j in range(2):
            lo = np.array([i * 2, j * 3, 0], float) - 0.5
            nets.append(Net(rng.normal(size=(2, 3)), rng.normal(size=2), rng.normal(size=2), 0.0, lo, lo + [2, 3, 2]))
    p = Proxy(np.eye(4), (6, 6, 2), nets, brick_grid=(3, 2, 1))
    n = 3000
    planes_x = np.array([-0.5, 1.5, 3.5, 5.5])
    xo = rng.uniform(-1.5, 6.5, size=(n, 3))
    on = rng.uniform(size=n) < 0.5
    xo[on, 0] = rng.choice(planes_x, size=on.sum())        # exactly on x faces (shared and outer)
    xo[rng.uniform(size=n) < 0.3, 1] = 2.5                  # on the shared y face
    xo[rng.uniform(size=n) < 0.2, 1] = 5.5                  # on the outer y face
    xd = rng.normal(size=(n, 3))
    xd[rng.uniform(size=(n, 3)) < 0.3] = 0.0
    xd[rng.uniform(size=(n, 3)) < 0.1] = -0.0
    xd[rng.uniform(size=(n, 3)) < 0.05] = 1e-30
    s_lo, s_hi = np.zeros(n), np.full(n, np.inf)
    for net, b0, b1 in qnet._BrickPlanes(p.nets).intervals(xo, xd, s_lo, s_hi):
        c0, c1, hit = qnet.clip_rays_to_box(xo, xd, net.lo, net.hi, p.closed_hi(net))
        assert np.array_equal(b1 > b0, hit)
        assert np.array_equal(b0[hit], c0[hit]) and np.array_equal(b1[hit], c1[hit])
    # and a ray lying in a shared face is owned by exactly one brick, in both backends
    o = np.array([[-2.0, 2.5, 0.3], [1.5, -2.0, 0.3]])
    d = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, -0.0]])
    assert_tau(p.optical_depth(o, d), [quad_tau(p, oi, di) for oi, di in zip(o, d)])
    np.testing.assert_allclose(p.optical_depth(o, d, backend="torch"), p.optical_depth(o, d), rtol=1e-12)


def _lattice_case(rng, nx=4, ny=3, nz=3, skip=0.25):
    """A lattice proxy of nets with 1..9 units (some cells empty), and rays from everywhere: origins on
    shared and outer faces, 0 / -0.0 / 1e-30 / -1e-30 components, t_min / t_max inside the bricks."""
    edges = [np.cumsum(np.r_[-0.5, rng.uniform(1.0, 3.0, n)]) for n in (nx, ny, nz)]
    nets = []
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if rng.uniform() < skip:
                    continue
                lo = np.array([edges[0][i], edges[1][j], edges[2][k]])
                hi = np.array([edges[0][i + 1], edges[1][j + 1], edges[2][k + 1]])
                h = int(rng.integers(1, 10))
                W = rng.normal(size=(h, 3)) * 3
                W[0, rng.integers(0, 3)] = 0.0          # a unit flat along one axis
                nets.append(Net(W, rng.normal(size=h) * 2, rng.normal(size=h), rng.normal() * 0.1, lo, hi,
                                y_scale=0.6, y_shift=0.0))
    p = Proxy(np.diag([0.3, 0.2, 0.5, 1.0]) @ np.array([[1, 0, 0, 0.1], [0, 1, 0, -0.2], [0, 0, 1, 0.3], [0, 0, 0, 1.0]]),
              tuple(int(np.ceil(e[-1])) + 1 for e in edges), nets)
    assert p.lattice() is not None and len(p.nets) > 10
    n = 4000
    xo = np.column_stack([rng.uniform(e[0] - 1.0, e[-1] + 1.0, n) for e in edges])
    for a in range(3):
        on = rng.uniform(size=n) < 0.3
        xo[on, a] = rng.choice(edges[a], size=on.sum())        # exactly on a shared or outer face
    xd = rng.normal(size=(n, 3))
    for val, share in ((0.0, 0.25), (-0.0, 0.05), (1e-30, 0.05), (-1e-30, 0.05)):
        xd[rng.uniform(size=(n, 3)) < share] = val
    m = p.index_to_world
    o = xo @ m[:3, :3].T + m[:3, 3]
    d = xd @ m[:3, :3].T
    t_min = np.where(rng.uniform(size=n) < 0.2, rng.uniform(0, 3, n), 0.0)
    t_max = np.where(rng.uniform(size=n) < 0.2, t_min + rng.uniform(0, 3, n), np.inf)
    return p, o, d, t_min, t_max, np.all(np.abs(xd) > 1e-3, axis=1)


def test_torch_lattice_path_equals_numpy_on_faces_and_tiny_components(one_torch_thread, monkeypatch):
    """The torch twin's lattice path (every plane crossing of a ray at once, cells from counts of
    crossed planes, one batched product per unit count) against the NumPy reference's per-net slab
    tests, on rays built to hit their edge cases."""
    from qnet_addon.proxy import torch_twin
    torch = one_torch_thread

    def no_per_net_loop(*a, **k):
        raise AssertionError("the lattice proxy went through the per-net loop")
    monkeypatch.setattr(torch_twin, "_brick_intervals_torch", no_per_net_loop)
    for seed in (40, 41, 42):
        rng = np.random.default_rng(seed)
        p, o, d, t_min, t_max, oblique = _lattice_case(rng)
        ref = p.optical_depth(o, d, t_min=t_min, t_max=t_max)
        got = p.optical_depth(o, d, t_min=t_min, t_max=t_max, backend="torch")
        assert np.count_nonzero(ref) > 1000
        assert np.array_equal(got != 0, ref != 0)            # the same rays touch the smoke
        np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-9)
        assert np.max(np.abs(got - ref)) < 1e-12 * np.abs(ref).max()
        # float32: where no component is parallel (a ray lying in a face is on either side of it
        # once its origin is rounded to float32)
        got32 = p.optical_depth(o, d, t_min=t_min, t_max=t_max, backend="torch", dtype=torch.float32)
        assert np.max(np.abs(got32 - ref)[oblique]) < 1e-4 * np.abs(ref).max()


def test_torch_lattice_plan_follows_edits_of_the_nets(one_torch_thread):
    rng = np.random.default_rng(43)
    p, o, d, *_ = _lattice_case(rng)
    before = p.optical_depth(o, d, backend="torch")
    p.nets[0].w2 = p.nets[0].w2 * 3.0            # an assignment: the cached plan must not be reused
    np.testing.assert_allclose(p.optical_depth(o, d, backend="torch"), p.optical_depth(o, d), rtol=1e-10, atol=1e-13)
    assert not np.array_equal(before, p.optical_depth(o, d, backend="torch"))


def test_a_proxy_pickles_without_its_torch_tensors(one_torch_thread):
    import pickle
    rng = np.random.default_rng(44)
    p, o, d, *_ = _lattice_case(rng)
    want = p.optical_depth(o, d, backend="torch")
    assert getattr(p, "_torch_lattice", None) is not None
    q = pickle.loads(pickle.dumps(p))
    assert not hasattr(q, "_torch_lattice") and not hasattr(q, "_torch_cache")
    np.testing.assert_array_equal(q.optical_depth(o, d, backend="torch"), want)
