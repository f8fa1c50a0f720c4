"""Closed-form integrals of sigmoid MLPs (Q-Net, dissertation §2.4, eq 2.9-2.15).

A net ``f(u) = w2 . sigmoid(W1 u + b1) + b2`` is integrated exactly with
polylogarithms.  Writing ``G_n(a) = -Li_n(-e^a)`` we have ``G_0 = sigmoid``,
``G_1 = softplus`` and ``d/da G_n = G_{n-1}``, so along one axis

    integral_l^h G_n(w x + c) dx = (G_{n+1}(w h + c) - G_{n+1}(w l + c)) / w,

and over a box the d-fold application gives eq 2.11 (with the box vertices as
the rows of S, signs a_m, and prod(hi - lo) in place of 2^d for sub-domains).

Stability (all real arguments, never NaN/inf):

* ``softplus(a) = max(a, 0) + log1p(exp(-|a|))``; ``sigmoid`` from ``exp(-|a|)``.
* 1-D (the ray integral, Li_1): the integral of sigmoid(a0 + s t) over
  [0, L] is L times the mean value g of the sigmoid over [a0, a0 + delta],
  with ``delta = s L`` computed from the slope directly (never as a1 - a0).
  With ``a_lo = a0 + min(delta, 0)`` the exact identity
  ``softplus(a_lo + |delta|) - softplus(a_lo) = log1p(sigmoid(a_lo) expm1(|delta|))``
  gives ``g = log1p(expm1(|delta|) / (1 + exp(-a_lo))) / |delta|``: no
  cancellation for small delta, no overflow for |delta| <= 700.  For
  |delta| < 1e-3 the midpoint series ``g = s(m) + s''(m) delta^2/24 +
  s''''(m) delta^4/1920`` (m = a0 + delta/2; slopes of 0 or 1e-300 give exactly
  L sigmoid(a0)); for |delta| > 700, or a_lo < -668 where sigmoid(a_lo)
  leaves the normal range, ``(relu(a_hi) - relu(a_lo) + log1p(e^-|a_hi|) -
  log1p(e^-|a_lo|)) / |delta|`` with one of a_lo, a_hi being a0 itself.
* Li_2, Li_3 of -e^a: Taylor series in a about 0 with Dirichlet-eta
  coefficients for |a| <= 1, the defining series in e^a for a < -1, and the
  inversion formulas for a > 1:
  ``Li_2(-e^a) = -pi^2/6 - a^2/2 - Li_2(-e^-a)``,
  ``Li_3(-e^a) = Li_3(-e^-a) - pi^2 a/6 - a^3/6``.
* Box integrals with a row weight w ~ 0 (where dividing by w-tilde would
  cancel catastrophically): along any axis with |w L| < 0.05 the integral is
  the midpoint series ``L sum_k (wL/2)^{2k}/(2k+1)! G_{n-2k}(w m + c)`` (for w = 0
  exactly: length x the lower-dimensional integral); boxes whose centre has
  a positive pre-activation use sigmoid(z) = 1 - sigmoid(-z).

The ray integral reads as the paper's recipe: the affine transform (eq 2.14)
of the net by the ray's parametrisation u(t) = u_o + t u_d gives a 1-D net in
t, whose integral over the clipped sub-domain [t0, t1] (§2.4.3.3) is the Li_1
case above.  It is vectorised over rays (chunks of rays x hidden units);
rays are first clipped to the union box and then to each brick (slab tests
sharing one t per ray and face plane), so rays that miss cost nothing.
Bricks own their lower faces; upper faces are closed only on the union's
outer boundary (the same rule as :meth:`Proxy.density_index`).

Cell averages evaluate the box integrals on the lattice of cell faces so
that neighbouring cells share their vertices' polylog values.
"""
from __future__ import annotations

import math
from fractions import Fraction

import numpy as np

from .. import slab
from ..linalg import matmul3, rowdot, transform_points, transform_vectors

_CHUNK_ELEMENTS = 1 << 15   # rays x hidden units per chunk (256 kB temporaries stay in cache)
_TINY_DELTA = 1e-3          # below: midpoint series of the mean sigmoid
_HUGE_DELTA = 700.0         # above: expm1 would overflow; relu + log1p form
_SERIES_WL = 0.05           # box axes with |w L| below this use the midpoint series
_SERIES_ORDER = 2           # total order k of the series corrections (error ~ (wL/2)^6/5040)

_ZETA3 = 1.2020569031595942853997381615114499907649862923405
_PI2_6 = math.pi ** 2 / 6.0


