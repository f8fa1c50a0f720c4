"""The compiled closed-form kernel (``Proxy.optical_depth(backend="numba")``).

* Its batch formula for the mean sigmoid against mpmath (the stated error bound).
* Whole proxies against the float64 NumPy reference, to 1e-6 relative or 1e-9
  absolute (whichever is larger), on random and adversarial proxies and rays:
  empty bricks, bricks of different sizes and unit counts, rays along brick
  faces and edges, grazing rays, rays starting inside, t_min/t_max clips,
  zero-length segments, huge and tiny weights.
* Every ray test of the stability suite (tests/test_qnet_closed_form.py), rerun
  here with the numba backend as the default: the same hard cases against
  quadrature, with the same bound.
* The unit queue shared by many rays: flushes inside a batch, rays with more
  units than the queue, lanes flagged for the reference formulas next to
  ordinary lanes of other rays (a ray's bits never depend on its neighbours).
"""
import functools
import inspect

import mpmath as mp
import numpy as np
import pytest

from qnet_addon.proxy import Net, Proxy
from qnet_addon.proxy import closed_form as qnet
from qnet_addon.proxy import kernel_numba
from tests import test_qnet_closed_form as suite

pytestmark = pytest.mark.skipif(not kernel_numba.available(), reason="numba does not import here")

REL, ABS = 1e-6, 1e-9


def assert_close_to_reference(got, ref):
    got = np.asarray(got)
    assert np.all(np.isfinite(got))
    tol = np.maximum(REL * np.abs(ref), ABS)
    bad = np.abs(got - ref) > tol
    assert not bad.any(), f"numba {got[bad][:5]} vs numpy {ref[bad][:5]}"


# ------------------------------------------------------------ the stability suite, rerun
@pytest.fixture(autouse=True)
def numba_is_the_default_backend(monkeypatch):
    """Inside this module ``proxy.optical_depth(...)`` without a backend runs the kernel."""
    monkeypatch.setattr(Proxy, "optical_depth", functools.partialmethod(Proxy.optical_depth, backend="numba"))


_SUITE_RAY_TESTS = sorted(name for name, f in vars(suite).items()
                          if name.startswith("test_") and callable(f)
                          and any(w in inspect.getsource(f) for w in ("optical_depth", "check_rays")))
for _name in _SUITE_RAY_TESTS:       # collected here, so the fixture above applies to them
    globals()[_name] = getattr(suite, _name)
for _name, _f in vars(suite).items():  # and the suite's own fixtures they ask for
    if hasattr(_f, "_fixture_function_marker") and _name not in globals():
        globals()[_name] = _f


def test_the_rerun_covers_the_hard_cases_of_the_stability_suite():
    for name in ("test_slope_exactly_zero", "test_slope_1e_300", "test_slope_1e4", "test_bias_1e3_no_overflow",
                 "test_preactivation_1e7_huge_delta", "test_t_range_1e_9_ray_starts_inside_near_far_face",
                 "test_rays_graze_edges_and_lie_in_faces", "test_direction_components_zero_signed_zero_and_1e_30",
                 "test_bricked_proxy_equals_sum_over_bricks", "test_never_nan_or_inf_on_adversarial_inputs",
                 "test_t_min_t_max_clip_in_units_of_t_like_march"):
        assert name in _SUITE_RAY_TESTS
    rng = np.random.default_rng(0)
    p = suite.along_x_proxy(rng.normal(size=6), rng)
    assert np.array_equal(p.optical_depth(suite.X_RAYS_O, suite.X_RAYS_D),
                          kernel_numba.proxy_optical_depth_numba(p, suite.X_RAYS_O, suite.X_RAYS_D))


# ------------------------------------------------------------ the batch formula
def _mp_mean_sigmoid(a0, delta):
    """(softplus(a0 + delta) - softplus(a0)) / delta with enough digits for the cancellation."""
    if delta == 0:
        with mp.workdps(40):
            return 1 / (1 + mp.exp(-mp.mpf(a0)))
    digits = 40 + max(0, int(np.log10(max(abs(a0), 1.0) / abs(delta))))
    with mp.workdps(digits):
        a0, delta = mp.mpf(a0), mp.mpf(delta)
        sp = (lambda x: x + mp.log1p(mp.exp(-x)) if x > 0 else mp.log1p(mp.exp(x)))
        return (sp(a0 + delta) - sp(a0)) / delta


