"""Compiled closed-form ray integrals of a proxy (numba): one pass per ray.

The same integral as :func:`.closed_form.proxy_optical_depth` (the NumPy
reference, which stays the fallback), organised for the hardware:

* **Coarse DDA over the brick lattice.**  The distinct face planes of all
  nets form a rectilinear lattice; each lattice cell holds one net or none.
  A ray steps through the lattice cells it crosses (Amanatides-Woo over the
  planes), so empty bricks and bricks the ray misses cost nothing, and there
  is no slab test against every brick.  The crossing times are computed as
  ``(plane - x_o) * (1 / d)`` exactly like the reference's shared-plane slab
  tests, so each net's sub-domain [t0, t1] is the reference's, bit for bit;
  faces follow the same rule (bricks own their lower faces, the union's outer
  upper faces are closed; direction components below 1e-300 are parallel).
* **Units in SIMD batches.**  Per net segment the units' pre-activations
  (a0, delta) are computed from contiguous structure-of-arrays weights and
  queued; after the ray's traversal one branch-free loop over all its queued
  units (padded to a multiple of 16) evaluates ``y_scale w2 L g``, which
  LLVM vectorises, and four partial sums add them up.  (Per segment, the
  vector loop's entry cost and scalar remainder made nets of 16 units cost
  twice their units.)
* **The mean sigmoid without libm.**  Per unit, with a_lo <= a_hi the
  pre-activations at the segment's ends and D = a_hi - a_lo:

  - main form (D <= 40, a_lo >= -600): ``g = log1p(expm1(D) sigmoid(a_lo)) / D``
    (the reference's formula);
  - wide form (D > 40 or a_lo < -600; fitted nets have |W1| ~ 1e5, so 10-20 %
    of their units are steps this wide): ``g D = relu(a_hi) - relu(a_lo)
    + log1p((e^-|a_hi| - e^-|a_lo|) / (1 + e^-|a_lo|))``, the softplus
    difference, whose cancellation is harmless there;

  both with exp, expm1 and log1p written as float64 polynomials (exponents
  by bit casts; one range reduction gives exp or expm1), the two divisions
  of sigmoid and of ``/ D`` merged into one, and the lane's form chosen by
  selects, so the loop stays SIMD.  A plain numba loop calling libm costs
  ~40 ns per unit and does not vectorise.

  Error bound per unit: exp and expm1 are Taylor series to degree 12 on
  |r| <= ln2/2 after exact Cody-Waite reduction (truncation < 2e-16), log1p
  is fdlibm's polynomial (< 2^-58) after an exact exponent split (its
  correction term, dropped, moves it by < 2.3e-16 absolute); g is within
  1e-14 relative, plus the conditioning of rounding a_lo itself (|a_lo| ulp,
  shared by any float64 implementation), or within 1e-250 absolute where
  g < e^-600; tests/test_qnet_kernel.py checks this against mpmath over
  |delta| in [0, 1e7] and |a0| up to 1e6.  Lanes with D < 1e-290 (zero
  slopes, including padding) or whose expm1(D) sigmoid(a_lo) underflows
  are flagged in the batch and recomputed by the reference's formulas
  (libm; midpoint series).

Float32 transcendentals are not used: the float32 unit formula is 2-3x
faster in NumPy, but its 6e-8 per unit is amplified by cancellation between
units of mixed sign (tau is a signed sum over units), so it cannot promise
the 1e-6 bound on adversarial proxies.

The packed arrays are built once per :class:`Proxy` and kept on it
(``_kernel_pack``), keyed by the identity of its nets and their arrays;
assigning new arrays or nets re-packs, editing an array in place does not
(call :func:`clear_pack`).
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import ProxyError
from .closed_form import _HUGE_DELTA, _TINY_DELTA

try:  # pragma: no cover - exercised when numba is installed
    import numba as _numba
    from llvmlite import ir as _ir
    from numba.extending import intrinsic as _intrinsic
except Exception:  # ImportError, or a numba that does not match this numpy
    _numba = None

# The batch formula's constants, passed to the kernels as data: LLVM then keeps them in
# registers instead of re-materialising each 64-bit constant inside the SIMD loops.
_CONSTS = np.array([1.0 / math.factorial(n) for n in range(12, 1, -1)] + [
    1.44269504088896338700e+00,     # 11: 1 / ln 2
    6755399441055744.0,             # 12: 1.5 * 2^52: x + SHIFT rounds x to an integer in the low bits
    6.93147180369123816490e-01,     # 13: fdlibm's split of ln 2 (k * hi is exact)
    1.90821492927058770002e-10,     # 14
    6.666666666666735130e-01,       # 15-21: fdlibm log, R(s^2) on |s| <= 0.1716, error < 2^-58.45
    3.999999999940941908e-01,
    2.857142874366239149e-01,
    2.222219843214978396e-01,
    1.818357216161805012e-01,
    1.531383769920937332e-01,
    1.479819860511658591e-01,
    1.0, 0.5, 2.0,                  # 22-24
    1e-290, 700.0, -708.0, -668.0,  # 25-28: range of the batch formula
    1e-280,                         # 29: below, expm1(D) sigmoid(a_lo) has lost digits to underflow
    40.0, -600.0,                   # 30-31: the wide form beyond
])
_ICONSTS = np.array([0x4338000000000000,                   # 0: bits of SHIFT
                     1023,                                 # 1: exponent bias
                     0x3ff0000000000000 - 0x3fe6a09e667f3bcd,   # 2: moves sqrt(1/2) to 1
                     0x000fffffffffffff,                   # 3: mantissa
                     0x3fe6a09e667f3bcd], dtype=np.int64)   # 4: bits of sqrt(1/2)
_BATCH = 16             # a ray's queued units are padded to a multiple of this
PAD = 1                  # units per net are padded to a multiple of this (none: rays pad their queue)
_RAYS_PER_TASK = 256     # rays per parallel task (one scratch accumulator each)


def available() -> bool:
    """True when the compiled kernel can run (numba imports)."""
    return _numba is not None


# --------------------------------------------------------------------------
# Packing a proxy into flat arrays
# --------------------------------------------------------------------------
class _Pack:
    """A proxy as the kernel reads it: lattice planes, cell -> net map and SoA weights."""

    def __init__(self, proxy):
        nets = proxy.nets
        self.planes = [np.unique(np.concatenate([[n.lo[j] for n in nets], [n.hi[j] for n in nets]]))
                       for j in range(3)]
        dims = tuple(len(p) - 1 for p in self.planes)
        cell_net = np.full(dims, -1, dtype=np.int32)
        self.overlap = False
        n = len(nets)
        self.lo = np.empty((n, 3))
        self.scale = np.empty((n, 3))
        self.const = np.empty(n)
        self.off = np.empty(n, dtype=np.int64)
        self.hpad = np.empty(n, dtype=np.int64)
        total = 0
        for b, net in enumerate(nets):
            sl = tuple(slice(int(np.searchsorted(self.planes[j], net.lo[j])),
                             int(np.searchsorted(self.planes[j], net.hi[j]))) for j in range(3))
            if np.any(cell_net[sl] >= 0):
                self.overlap = True
            cell_net[sl] = b
            self.lo[b] = net.lo
            self.scale[b] = 2.0 / (net.hi - net.lo)      # the reference's normalisation
            self.const[b] = net.y_shift + net.y_scale * net.b2
            self.off[b] = total
            self.hpad[b] = -(-net.hidden // PAD) * PAD
            total += int(self.hpad[b])
        self.cell_net = cell_net
        self.W = np.zeros((4, total))       # rows: W1x, W1y, W1z, b1 (padding units: all 0)
        self.w2s = np.zeros(total)          # y_scale * w2 (padding units: 0, never flagged)
        for b, net in enumerate(nets):
            s = int(self.off[b])
            self.W[:3, s:s + net.hidden] = net.W1.T
            self.W[3, s:s + net.hidden] = net.b1
            self.w2s[s:s + net.hidden] = net.y_scale * net.w2
        self.hmax = int(self.hpad.max())


def _pack_key(proxy):
    return tuple((id(n), id(n.W1), id(n.b1), id(n.w2), n.b2, n.y_scale, n.y_shift,
                  n.lo.tobytes(), n.hi.tobytes()) for n in proxy.nets)


def packed(proxy) -> _Pack:
    """The proxy's packed arrays (cached on the proxy)."""
    key = _pack_key(proxy)
    cached = getattr(proxy, "_kernel_pack", None)
    if cached is not None and cached[0] == key:
        return cached[1]
    pack = _Pack(proxy)
    proxy._kernel_pack = (key, pack)
    return pack