# --------------------------------------------------------------------------
# Elementary stable functions
# --------------------------------------------------------------------------
def _sigmoid_tails(a):
    """sigmoid(a) from e = exp(-|a|) and r = 1 / (1 + e), with e and r: never overflows, relatively
    accurate in both tails.  The one sigmoid of the NumPy code (nets, closed forms, series)."""
    e = np.exp(-np.abs(a))
    r = 1.0 / (1.0 + e)
    return np.where(a >= 0, r, e * r), e, r


def sigmoid(a):
    """1 / (1 + e^-a), relatively accurate in both tails."""
    return _sigmoid_tails(np.asarray(a, dtype=np.float64))[0]


def softplus(a):
    """log(1 + e^a) = max(a, 0) + log1p(exp(-|a|)); no overflow."""
    a = np.asarray(a, dtype=np.float64)
    return np.maximum(a, 0.0) + np.log1p(np.exp(-np.abs(a)))


def _sig_parts(a):
    """sigmoid(a), p = sigmoid(a) sigmoid(-a), t = tanh(a/2) -- all stable."""
    s, e, r = _sigmoid_tails(a)
    return s, e * r * r, np.tanh(0.5 * a)


# Dirichlet eta at integers: eta(n) for n = 3, 2, 1, 0, -1, -2, ...
def _eta_table(nmax_neg):
    b = [Fraction(1)]                      # Bernoulli numbers B_0..B_m (B_1 = -1/2)
    for m in range(1, nmax_neg + 2):
        b.append(-sum(math.comb(m + 1, j) * b[j] for j in range(m)) / (m + 1))
    eta = {3: 0.75 * _ZETA3, 2: math.pi ** 2 / 12.0, 1: math.log(2.0), 0: 0.5}
    for k in range(1, nmax_neg + 1):       # eta(-k) = (2^{k+1} - 1) B_{k+1} / (k + 1)
        eta[-k] = float((2 ** (k + 1) - 1) * b[k + 1] / (k + 1))
    return eta


_TAYLOR_TERMS = 36
_ETA = _eta_table(_TAYLOR_TERMS + 2)


def _taylor_coeffs(n):
    """G_n(a) = sum_k eta(n - k) a^k / k!  (|a| < pi)."""
    return np.array([_ETA[n - k] / math.factorial(k) for k in range(_TAYLOR_TERMS)])


_COEFFS = {n: _taylor_coeffs(n) for n in (1, 2, 3)}


def _g_nonpos_arg(n, x):
    """G_n(x) for x <= 0, n in {1, 2, 3}."""
    out = np.empty_like(x)
    near = x >= -1.0
    if np.any(near):
        xs = x[near]
        c = _COEFFS[n]
        acc = np.full_like(xs, c[-1])
        for ck in c[-2::-1]:
            acc *= xs
            acc += ck
        out[near] = acc
    # x < -1: y = e^x <= e^-1 and G_n = sum_k (-1)^{k+1} y^k / k^n; the number
    # of terms for 1e-17 relative accuracy falls with |x| (y^K <= e^-39).
    for i, (m, terms) in enumerate(_FAR_BINS):
        upper = _FAR_BINS[i + 1][0] if i + 1 < len(_FAR_BINS) else np.inf
        sel = np.flatnonzero((x < -m) & (x >= -upper))
        if sel.size == 0:
            continue
        y = np.exp(x[sel])
        acc = y.copy()
        yk = y.copy()
        tmp = np.empty_like(y)
        for k in range(2, terms + 1):
            yk *= y
            np.multiply(yk, (1.0 if k % 2 else -1.0) / float(k) ** n, out=tmp)
            acc += tmp
        out[sel] = acc
    return out


_FAR_BINS = ((1.0, 40), (2.0, 21), (4.0, 11), (8.0, 6), (16.0, 4), (40.0, 1))


def G(n, a):
    """G_n(a) = -Li_n(-e^a) for integer -4 <= n <= 3, stable for all real a.

    n = 0 is the sigmoid, n = 1 the softplus, n < 0 the sigmoid's derivatives."""
    a = np.asarray(a, dtype=np.float64)
    if n == 1:
        return softplus(a)
    if n in (2, 3):
        x = -np.abs(a)
        g = _g_nonpos_arg(n, x.reshape(-1)).reshape(a.shape)
        pos = a > 0
        if n == 2:
            return np.where(pos, _PI2_6 + 0.5 * a * a - g, g)
        return np.where(pos, g + _PI2_6 * a + a * a * a / 6.0, g)
    s, p, t = _sig_parts(a)
    if n == 0:
        return s
    if n == -1:
        return p
    if n == -2:
        return -p * t
    if n == -3:
        return p * (1.0 - 6.0 * p)
    if n == -4:
        return -p * t * (1.0 - 12.0 * p)
    raise ValueError(f"G_n is implemented for -4 <= n <= 3, not n = {n}")


def li1_neg_exp(a):
    """Li_1(-e^a) = -softplus(a)."""
    return -softplus(a)