def test_batch_mean_sigmoid_matches_mpmath_to_its_error_bound():
    """The polynomial exp/expm1/log1p formula, every regime: |delta| from 0 to 1e7, a0 to +-1e6."""
    rng = np.random.default_rng(1)
    n = 3000
    a0 = rng.normal(size=n) * 10.0 ** rng.uniform(-3, 6, n)      # fitted nets reach |a| ~ 1e6
    delta = rng.choice([-1, 1], n) * 10.0 ** rng.uniform(-300, 7, n)
    delta[:20] = 0.0
    delta[20:40] = rng.uniform(-1e-3, 1e-3, 20)           # around the reference's series switch
    delta[40:60] = rng.choice([-1, 1], 20) * rng.uniform(39, 41, 20)     # around the wide-form switch
    a0[60:80] = -rng.uniform(590, 610, 20)                 # around the other one
    delta[80:100] = rng.choice([-1, 1], 20) * rng.uniform(690, 710, 20)  # around the reference's switches
    a0[100:120] = -rng.uniform(660, 680, 20)
    a0[120:200] = rng.uniform(-60, 60, 80)                 # wide steps that the box cuts anywhere
    delta[120:200] = rng.choice([-1, 1], 80) * 10.0 ** rng.uniform(1.5, 5, 80)
    got = kernel_numba.mean_sigmoid_batch(a0, delta)
    want = np.array([float(_mp_mean_sigmoid(a, d)) for a, d in zip(a0, delta)])
    rel = np.abs(got - want) / np.maximum(np.abs(want), 1e-300)
    # The bound: 1e-14, plus the conditioning of the input itself (rounding a_lo = a0 + min(delta, 0)
    # moves exp(a_lo) by |a_lo| ulp, in any float64 implementation, the reference's included).
    # Results below e^-600 only need to be tiny: an absolute error < 1e-250 per unit can never
    # show in a tau (the bound there is 1e-9 absolute).
    bound = 1e-14 + 2.3e-16 * np.abs(a0 + np.minimum(delta, 0.0))
    ok = (rel < bound) | (np.abs(got - want) < 1e-250)
    assert np.all(ok), (a0[~ok][:3], delta[~ok][:3], rel[~ok][:3])
    assert np.max(rel[np.abs(a0) < 1]) < 1e-14
    ref = qnet.mean_sigmoid(a0, delta)                     # the NumPy reference agrees to the same bound
    assert np.all(np.abs(got - ref) <= 2 * bound * np.abs(want) + 1e-250)


# ------------------------------------------------------------ proxies against the reference
def _bricked_proxy(rng, grid=(3, 4, 2), empty=0.3, hidden=(1, 12), weight_scale=3.0, M=None):
    """A brick grid with uneven brick sizes, some bricks empty, and a different unit count per brick."""
    edges = [np.concatenate([[-0.5], -0.5 + np.cumsum(rng.uniform(2, 9, g))]) for g in grid]
    nets = []
    for i in range(grid[0]):
        for j in range(grid[1]):
            for k in range(grid[2]):
                if rng.uniform() < empty:
                    continue
                h = int(rng.integers(hidden[0], hidden[1] + 1))
                lo = np.array([edges[0][i], edges[1][j], edges[2][k]])
                hi = np.array([edges[0][i + 1], edges[1][j + 1], edges[2][k + 1]])
                nets.append(Net(rng.normal(size=(h, 3)) * weight_scale, rng.normal(size=h) * 2,
                                rng.normal(size=h), rng.normal() * 0.1, lo, hi,
                                y_scale=rng.uniform(0.2, 2), y_shift=rng.normal() * 0.05))
    if M is None:
        M = np.eye(4)
        M[:3, :3] = rng.normal(size=(3, 3)) * 0.05 + np.diag(rng.uniform(0.1, 0.3, 3))
        M[:3, 3] = rng.normal(size=3)
    shape = tuple(int(np.ceil(e[-1] + 0.5)) for e in edges)
    return Proxy(M, shape, nets, brick_grid=grid), edges


def _rays_at(p, rng, n, spread=1.5):
    lo, hi = p.bounds_index()
    M = p.index_to_world
    centre = 0.5 * (lo + hi)
    size = hi - lo
    xo = centre + rng.normal(size=(n, 3)) * size * spread
    target = centre + rng.normal(size=(n, 3)) * size * 0.3
    o = xo @ M[:3, :3].T + M[:3, 3]
    d = (target - xo) @ M[:3, :3].T * rng.uniform(0.01, 10.0, (n, 1))
    return o, d