def clear_pack(proxy):
    """Forget the packed arrays (after editing a net's arrays in place)."""
    proxy._kernel_pack = None


# --------------------------------------------------------------------------
# Public entry point
# --------------------------------------------------------------------------
def proxy_optical_depth_numba(proxy, origins, directions, density_multiplier=1.0, t_min=None, t_max=None):
    """tau per ray, as :func:`.closed_form.proxy_optical_depth` (same arguments and result),
    computed by the compiled kernel.  Proxies whose nets' boxes overlap (not produced by the
    fitter) are integrated by the NumPy reference instead."""
    from .closed_form import proxy_optical_depth
    pack = packed(proxy)
    if pack.overlap:
        return proxy_optical_depth(proxy, origins, directions, density_multiplier, t_min=t_min, t_max=t_max)
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    o, d = np.broadcast_arrays(o, d)
    if o.shape[-1:] != (3,):
        raise ProxyError(f"Ray origins and directions must have a last axis of size 3, got shape {o.shape}.")
    shape = o.shape[:-1]
    o = np.ascontiguousarray(o.reshape(-1, 3))
    d = np.ascontiguousarray(d.reshape(-1, 3))
    n = o.shape[0]
    # Writable copies: a read-only array (np.broadcast_to gives one) is another numba type, and
    # would compile the kernel a second time (about 8 s).
    tmin = np.zeros(n) if t_min is None else np.array(
        np.broadcast_to(np.asarray(t_min, dtype=np.float64), shape).reshape(-1))
    tmax = np.full(n, np.inf) if t_max is None else np.array(
        np.broadcast_to(np.asarray(t_max, dtype=np.float64), shape).reshape(-1))
    tau = np.empty(n)
    if n:
        _trace(o, d, tmin, tmax, np.ascontiguousarray(proxy.world_to_index[:3]),
               pack.planes[0], pack.planes[1], pack.planes[2], pack.cell_net,
               pack.lo, pack.scale, pack.const, pack.off, pack.hpad, pack.W, pack.w2s, pack.hmax, tau,
               _CONSTS, _ICONSTS)
    if density_multiplier != 1.0:
        tau *= float(density_multiplier)
    return tau.reshape(shape)