def li2_neg_exp(a):
    """Li_2(-e^a) for any real a (float64)."""
    return -G(2, a)


def li3_neg_exp(a):
    """Li_3(-e^a) for any real a (float64)."""
    return -G(3, a)


# --------------------------------------------------------------------------
# Q-Net operations (§2.4.3)
# --------------------------------------------------------------------------
def affine_transform(W1, b1, M, c):
    """Eq 2.14: the net evaluated at ``M x + c`` is a net in x with
    ``W1~ = W1 M`` and ``b1~ = b1 + W1 c``.

    ``M`` is (d, d') (or batched (..., d, d')), ``c`` (d,) (or (..., d)).
    Returns ``(W1~, b1~, jac)`` with ``jac`` the volume factor of the map:
    |det M| for square M (integral over x of the new net = integral over the
    mapped domain of the old one / |det M|), sqrt(det(M^T M)) otherwise.
    """
    W1 = np.asarray(W1, dtype=np.float64)
    M = np.asarray(M, dtype=np.float64)
    c = np.asarray(c, dtype=np.float64)
    Wt = np.matmul(W1, M)
    bt = np.asarray(b1, dtype=np.float64) + c @ W1.T
    if M.shape[-1] == M.shape[-2]:
        jac = np.abs(np.linalg.det(M))
    else:
        jac = np.sqrt(np.abs(np.linalg.det(np.swapaxes(M, -1, -2) @ M)))
    return Wt, bt, jac


def slice_net(W1, b1, dims, values):
    """Eq 2.15: fix inputs ``dims`` to ``values``; returns the reduced ``(W1~, b1~)``."""
    W1 = np.asarray(W1, dtype=np.float64)
    dims = [int(d) for d in np.atleast_1d(dims)]
    values = np.asarray(values, dtype=np.float64).reshape(len(dims))
    keep = [j for j in range(W1.shape[1]) if j not in dims]
    return W1[:, keep], np.asarray(b1, dtype=np.float64) + W1[:, dims] @ values


def _box_G(n, W, c, lo, hi, budget):
    """integral over the box [lo, hi] of G_n(W . x + c) dx, per row.

    W, lo, hi: (N, d); c: (N,).  Axes are integrated last-to-first; an axis
    with |w L| >= _SERIES_WL by the exact antiderivative (eq 2.11, one level),
    otherwise by the midpoint series, which stays exact as w -> 0."""
    N, d = W.shape
    if d == 0:
        return G(n, c)
    w = W[:, -1]
    lo_j, hi_j = lo[:, -1], hi[:, -1]
    L = hi_j - lo_j
    x = w * L
    Wr, lor, hir = W[:, :-1], lo[:, :-1], hi[:, :-1]
    out = np.empty(N)
    exact = np.abs(x) >= _SERIES_WL
    ie = np.flatnonzero(exact)
    if ie.size:
        we = w[ie]
        up = _box_G(n + 1, Wr[ie], c[ie] + we * hi_j[ie], lor[ie], hir[ie], budget)
        dn = _box_G(n + 1, Wr[ie], c[ie] + we * lo_j[ie], lor[ie], hir[ie], budget)
        out[ie] = (up - dn) / we
    iS = np.flatnonzero(~exact)
    if iS.size:
        mid = c[iS] + w[iS] * (0.5 * (lo_j[iS] + hi_j[iS]))
        h2 = (0.5 * x[iS]) ** 2
        acc = np.zeros(iS.size)
        for k in range(budget + 1):
            coef = h2 ** k / math.factorial(2 * k + 1)
            acc += coef * _box_G(n - 2 * k, Wr[iS], mid, lor[iS], hir[iS], budget - k)
        out[iS] = L[iS] * acc
    return out


def box_sigmoid_integrals(W, c, lo, hi):
    """integral over [lo, hi] of sigmoid(W . x + c) dx for each row (N, d).

    Boxes whose centre has a positive pre-activation are integrated as
    volume - integral of sigmoid(-(W . x + c)), which keeps every polylog
    argument small relative to the result."""
    W = np.atleast_2d(np.asarray(W, dtype=np.float64))
    N, d = W.shape
    c = np.broadcast_to(np.asarray(c, dtype=np.float64), (N,)).copy()
    lo = np.broadcast_to(np.asarray(lo, dtype=np.float64), (N, d)).copy()
    hi = np.broadcast_to(np.asarray(hi, dtype=np.float64), (N, d)).copy()
    zc = c + np.einsum("nd,nd->n", W, 0.5 * (lo + hi))
    flip = zc > 0
    sign = np.where(flip, -1.0, 1.0)
    v = _box_G(0, W * sign[:, None], c * sign, lo, hi, _SERIES_ORDER)
    vol = np.prod(hi - lo, axis=1)
    return np.where(flip, vol - v, v)