def _both(p, o, d, **kw):
    return p.optical_depth(o, d, backend="numba", **kw), qnet.proxy_optical_depth(p, o, d, **kw)


def test_random_bricked_proxies_with_empty_bricks_and_uneven_unit_counts():
    rng = np.random.default_rng(2)
    for trial in range(6):
        p, _ = _bricked_proxy(rng)
        o, d = _rays_at(p, rng, 3000)
        got, ref = _both(p, o, d)
        assert np.count_nonzero(ref) > 500
        assert_close_to_reference(got, ref)


def test_single_net_proxy_and_huge_and_tiny_weights():
    rng = np.random.default_rng(3)
    for scale in (1e-9, 1e-3, 1.0, 30.0, 1e3, 1e5):
        p, _ = _bricked_proxy(rng, grid=(2, 2, 2), empty=0.0, weight_scale=scale)
        o, d = _rays_at(p, rng, 1500)
        got, ref = _both(p, o, d)
        assert_close_to_reference(got, ref)
    W1 = rng.normal(size=(9, 3)) * 10.0 ** rng.uniform(-300, 6, (9, 1))
    W1[:2] = 0.0
    net = Net(W1, rng.normal(size=9) * 10.0 ** rng.uniform(-3, 3, 9), rng.normal(size=9), 0.5, [-1, -2, -3], [2, 1, 4])
    p = Proxy(np.diag([0.5, 2.0, 1.0, 1.0]), (3, 3, 7), [net])
    o, d = _rays_at(p, rng, 3000)
    got, ref = _both(p, o, d)
    assert_close_to_reference(got, ref)


def test_rays_along_brick_faces_and_edges_with_zero_and_tiny_components():
    """Origins exactly on shared and outer face planes, directions with 0 / -0.0 / 1e-30 / 1e-301
    components: the lattice DDA must choose the owning brick exactly as the reference's slab tests."""
    rng = np.random.default_rng(4)
    p, edges = _bricked_proxy(rng, grid=(3, 3, 2), empty=0.2, M=np.eye(4))
    n = 6000
    lo, hi = p.bounds_index()
    xo = rng.uniform(lo - 2, hi + 2, size=(n, 3))
    for j in range(3):
        on = rng.uniform(size=n) < 0.5
        xo[on, j] = rng.choice(edges[j], size=on.sum())       # exactly on a plane (edges where several hit)
    xd = rng.normal(size=(n, 3))
    xd[rng.uniform(size=(n, 3)) < 0.35] = 0.0
    xd[rng.uniform(size=(n, 3)) < 0.1] = -0.0
    xd[rng.uniform(size=(n, 3)) < 0.05] = 1e-30
    xd[rng.uniform(size=(n, 3)) < 0.05] = 1e-301
    got, ref = _both(p, xo, xd)
    assert np.count_nonzero(ref) > 1000
    assert_close_to_reference(got, ref)


def test_grazing_rays_and_rays_starting_inside():
    rng = np.random.default_rng(5)
    p, edges = _bricked_proxy(rng, grid=(2, 3, 2), empty=0.0, M=np.eye(4))
    lo, hi = p.bounds_index()
    n = 2000
    # grazing: nearly parallel to a face, just inside / outside / on it
    xo = rng.uniform(lo, hi, size=(n, 3))
    xo[:, 1] = rng.choice([hi[1], hi[1] - 1e-12, hi[1] + 1e-12, edges[1][1], lo[1]], size=n)
    xo[:, 0] = lo[0] - 1.0
    xd = np.column_stack([np.ones(n), rng.normal(size=n) * 1e-9, rng.normal(size=n) * 0.1])
    got, ref = _both(p, xo, xd)
    assert_close_to_reference(got, ref)
    # starting inside, any direction
    xo = rng.uniform(lo, hi, size=(n, 3))
    xd = rng.normal(size=(n, 3))
    got, ref = _both(p, xo, xd)
    assert np.all(ref != 0)
    assert_close_to_reference(got, ref)