def mean_sigmoid_batch(a0, delta):
    """The kernel's batch formula for the mean sigmoid over [a0, a0 + delta], elementwise
    (flagged lanes recomputed by the reference formulas, as in the kernel).  For tests."""
    a0 = np.ascontiguousarray(a0, dtype=np.float64).reshape(-1)
    delta = np.ascontiguousarray(delta, dtype=np.float64).reshape(-1)
    out = np.empty(a0.size)
    _mean_sigmoid_array(a0, delta, out, _CONSTS, _ICONSTS)
    return out


# --------------------------------------------------------------------------
# numba kernels
# --------------------------------------------------------------------------
if _numba is not None:
    from ..jit import cached_njit
    from ..walk import next_crossing
    _njit = cached_njit(__name__)   # a cache per module name: the workers' is not Blender's
    _prange = _numba.prange
    _FLAGS = {"contract"}      # FMA contraction only: no reassociation of the careful arithmetic

    @_intrinsic
    def _i2f(typingctx, x):
        sig = _numba.types.float64(_numba.types.int64)

        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], _ir.DoubleType())
        return sig, codegen

    @_intrinsic
    def _f2i(typingctx, x):
        sig = _numba.types.int64(_numba.types.float64)

        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], _ir.IntType(64))
        return sig, codegen

    @_njit(inline="always")
    def _expm1_poly(r, c):
        """expm1(r) for |r| <= ln2/2: Taylor series to r^12 (truncation < 2e-16 relative)."""
        p = c[0] * r + c[1]
        p = p * r + c[2]
        p = p * r + c[3]
        p = p * r + c[4]
        p = p * r + c[5]
        p = p * r + c[6]
        p = p * r + c[7]
        p = p * r + c[8]
        p = p * r + c[9]
        p = p * r + c[10]
        return r + (r * r) * p

    @_njit(inline="always")
    def _reduce(x, c, ci):
        """x = k ln2 + r, |r| <= ln2/2 (Cody-Waite, exact for |k| < 2^20); returns (r, 2^k)."""
        ks = x * c[11] + c[12]
        kf = ks - c[12]
        r = x - kf * c[13]
        r = r - kf * c[14]
        k = _f2i(ks) - ci[0]
        return r, _i2f((k + ci[1]) << 52)

    @_njit(inline="always")
    def _log1p_gt_m1(z, c, ci):
        """log1p(z) for -1/2 <= z < 2^1023: u = 1 + z = 2^k m with m in [sqrt(1/2), sqrt(2)),
        log u = k ln2 + log1p(m - 1) (fdlibm); for k = 0, m - 1 is z itself (exact).  For
        k != 0 the rounding of 1 + z (fdlibm's correction term, dropped) moves the result by
        < 2.3e-16 absolute, < 7e-16 of it for z > 0 (the wide form adds it to D > 40)."""
        one = c[22]
        b = _f2i(one + z) + ci[2]
        k = (b >> 52) - ci[1]
        f = _i2f((b & ci[3]) + ci[4]) - one
        f = z if k == 0 else f
        s = f / (c[24] + f)
        z2 = s * s
        w = z2 * z2
        t1 = w * (c[16] + w * (c[18] + w * c[20]))
        t2 = z2 * (c[15] + w * (c[17] + w * (c[19] + w * c[21])))
        hfsq = c[23] * f * f
        kf = float(k)
        return kf * c[13] - ((hfsq - (s * (hfsq + t2 + t1) + kf * c[14])) - f)

    @_njit(inline="always")
    def _exps(a0, delta, c, ci):
        """The two exponentials of one unit, arguments clamped to [-708, 700].

        Main form (D <= 40 and a_lo >= -600): e1 = exp(-|a_lo|), e2 = expm1(D).
        Wide form (D > 40 or a_lo < -600, e.g. the steps of fitted nets with
        weights ~1e5): e1 = exp(-|a_lo|), e2 = exp(-|a_hi|).  One range
        reduction serves both: e2 = s p + (s - 1) or s p + s."""
        alo = a0 + min(delta, 0.0)
        ahi = a0 + max(delta, 0.0)
        D = abs(delta)
        wide = (D > c[30]) | (alo < c[31])
        r, s = _reduce(max(-abs(alo), c[27]), c, ci)
        e1 = s + s * _expm1_poly(r, c)
        x2 = max(-abs(ahi), c[27]) if wide else min(D, c[26])
        r, s = _reduce(x2, c, ci)
        e2 = s * _expm1_poly(r, c) + (s - (0.0 if wide else c[22]))
        return alo, ahi, D, e1, e2, wide

    @_njit(inline="always")
    def _finish(alo, ahi, D, e1, e2, wide, L, c, ci):
        """(L g, flagged).  sigmoid(a_lo) = num / (1 + e1); one division serves it and / D.

        Main:  g D = log1p(expm1(D) sigmoid(a_lo)).
        Wide:  g D = softplus(a_hi) - softplus(a_lo)
                   = relu(a_hi) - relu(a_lo) + log1p((e2 - e1) / (1 + e1)),
        whose cancellation is harmless for D > 40 (and whose value is < e^-600 otherwise)."""
        num = c[22] if alo >= 0.0 else e1
        den = c[22] + e1
        q = c[22] / (den * max(D, c[25]))
        Dq = D * q
        z = (e2 - e1) * Dq if wide else e2 * num * Dq
        relu_diff = (D if alo >= 0.0 else max(ahi, 0.0)) if wide else 0.0
        y = relu_diff + _log1p_gt_m1(z, c, ci)
        flagged = (D < c[25]) | ((z < c[29]) & ~wide)
        return (y * den) * (q * L), flagged

    @_njit(inline="always")
    def _mean_sigmoid_ref(a0, delta):
        """The reference's formulas for the lanes the batch formula flags (libm, scalar): a compiled
        scalar mirror of ``closed_form.mean_sigmoid``, with its thresholds."""
        ad = abs(delta)
        if ad < _TINY_DELTA:
            m = a0 + 0.5 * delta
            d2 = delta * delta
            e = math.exp(-abs(m))
            r = 1.0 / (1.0 + e)
            sg = r if m >= 0.0 else e * r
            p = e * r * r
            t = math.tanh(0.5 * m)
            return sg - p * t * (d2 / 24.0) * (1.0 + (1.0 - 12.0 * p) * (d2 / 80.0))
        alo = a0 + min(delta, 0.0)
        if ad > _HUGE_DELTA or alo < -668.0:
            ahi = a0 + max(delta, 0.0)
            relu_diff = ad if alo >= 0.0 else max(ahi, 0.0)
            return (relu_diff + math.log1p(math.exp(-abs(ahi))) - math.log1p(math.exp(-abs(alo)))) / ad
        return math.log1p(math.expm1(ad) / (1.0 + math.exp(-alo))) / ad

    @_njit(inline="always")
    def _consts(C, CI):
        """The constants as tuples of loop-invariant values (see _CONSTS)."""
        c = (C[0], C[1], C[2], C[3], C[4], C[5], C[6], C[7], C[8], C[9], C[10], C[11], C[12], C[13], C[14],
             C[15], C[16], C[17], C[18], C[19], C[20], C[21], C[22], C[23], C[24], C[25], C[26], C[27], C[28], C[29],
             C[30], C[31])
        ci = (CI[0], CI[1], CI[2], CI[3], CI[4])
        return c, ci

    @_njit(cache=True, fastmath=_FLAGS, error_model="numpy")
    def _mean_sigmoid_array(a0, delta, out, C, CI):
        c, ci = _consts(C, CI)
        for i in range(a0.size):
            alo, ahi, D, e1, e2, wide = _exps(a0[i], delta[i], c, ci)
            v, bad = _finish(alo, ahi, D, e1, e2, wide, 1.0, c, ci)
            out[i] = _mean_sigmoid_ref(a0[i], delta[i]) if bad else v

    @_njit(inline="always")
    def _gather(W, w2s, off, hp, lo, sc, ox, oy, oz, dx, dy, dz, ta, L, A, j):
        """Queue the units of one net over the ray segment [ta, ta + L]: rows of A get each
        unit's a0 (eq 2.14: the 1-D net in t), delta, L and y_scale w2.  Returns the new count."""
        udx = dx * sc[0]
        udy = dy * sc[1]
        udz = dz * sc[2]
        u0x = ((ox - lo[0]) * sc[0] - 1.0) + ta * udx     # normalised start of the sub-domain
        u0y = ((oy - lo[1]) * sc[1] - 1.0) + ta * udy
        u0z = ((oz - lo[2]) * sc[2] - 1.0) + ta * udz
        for k in range(hp):
            i = off + k
            wx = W[0, i]
            wy = W[1, i]
            wz = W[2, i]
            A[0, j + k] = u0x * wx + u0y * wy + u0z * wz + W[3, i]
            A[1, j + k] = (udx * wx + udy * wy + udz * wz) * L
            A[2, j + k] = L
            A[3, j + k] = w2s[i]
        return j + hp

    @_njit(inline="always")
    def _units_sum(A, V, m, c, ci):
        """Sum of y_scale w2 L g over the m queued units of a ray: one branch-free SIMD loop
        (m is padded to a multiple of 16 with zero-weight units), four partial sums, then the
        flagged lanes redone by the reference formulas."""
        nbad = 0
        for j in range(m):
            alo, ahi, D, e1, e2, wide = _exps(A[0, j], A[1, j], c, ci)
            v, bad = _finish(alo, ahi, D, e1, e2, wide, A[2, j], c, ci)
            w = A[3, j]
            V[j] = 0.0 if bad else w * v
            nbad += 1 if (bad & (w != 0.0)) else 0
        if nbad:
            for j in range(m):
                w = A[3, j]
                alo, ahi, D, e1, e2, wide = _exps(A[0, j], A[1, j], c, ci)
                v, bad = _finish(alo, ahi, D, e1, e2, wide, A[2, j], c, ci)
                if bad and w != 0.0:
                    V[j] = w * (A[2, j] * _mean_sigmoid_ref(A[0, j], A[1, j]))
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        s3 = 0.0
        for j in range(0, m, 4):
            s0 += V[j]
            s1 += V[j + 1]
            s2 += V[j + 2]
            s3 += V[j + 3]
        return (s0 + s1) + (s2 + s3)

    @_njit(error_model="numpy")
    def _ray_setup(o_w, d_w, tmin, tmax, M, r):
        """World ray r -> (ok, index-space origin, direction per unit world arc length,
        s_min, s_max): the arithmetic of :func:`.closed_form._rays_to_index` in the same
        order (no FMA contraction: compiled without fastmath), so faces match bit for bit."""
        a0, a1, a2 = d_w[r, 0], d_w[r, 1], d_w[r, 2]
        big = max(abs(a0), max(abs(a1), abs(a2)))
        if not (big > 0.0):
            return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        a0 = a0 / big
        a1 = a1 / big
        a2 = a2 / big
        nrm = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        a0 = a0 / nrm
        a1 = a1 / nrm
        a2 = a2 / nrm
        dlen = big * nrm
        p0, p1, p2 = o_w[r, 0], o_w[r, 1], o_w[r, 2]
        ox = p0 * M[0, 0] + p1 * M[0, 1] + p2 * M[0, 2] + M[0, 3]
        oy = p0 * M[1, 0] + p1 * M[1, 1] + p2 * M[1, 2] + M[1, 3]
        oz = p0 * M[2, 0] + p1 * M[2, 1] + p2 * M[2, 2] + M[2, 3]
        dx = a0 * M[0, 0] + a1 * M[0, 1] + a2 * M[0, 2]
        dy = a0 * M[1, 0] + a1 * M[1, 1] + a2 * M[1, 2]
        dz = a0 * M[2, 0] + a1 * M[2, 1] + a2 * M[2, 2]
        smin = tmin * dlen
        smin = 0.0 if (smin != smin or smin < 0.0) else smin
        smax = tmax * dlen
        smax = np.inf if smax != smax else smax
        return True, ox, oy, oz, dx, dy, dz, smin, smax

    @_njit(inline="always")
    def _axis_cell(P, o, d, inv, t0):
        """Lattice cell along one axis at t0 and the time of its exit plane (inf if parallel)."""
        n = P.size - 1
        if d == 0.0:                       # parallel: lo <= o < hi, the outermost upper face closed
            c = n - 1
            for i in range(1, n):
                if o < P[i]:
                    c = i - 1
                    break
            return c, np.inf
        if d > 0.0:                        # last plane with T <= t0
            c = 0
            for i in range(1, n):
                if (P[i] - o) * inv <= t0:
                    c = i
            return c, (P[c + 1] - o) * inv
        c = n - 1                          # first cell whose lower plane has T <= t0
        for i in range(n - 1, 0, -1):
            if (P[i] - o) * inv > t0:
                break
            c = i - 1
        return c, (P[c] - o) * inv

    @_njit(cache=True, fastmath=_FLAGS, error_model="numpy")
    def _trace_rays(first, last, o_w, d_w, tmin, tmax, M, px, py, pz, cell_net, net_lo, net_sc, net_c,
                    net_off, net_hp, W, w2s, hmax, out, C, CI):
        """Rays first..last-1, one at a time: setup, union slab test, lattice DDA, net segments."""
        nx = px.size - 1
        ny = py.size - 1
        nz = pz.size - 1
        cap = (nx + ny + nz + 1) * hmax + _BATCH        # units a ray can queue (cells crossed x hmax)
        A = np.zeros((4, cap))
        V = np.empty(cap)
        c, ci = _consts(C, CI)
        for r in range(first, last):
            out[r] = 0.0
            ok, ox, oy, oz, dx, dy, dz, t0, t1 = _ray_setup(o_w, d_w, tmin[r], tmax[r], M, r)
            if not ok:
                continue
            # |d| < 1e-300 is parallel to the planes (the reference's rule)
            dx = 0.0 if abs(dx) < 1e-300 else dx
            dy = 0.0 if abs(dy) < 1e-300 else dy
            dz = 0.0 if abs(dz) < 1e-300 else dz
            ix = 1.0 / dx if dx != 0.0 else 0.0
            iy = 1.0 / dy if dy != 0.0 else 0.0
            iz = 1.0 / dz if dz != 0.0 else 0.0
            # slab test against the union box (closed faces)
            miss = False
            for j in range(3):
                P = px if j == 0 else (py if j == 1 else pz)
                o = ox if j == 0 else (oy if j == 1 else oz)
                d = dx if j == 0 else (dy if j == 1 else dz)
                inv = ix if j == 0 else (iy if j == 1 else iz)
                if d == 0.0:
                    if o < P[0] or o > P[P.size - 1]:
                        miss = True
                else:
                    ta = (P[0] - o) * inv
                    tb = (P[P.size - 1] - o) * inv
                    t0 = max(t0, min(ta, tb))
                    t1 = min(t1, max(ta, tb))
            if miss or not (t1 > t0) or not (np.isfinite(t0) and np.isfinite(t1)):
                continue
            cx, tx = _axis_cell(px, ox, dx, ix, t0)
            cy, ty = _axis_cell(py, oy, dy, iy, t0)
            cz, tz = _axis_cell(pz, oz, dz, iz, t0)
            sx = 1 if dx > 0.0 else -1
            sy = 1 if dy > 0.0 else -1
            sz = 1 if dz > 0.0 else -1
            s = 0.0
            cur = -1               # net of the open segment [seg0, t]
            seg0 = t0
            t = t0
            m = 0                  # queued units
            while True:
                b = cell_net[cx, cy, cz]
                if b != cur:
                    if cur >= 0 and t > seg0:
                        L = t - seg0
                        m = _gather(W, w2s, net_off[cur], net_hp[cur], net_lo[cur], net_sc[cur],
                                    ox, oy, oz, dx, dy, dz, seg0, L, A, m)
                        s += L * net_c[cur]
                    cur = b
                    seg0 = t
                tn, axis = next_crossing(tx, ty, tz)
                if tn >= t1:
                    t = t1
                    break
                t = tn
                if axis == 0:
                    cx += sx
                    if cx < 0 or cx >= nx:
                        break
                    tx = (px[cx + 1] - ox) * ix if dx > 0.0 else (px[cx] - ox) * ix
                elif axis == 1:
                    cy += sy
                    if cy < 0 or cy >= ny:
                        break
                    ty = (py[cy + 1] - oy) * iy if dy > 0.0 else (py[cy] - oy) * iy
                else:
                    cz += sz
                    if cz < 0 or cz >= nz:
                        break
                    tz = (pz[cz + 1] - oz) * iz if dz > 0.0 else (pz[cz] - oz) * iz
            if cur >= 0 and t > seg0:
                L = t - seg0
                m = _gather(W, w2s, net_off[cur], net_hp[cur], net_lo[cur], net_sc[cur],
                            ox, oy, oz, dx, dy, dz, seg0, L, A, m)
                s += L * net_c[cur]
            if m:
                mp = -(-m // _BATCH) * _BATCH
                for j in range(m, mp):        # zero-weight padding lanes (flagged, never counted)
                    A[0, j] = 0.0
                    A[1, j] = 0.0
                    A[2, j] = 0.0
                    A[3, j] = 0.0
                s += _units_sum(A, V, mp, c, ci)
            out[r] = s

    @_njit(parallel=True, cache=True)
    def _trace(o_w, d_w, tmin, tmax, M, px, py, pz, cell_net, net_lo, net_sc, net_c, net_off, net_hp,
               W, w2s, hmax, out, C, CI):
        """All rays, in parallel tasks of _RAYS_PER_TASK rays."""
        nrays = o_w.shape[0]
        ntask = (nrays + _RAYS_PER_TASK - 1) // _RAYS_PER_TASK
        for task in _prange(ntask):
            _trace_rays(task * _RAYS_PER_TASK, min(nrays, (task + 1) * _RAYS_PER_TASK), o_w, d_w, tmin, tmax, M,
                        px, py, pz, cell_net, net_lo, net_sc, net_c, net_off, net_hp, W, w2s, hmax, out, C, CI)