def subdomain_integral(W1, b1, w2, b2, lo, hi):
    """§2.4.3.3: integral of ``w2 . sigmoid(W1 u + b1) + b2`` over the box
    [lo, hi] of the net's own input space (d = W1.shape[1] = 1, 2 or 3).

    Eq 2.10-2.11 with the box vertices as S and prod(hi - lo) for 2^d."""
    W1 = np.atleast_2d(np.asarray(W1, dtype=np.float64))
    lo = np.asarray(lo, dtype=np.float64).reshape(W1.shape[1])
    hi = np.asarray(hi, dtype=np.float64).reshape(W1.shape[1])
    a = np.minimum(lo, hi)
    b = np.maximum(lo, hi)
    v = box_sigmoid_integrals(W1, np.asarray(b1, dtype=np.float64), a, b)
    return float(np.asarray(w2, dtype=np.float64) @ v + float(b2) * np.prod(b - a))


# --------------------------------------------------------------------------
# The 1-D case: integrals along rays
# --------------------------------------------------------------------------
def mean_sigmoid(a0, delta):
    """Mean of sigmoid over [a0, a0 + delta] = (softplus(a0+delta) - softplus(a0)) / delta,
    accurate for every delta including 0 (limit sigmoid(a0)).  Arrays broadcast."""
    a0 = np.asarray(a0, dtype=np.float64)
    delta = np.asarray(delta, dtype=np.float64)
    a0, delta = np.broadcast_arrays(a0, delta)
    shape = a0.shape
    return _mean_sigmoid_neg(-a0.reshape(-1), -delta.reshape(-1)).reshape(shape)


def _mean_sigmoid_neg(na0, nd):
    """:func:`mean_sigmoid` from ``na0 = -a0`` and ``nd = -delta`` (same-shape float64
    arrays, left unchanged): the form the ray loop produces with negated weights,
    which saves passes over the (rays x units) arrays.

    Main formula, for 1e-3 <= |delta| <= 700 and a_lo >= -668:
    log1p(expm1(|delta|) / (1 + exp(-a_lo))) / |delta|, with -a_lo = -a0 + max(-delta, 0).
    The other lanes are recomputed from their own formulas."""
    na0 = np.ascontiguousarray(na0)             # (no-op for the ray loop's arrays)
    nd = np.ascontiguousarray(nd)
    ad = np.abs(nd)
    den = np.maximum(nd, 0.0)
    den += na0                                  # -a_lo
    ad_min = ad.min() if ad.size else 1.0
    ad_max = ad.max() if ad.size else 0.0
    den_max = den.max() if den.size else 0.0
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        np.exp(den, out=den)
        den += 1.0                              # 1 + exp(-a_lo) = 1 / sigmoid(a_lo)
        g = np.expm1(ad)
        g /= den
        np.log1p(g, out=g)
        g /= ad
    # The few special lanes are patched by integer index (one nonzero pass each;
    # boolean gathers/scatters would cost several full passes).
    if ad_min < _TINY_DELTA or ad_max > _HUGE_DELTA or den_max > 668.0:
        na0f, ndf, adf, gf = na0.reshape(-1), nd.reshape(-1), ad.reshape(-1), g.reshape(-1)
        if ad_min < _TINY_DELTA:
            # midpoint series of the mean value: s(m) + s2(m) d^2/24 + s4(m) d^4/1920
            i = np.flatnonzero(adf < _TINY_DELTA)
            m = -na0f[i] - 0.5 * ndf[i]
            d2 = ndf[i] ** 2
            gf[i] = _series_mean_sigmoid(*_sig_parts(m), d2)
        if ad_max > _HUGE_DELTA or den_max > 668.0:
            # |delta| > 700 or sigmoid(a_lo) < 1e-290: relu + log1p form of the softplus difference
            i = np.flatnonzero((adf > _HUGE_DELTA) | ((den.reshape(-1) > 1e290) & (adf >= _TINY_DELTA)))
            a, dl, dd = -na0f[i], -ndf[i], adf[i]
            alo = a + np.minimum(dl, 0.0)           # one of the two ends is a0 itself (exact)
            ahi = a + np.maximum(dl, 0.0)
            relu_diff = np.where(alo >= 0, dd, np.maximum(ahi, 0.0))   # relu(ahi) - relu(alo)
            gf[i] = (relu_diff + np.log1p(np.exp(-np.abs(ahi))) - np.log1p(np.exp(-np.abs(alo)))) / dd
    return g