def test_t_min_t_max_clips_and_zero_length_segments():
    rng = np.random.default_rng(6)
    p, _ = _bricked_proxy(rng)
    o, d = _rays_at(p, rng, 3000)
    tmin = rng.uniform(-1, 2, 3000)
    tmax = tmin + rng.choice([0.0, 1e-12, 1e-6, 0.1, 1.0, np.inf], 3000)
    tmin[:50] = np.nan
    tmax[50:100] = np.nan
    got, ref = _both(p, o, d, t_min=tmin, t_max=tmax)
    assert_close_to_reference(got, ref)
    assert np.all(got[tmax == tmin] == 0)
    # a scalar clip broadcasts like the reference; a zero direction gives 0
    got, ref = _both(p, o, d, t_min=0.5, t_max=3.0)
    assert_close_to_reference(got, ref)
    assert p.optical_depth(o[0], np.zeros(3), backend="numba") == 0.0


def test_images_broadcast_and_density_multiplier():
    rng = np.random.default_rng(7)
    p, _ = _bricked_proxy(rng)
    o, d = _rays_at(p, rng, 60)
    img = p.optical_depth(o[0], d.reshape(6, 10, 3), density_multiplier=2.5, backend="numba")
    assert img.shape == (6, 10)
    ref = qnet.proxy_optical_depth(p, o[0], d.reshape(6, 10, 3), density_multiplier=2.5)
    assert_close_to_reference(img, ref)
    assert p.optical_depth(o[:0], d[:0], backend="numba").shape == (0,)


def test_every_chunking_gives_the_same_bits():
    """Renders split rays into chunks of any size: the kernel's result for a ray depends on that ray only."""
    rng = np.random.default_rng(8)
    p, _ = _bricked_proxy(rng)
    o, d = _rays_at(p, rng, 1000)
    whole = p.optical_depth(o, d, backend="numba")
    parts = np.concatenate([p.optical_depth(o[s:s + 37], d[s:s + 37], backend="numba") for s in range(0, 1000, 37)])
    assert np.array_equal(whole, parts)


def test_overlapping_boxes_fall_back_to_the_reference_and_new_weights_repack():
    rng = np.random.default_rng(9)
    a = Net(rng.normal(size=(4, 3)), rng.normal(size=4), rng.normal(size=4), 0.1, [-1, -1, -1], [1, 1, 1])
    b = Net(rng.normal(size=(3, 3)), rng.normal(size=3), rng.normal(size=3), 0.2, [0, 0, 0], [2, 2, 2])
    p = Proxy(np.eye(4), (3, 3, 3), [a, b])
    o, d = _rays_at(p, rng, 200)
    assert np.array_equal(p.optical_depth(o, d, backend="numba"), qnet.proxy_optical_depth(p, o, d))
    q, _ = _bricked_proxy(rng)
    o, d = _rays_at(q, rng, 300)
    before = q.optical_depth(o, d, backend="numba")
    q.nets[0].w2 = q.nets[0].w2 * 2.0          # new array: the packed copy is rebuilt
    got, ref = _both(q, o, d)
    assert_close_to_reference(got, ref)
    assert not np.array_equal(got, before)


def test_caches_follow_the_nets_and_stay_out_of_pickles():
    """The packed records and the float count are kept on the proxy, keyed by its nets: a new net
    or a new weight array recomputes them, and a pickled proxy (a render worker's copy) carries
    neither (they hold this process's object identities, and the pack is as big as the weights)."""
    import pickle
    rng = np.random.default_rng(12)
    q, _ = _bricked_proxy(rng, hidden=(1, 20))
    o, d = _rays_at(q, rng, 300)
    before, floats = q.optical_depth(o, d, backend="numba"), q.n_floats()
    assert hasattr(q, "_kernel_pack") and hasattr(q, "_floats_memo")
    w = pickle.loads(pickle.dumps(q))
    assert not hasattr(w, "_kernel_pack") and not hasattr(w, "_floats_memo")
    assert np.array_equal(w.optical_depth(o, d, backend="numba"), before) and w.n_floats() == floats
    n = q.nets[0]
    q.nets[0] = Net(np.vstack([n.W1, n.W1[:1]]), np.append(n.b1, 0.0), np.append(n.w2, 0.5), n.b2, n.lo, n.hi,
                    n.y_scale, n.y_shift)
    assert q.n_floats() == floats + 5
    got, ref = _both(q, o, d)
    assert_close_to_reference(got, ref)
    assert not np.array_equal(got, before)


def test_backend_none_picks_the_kernel_and_unknown_backends_are_refused():
    rng = np.random.default_rng(10)
    p, _ = _bricked_proxy(rng)
    o, d = _rays_at(p, rng, 100)
    assert np.array_equal(p.optical_depth(o, d, backend=None), p.optical_depth(o, d, backend="numba"))
    from qnet_addon.errors import ProxyError
    with pytest.raises(ProxyError, match="numba"):
        p.optical_depth(o, d, backend="fortran")