def _series_mean_sigmoid(s, p, t, d2):
    """The midpoint series of the mean sigmoid for |delta| < ``_TINY_DELTA``: s(m) + s2(m) d^2/24 + s4(m) d^4/1920,
    from s = sigmoid(m), p = s (1 - s), t = tanh(m / 2) and d2 = delta^2 (arithmetic only: NumPy or torch)."""
    return s - p * t * (d2 / 24.0) * (1.0 + (1.0 - 12.0 * p) * (d2 / 80.0))


def interval_sigmoid_integrals(w, b, t0, t1):
    """Li_1 sub-domain integral: integral_{t0}^{t1} sigmoid(w t + b) dt (arrays broadcast)."""
    w, b, t0, t1 = (np.asarray(v, dtype=np.float64) for v in (w, b, t0, t1))
    L = t1 - t0
    return L * mean_sigmoid(w * t0 + b, w * L)


def clip_rays_to_box(xo, xd, lo, hi, closed_hi=True):
    """Slab test (:mod:`...slab`) of rays x(t) = xo + t xd (N, 3) against [lo, hi] for t >= 0.

    Returns (t0, t1, hit); a direction component below ``PARALLEL_BELOW``
    (either sign) keeps the slab iff the origin is inside it (lo <= x <= hi,
    or lo <= x < hi on axes where ``closed_hi`` is False: the brick convention
    of :meth:`Proxy.density_index`), tiny components give huge finite or
    infinite t, never NaN."""
    t0, t1 = slab.clip_to_box(np.asarray(xo, dtype=np.float64), np.asarray(xd, dtype=np.float64),
                              np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64),
                              closed_hi=closed_hi, parallel_below=slab.PARALLEL_BELOW["float64"])
    t0 = np.maximum(t0, 0.0)
    return t0, t1, t1 > t0