# ------------------------------------------------------------ the cross-ray unit queue
def test_queue_flushes_and_rays_longer_than_the_queue():
    """Units of many rays share one SIMD loop (kernel_numba._QUEUE per evaluation): rays that
    straddle a flush, and rays whose own units exceed the queue, still get the reference's tau,
    and each ray's bits do not depend on the rays queued with it."""
    rng = np.random.default_rng(11)
    big = kernel_numba._QUEUE // 3 + 5                 # three bricks of these overflow the queue
    p, _ = _bricked_proxy(rng, grid=(4, 3, 3), empty=0.1, hidden=(big - 40, big))
    o, d = _rays_at(p, rng, 700, spread=0.8)
    per_ray = qnet.proxy_optical_depth(p, o, d)
    got = p.optical_depth(o, d, backend="numba")
    assert_close_to_reference(got, per_ray)
    from bench.bench_kernels import work_units
    units = work_units(p, o, d, None, None, per_ray=True)
    assert units.max() > kernel_numba._QUEUE and np.count_nonzero(units) > 300
    for s in (0, 1, 137, 401):
        assert np.array_equal(p.optical_depth(o[s:s + 1], d[s:s + 1], backend="numba"), got[s:s + 1])


def test_flagged_lanes_are_redone_without_touching_the_rays_queued_with_them():
    """Units with a slope of exactly 0 along a ray (D = 0: the batch formula flags them; the
    reference's midpoint series redoes them) sit in the queue next to ordinary units of other
    rays: both kinds match the reference, and a ray alone gives the same bits as in the batch."""
    rng = np.random.default_rng(12)
    h = 24
    W1 = rng.normal(size=(h, 3)) * 3.0
    W1[::3, 0] = 0.0                       # no x dependence: zero slope along x
    net = Net(W1, rng.normal(size=h), rng.normal(size=h), 0.1, [-1, -1, -1], [1, 1, 1])
    p = Proxy(np.eye(4), (2, 2, 2), [net])
    n = 400
    o = np.column_stack([np.full(n, -3.0), rng.uniform(-0.9, 0.9, (n, 2))])
    d = np.tile([1.0, 0.0, 0.0], (n, 1))
    d[1::2] = rng.normal(size=(n // 2, 3))           # every other ray oblique: no flagged lanes
    o[1::2] = -3.0 * d[1::2] / np.linalg.norm(d[1::2], axis=1, keepdims=True)
    got, ref = _both(p, o, d)
    assert np.count_nonzero(ref[::2]) == n // 2 and np.count_nonzero(ref[1::2]) > n // 4
    assert_close_to_reference(got, ref)
    for s in (0, 1, 2, 3, 398, 399):
        assert np.array_equal(p.optical_depth(o[s:s + 1], d[s:s + 1], backend="numba"), got[s:s + 1])


def test_the_unit_loop_flags_exactly_the_lanes_it_cannot_do():
    """kernel_numba._units_eval marks lanes it leaves to the reference formulas (D below 1e-290,
    with a nonzero weight) with NaN and counts them; zero-weight padding lanes give 0, the
    others y_scale w2 L g."""
    rng = np.random.default_rng(13)
    m = 4 * kernel_numba._QPAD
    Q = np.zeros((3, m))
    Q[0] = rng.normal(size=m) * 4
    Q[1] = rng.normal(size=m) * 4
    Q[2] = rng.normal(size=m)
    Q[1, 5::9] = 0.0                       # flagged
    Q[1, 7::11] = 1e-300                   # flagged
    Q[2, 7::22] = 0.0                      # zero weight: padding, not flagged
    V = np.empty(m)
    nbad = kernel_numba._units_eval(Q, V, m, kernel_numba._CONSTS, kernel_numba._ICONSTS)
    flagged = (np.abs(Q[1]) < 1e-290) & (Q[2] != 0)
    assert nbad == flagged.sum() > 10
    assert np.array_equal(np.isnan(V), flagged)
    assert np.all(V[(np.abs(Q[1]) < 1e-290) & (Q[2] == 0)] == 0)
    ok = ~flagged & (Q[2] != 0)
    assert_close_to_reference(V[ok], Q[2, ok] * qnet.mean_sigmoid(Q[0, ok], Q[1, ok]))