def net_ray_integrals(net, xo, xd, t0, t1):
    """integral_{t0}^{t1} density_net(xo + t xd) dt for index-space rays (N, 3).

    The rays are assumed clipped to the net's box.  Per ray and hidden unit:
    eq 2.14 maps the net through u(t) = u_o + t u_d (a 1-D net in t with
    weight s = W1 . u_d and bias W1 . u_o + b1), then the sub-domain
    integral over [t0, t1] is L * mean_sigmoid(a0, s L)."""
    scale = 2.0 / (net.hi - net.lo)
    uo = (xo - net.lo) * scale - 1.0           # normalised origin
    ud = xd * scale                             # normalised direction (per unit t)
    L = t1 - t0
    u0 = uo + t0[:, None] * ud                  # clip start: the sub-domain becomes [0, L]
    n = xo.shape[0]
    h = net.hidden
    out = np.empty(n)
    step = max(1, _CHUNK_ELEMENTS // h)
    nW1T = -net.W1.T                            # negated: the formula needs -a0 and -delta
    nb1 = -net.b1
    for s in range(0, n, step):
        e = min(n, s + step)
        # eq 2.14 with M = u_d (3x1), c = u0: the 1-D net in t, weight W1 u_d, bias b1 + W1 u0
        nd = matmul3(ud[s:e], nW1T)             # -(W1 u_d)
        nd *= L[s:e, None]                      # -delta = -(W1 u_d) L
        na0 = matmul3(u0[s:e], nW1T)            # -(b1 + W1 u0) = -a0
        na0 += nb1
        g = _mean_sigmoid_neg(na0, nd)          # Li_1 sub-domain integral over [0, L], / L
        out[s:e] = rowdot(g, net.w2)
    out += net.b2
    return L * (net.y_shift + net.y_scale * out)


def _rays_to_index(proxy, origins, directions, t_min=None, t_max=None):
    """World rays -> (shape, xo, xd, ok, s_min, s_max): index-space origins and
    unit-WORLD-length directions (N, 3), ok = non-zero direction, and the
    integration range in world arc length s = t |d| (s_min >= 0)."""
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    o, d = np.broadcast_arrays(o, d)
    if o.shape[-1] != 3:
        from ..errors import ProxyError
        raise ProxyError(f"Ray origins and directions must have a last axis of size 3, got shape {o.shape}.")
    shape = o.shape[:-1]
    o = o.reshape(-1, 3)
    d = d.reshape(-1, 3)
    # tau only depends on the direction of d (|d| dt is the world length), so
    # rays are re-parametrised by world arc length s: d -> d / |d|.  Scaling by
    # the largest component first keeps |d| from under/overflowing.
    big = np.max(np.abs(d), axis=1) if d.size else np.zeros(0)
    ok = big > 0
    dn = np.zeros_like(d)
    dn[ok] = d[ok] / big[ok, None]
    nrm = np.sqrt(np.einsum("ij,ij->i", dn[ok], dn[ok]))
    dn[ok] /= nrm[:, None]
    dlen = np.zeros(d.shape[0])
    dlen[ok] = big[ok] * nrm
    m = proxy.world_to_index
    xo = transform_points(o, m)
    xd = transform_vectors(dn, m)
    s_min = np.zeros(d.shape[0])
    s_max = np.full(d.shape[0], np.inf)
    with np.errstate(invalid="ignore", over="ignore"):
        if t_min is not None:
            s_min = np.maximum(np.broadcast_to(np.asarray(t_min, dtype=np.float64), shape).reshape(-1) * dlen, 0.0)
        if t_max is not None:
            s_max = np.broadcast_to(np.asarray(t_max, dtype=np.float64), shape).reshape(-1) * dlen
    s_min = np.where(np.isnan(s_min), 0.0, s_min)
    s_max = np.where(np.isnan(s_max), np.inf, s_max)
    return shape, xo, xd, ok, s_min, s_max


_RAY_CHUNK = 1 << 16


class _BrickPlanes:
    """Slab tests of many rays against many boxes, sharing the work per face plane.

    The t at which each ray crosses every distinct face plane is computed once
    per axis; a box's slab interval is then a min/max of two columns.  The
    result equals :func:`clip_rays_to_box` with the bricks' face convention
    (upper faces closed only on the union's outer boundary) for every ray,
    including direction components of 0.  The same code serves the torch twin
    (``xp=torch`` with the planes as tensors)."""

    def __init__(self, nets):
        self.nets = nets
        self.planes = []
        self.cols = []
        for j in range(3):
            p = np.unique(np.concatenate([[n.lo[j] for n in nets], [n.hi[j] for n in nets]]))
            self.planes.append(p)
            self.cols.append([(int(np.searchsorted(p, n.lo[j])), int(np.searchsorted(p, n.hi[j]))) for n in nets])

    def intervals(self, xo, xd, s_lo, s_hi, nets=None, xp=np, planes=None, parallel_below=None):
        """Yield (net, t0, t1) per net (or per item of ``nets``, in the same order); rays with t1 <= t0 miss it.

        The outermost plane of each axis is only ever an upper face of the union: closed."""
        planes = self.planes if planes is None else planes
        if parallel_below is None:
            parallel_below = slab.PARALLEL_BELOW["float64"]
        T = [slab.crossing(xo[:, j:j + 1], planes[j], *slab.parallel(xd[:, j:j + 1], parallel_below, xp), True, xp)
             for j in range(3)]
        for n, net in enumerate(self.nets if nets is None else nets):
            t0, t1 = s_lo, s_hi
            for j in range(3):
                a, b = self.cols[j][n]
                t0, t1 = slab.narrow(t0, t1, T[j][:, a], T[j][:, b], xp)
            yield net, t0, t1


def proxy_optical_depth(proxy, origins, directions, density_multiplier=1.0, t_min=None, t_max=None):
    """tau = integral density(o + t d) |d| dt over t >= 0 (and t_min <= t <= t_max
    when given), in world units, per ray (float64).

    Computed as integral density(o + s d/|d|) ds (s = t |d| is the world arc
    length); a zero direction gives tau = 0."""
    shape, xo, xd, ok, s_min, s_max = _rays_to_index(proxy, origins, directions, t_min, t_max)
    tau = np.zeros(xo.shape[0])
    lo, hi = proxy.bounds_index()
    t0, t1, hit = clip_rays_to_box(xo, xd, lo, hi)
    t0 = np.maximum(t0, s_min)
    t1 = np.minimum(t1, s_max)
    live = np.flatnonzero(ok & (t1 > t0) & np.isfinite(t0) & np.isfinite(t1))
    if live.size:
        nets = proxy.nets
        if len(nets) == 1 and np.array_equal(nets[0].lo, lo) and np.array_equal(nets[0].hi, hi):
            tau[live] = net_ray_integrals(nets[0], xo[live], xd[live], t0[live], t1[live])
        else:
            planes = _BrickPlanes(nets)
            for c in range(0, live.size, _RAY_CHUNK):
                idx = live[c:c + _RAY_CHUNK]
                xo_l, xd_l = xo[idx], xd[idx]
                lo_l, hi_l = s_min[idx], s_max[idx]
                acc = np.zeros(idx.size)
                for net, b0, b1 in planes.intervals(xo_l, xd_l, lo_l, hi_l):
                    sel = np.flatnonzero(b1 > b0)
                    if sel.size:
                        acc[sel] += net_ray_integrals(net, xo_l[sel], xd_l[sel], b0[sel], b1[sel])
                tau[idx] = acc
    if density_multiplier != 1.0:
        tau *= float(density_multiplier)
    return tau.reshape(shape)


# --------------------------------------------------------------------------
# Volume integrals of a proxy
# --------------------------------------------------------------------------
def net_box_integral(net, lo_idx, hi_idx):
    """Exact integral of one net's density over index-space boxes (B, 3) (clipped to its box)."""
    lo_idx = np.maximum(np.atleast_2d(np.asarray(lo_idx, dtype=np.float64)), net.lo)
    hi_idx = np.minimum(np.atleast_2d(np.asarray(hi_idx, dtype=np.float64)), net.hi)
    nb = lo_idx.shape[0]
    out = np.zeros(nb)
    ok = np.flatnonzero(np.all(hi_idx > lo_idx, axis=1))
    if ok.size == 0:
        return out
    scale = 2.0 / (net.hi - net.lo)
    ulo = (lo_idx[ok] - net.lo) * scale - 1.0
    uhi = (hi_idx[ok] - net.lo) * scale - 1.0
    vol_u = np.prod(uhi - ulo, axis=1)
    h = net.hidden
    step = max(1, (1 << 18) // h)
    raw = np.empty(ok.size)
    for s in range(0, ok.size, step):
        e = min(ok.size, s + step)
        m = e - s
        W = np.broadcast_to(net.W1, (m, h, 3)).reshape(-1, 3)
        c = np.broadcast_to(net.b1, (m, h)).reshape(-1)
        lo_b = np.repeat(ulo[s:e], h, axis=0)
        hi_b = np.repeat(uhi[s:e], h, axis=0)
        v = box_sigmoid_integrals(W, c, lo_b, hi_b).reshape(m, h)
        raw[s:e] = v @ net.w2 + net.b2 * vol_u[s:e]
    jac = 1.0 / np.prod(scale)                 # d x_idx = du / prod(scale)
    out[ok] = jac * (net.y_scale * raw + net.y_shift * vol_u)
    return out


def proxy_total_mass(proxy):
    """Exact integral of the proxy density over all boxes, in world units."""
    det = abs(float(np.linalg.det(proxy.index_to_world[:3, :3])))
    total = 0.0
    for net in proxy.nets:
        total += float(net_box_integral(net, net.lo[None], net.hi[None])[0])
    return total * det


def _lattice_box_integrals(W1, b1, edges):
    """Per hidden unit, integral of sigmoid(W1 u + b1) over every cell of the
    rectilinear lattice with per-axis edges ``edges`` (3 sorted arrays, u coords).

    Returns (H, m0, m1, m2).  The same formula as :func:`box_sigmoid_integrals`
    (exact antiderivative along axes with |w L| >= 0.05, midpoint series
    otherwise, reflection where the cell centre's pre-activation is > 0), but
    neighbouring cells share the polylog values at their common vertices.
    Units whose |w L| straddles 0.05 across one axis's intervals take the
    per-cell path."""
    W1 = np.asarray(W1, dtype=np.float64)
    b1 = np.asarray(b1, dtype=np.float64)
    h = W1.shape[0]
    L = [np.diff(e) for e in edges]
    mids = [0.5 * (e[1:] + e[:-1]) for e in edges]
    m = tuple(len(x) for x in L)
    out = np.empty((h,) + m)
    absw = np.abs(W1)
    exact = np.stack([absw[:, j] * L[j].min() >= _SERIES_WL for j in range(3)], 1)
    series = np.stack([absw[:, j] * L[j].max() < _SERIES_WL for j in range(3)], 1)
    ok = np.all(exact | series, axis=1)
    vol = L[0][:, None, None] * L[1][None, :, None] * L[2][None, None, :]
    # unusual units: per-cell path
    for i in np.flatnonzero(~ok):
        lo = np.stack(np.meshgrid(*[e[:-1] for e in edges], indexing="ij"), -1).reshape(-1, 3)
        hi = np.stack(np.meshgrid(*[e[1:] for e in edges], indexing="ij"), -1).reshape(-1, 3)
        out[i] = box_sigmoid_integrals(np.broadcast_to(W1[i], lo.shape), b1[i], lo, hi).reshape(m)
    codes = exact[:, 0] * 4 + exact[:, 1] * 2 + exact[:, 2] * 1
    for code in np.unique(codes[ok]):
        pat = [bool(code & 4), bool(code & 2), bool(code & 1)]
        units = np.flatnonzero(ok & (codes == code))
        pts = [edges[j] if pat[j] else mids[j] for j in range(3)]
        n_pts = len(pts[0]) * len(pts[1]) * len(pts[2])
        step = max(1, (1 << 21) // max(1, n_pts))
        ser_axes = [j for j in range(3) if not pat[j]]
        combos = [ks for ks in np.ndindex(*([_SERIES_ORDER + 1] * len(ser_axes))) if sum(ks) <= _SERIES_ORDER]
        n_exact = sum(pat)
        for s0 in range(0, units.size, step):
            u = units[s0:s0 + step]
            w = W1[u]
            zc = (w[:, 0, None, None, None] * mids[0][None, :, None, None]
                  + w[:, 1, None, None, None] * mids[1][None, None, :, None]
                  + w[:, 2, None, None, None] * mids[2][None, None, None, :] + b1[u, None, None, None])
            res = {}
            for sign in (1.0, -1.0):
                z = sign * (w[:, 0, None, None, None] * pts[0][None, :, None, None]
                            + w[:, 1, None, None, None] * pts[1][None, None, :, None]
                            + w[:, 2, None, None, None] * pts[2][None, None, None, :] + b1[u, None, None, None])
                cache = {}
                acc = 0.0
                for ks in combos:
                    n = n_exact - 2 * sum(ks)
                    if n not in cache:
                        cache[n] = G(n, z)
                    t = cache[n]
                    kmap = dict(zip(ser_axes, ks))
                    for j in range(3):
                        shape_j = [1, 1, 1, 1]
                        shape_j[j + 1] = -1
                        wj = (sign * w[:, j]).reshape(-1, 1, 1, 1)
                        if pat[j]:
                            t = np.diff(t, axis=j + 1) / wj
                        else:
                            k = kmap[j]
                            x = wj * L[j].reshape(shape_j)
                            t = t * (L[j].reshape(shape_j) * (0.5 * x) ** (2 * k) / math.factorial(2 * k + 1))
                    acc = acc + t
                res[sign] = acc
            out[u] = np.where(zc > 0, vol - res[-1.0], res[1.0])
    return out


def _cells_in_box(net, shape):
    """Per axis, the grid cells [i-0.5, i+0.5] that overlap the net's box and the
    overlap interval: three (cells, a, b) tuples, or None when none overlap."""
    axes = []
    for j in range(3):
        lo, hi = net.lo[j], net.hi[j]
        first = max(0, int(math.floor(lo + 0.5)))
        last = min(shape[j] - 1, int(math.ceil(hi - 0.5)))
        if last < first:
            return None
        cells = np.arange(first, last + 1)
        a = np.maximum(cells - 0.5, lo)
        b = np.minimum(cells + 0.5, hi)
        keep = b > a
        if not keep.any():
            return None
        axes.append((cells[keep], a[keep], b[keep]))
    return axes


def _cells_out(shape):
    shape = tuple(int(v) for v in shape)
    return shape, np.zeros(shape)


def _nets_over_cells(proxy, shape):
    """(net, its cells' overlap intervals per axis) for every net that overlaps a cell of ``shape``."""
    for net in proxy.nets:
        axes = _cells_in_box(net, shape)
        if axes is not None:
            yield net, axes


def proxy_cell_averages(proxy, shape):
    """Exact averages of the proxy density over the cells [i-0.5, i+0.5]^3 of a grid of ``shape``.

    Cells are split at every net's box faces, so boxes need not align with cells."""
    shape, out = _cells_out(shape)
    for net, axes in _nets_over_cells(proxy, shape):
        scale = 2.0 / (net.hi - net.lo)
        # consecutive kept cells share faces: the edges of a rectilinear lattice (u coords)
        edges = [(np.append(ax[1], ax[2][-1]) - net.lo[j]) * scale[j] - 1.0 for j, ax in enumerate(axes)]
        v = _lattice_box_integrals(net.W1, net.b1, edges)                      # (H, m0, m1, m2)
        Lu = [np.diff(e) for e in edges]
        vol_u = Lu[0][:, None, None] * Lu[1][None, :, None] * Lu[2][None, None, :]
        raw = np.tensordot(net.w2, v, axes=(0, 0)) + net.b2 * vol_u
        vals = (net.y_scale * raw + net.y_shift * vol_u) / np.prod(scale)
        sl = tuple(slice(int(ax[0][0]), int(ax[0][-1]) + 1) for ax in axes)
        out[sl] += vals
    return out    # cells have unit volume in index space


def _proxy_cell_averages_per_cell(proxy, shape):
    """The same as :func:`proxy_cell_averages`, one box integral per cell (reference path)."""
    shape, out = _cells_out(shape)
    for net, axes in _nets_over_cells(proxy, shape):
        ci, cj, ck = np.meshgrid(axes[0][0], axes[1][0], axes[2][0], indexing="ij")
        lo_b = np.stack(np.meshgrid(axes[0][1], axes[1][1], axes[2][1], indexing="ij"), -1).reshape(-1, 3)
        hi_b = np.stack(np.meshgrid(axes[0][2], axes[1][2], axes[2][2], indexing="ij"), -1).reshape(-1, 3)
        vals = net_box_integral(net, lo_b, hi_b)
        np.add.at(out, (ci.ravel(), cj.ravel(), ck.ravel()), vals)
    return out    # cells have unit volume in index space
