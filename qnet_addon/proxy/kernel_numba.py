"""Compiled closed-form ray integrals of a proxy (numba): one pass per ray.

The same integral as :func:`.closed_form.proxy_optical_depth` (the NumPy
reference, which stays the fallback), organised for the hardware:

* **Ray setup as one SIMD pass** per block of rays (:func:`_setup_block`):
  direction normalisation, index-space transform, reciprocals and the slab
  test against the union box, with the reference's arithmetic in the same
  order and without FMA contraction, as selects, so 8 rays share each
  division (scalar, its divisions and square root were a ~70-cycle latency
  chain per ray).  Its output rows sit at a constant stride: with 12 rows at
  run-time strides LLVM gave up on the alias checks and left it scalar.
* **Coarse DDA over the brick lattice.**  The distinct face planes of all
  nets form a rectilinear lattice; each lattice cell holds one net or none.
  A ray steps through the lattice cells it crosses (Amanatides-Woo over the
  planes, :func:`..walk.next_crossing`), so empty bricks and bricks the ray
  misses cost nothing, and there is no slab test against every brick.  The
  crossing times are ``(plane - x_o) * (1 / d)`` exactly like the
  reference's shared-plane slab tests (the first cell from a branch-free
  count of them, which are monotone), so each net's sub-domain [t0, t1] is
  the reference's, bit for bit; faces follow the same rule (bricks own their
  lower faces, the union's outer upper faces are closed; direction
  components below 1e-300 are parallel).
* **Units queued across rays.**  Per net segment the units' a0, delta and
  y_scale w2 L are written by :func:`_gather_block`, explicit 8-lane LLVM
  vector code over one contiguous record per net (:class:`_Pack`: its box,
  scale, constant and weight rows on adjacent cache lines; rows of 8 or more
  units padded to a multiple of 8); the queue collects the units of many rays (_QUEUE) and one
  branch-free loop over all of them evaluates ``y_scale w2 L g``.  LLVM
  vectorises that loop 8 lanes x 4 interleaved, so its vector body needs 32
  lanes: loops over one ray's units (28 on average on the bench proxies,
  9 on small auto fits) or one net's (8-64) mostly ran in the scalar
  remainder.  Each ray's units are then summed in a fixed order (8 partial
  sums over its own lanes, one vector add per 8, :func:`_add_block`), so a
  ray's bits do not depend on the rays queued with it, nor on how a render
  splits its rays.
* **512-bit vectors.**  numba targets the host CPU (here "rocketlake", whose
  LLVM tuning prefers 256-bit vectors); :func:`_wide_vectors` sets the
  function attribute ``prefer-vector-width=512`` on the kernels, which
  doubles the lanes of the unit loop (bench/bench_kernels.py counts the zmm
  instructions of the compiled loops rather than assuming them).
* **The mean sigmoid without libm.**  Per unit, with a_lo <= a_hi the
  pre-activations at the segment's ends and D = a_hi - a_lo:

  - main form (D <= 40, a_lo >= -600): ``g = log1p(expm1(D) sigmoid(a_lo)) / D``
    (the reference's formula);
  - wide form (D > 40 or a_lo < -600; fitted nets have |W1| ~ 1e5, so 10-20 %
    of their units are steps this wide): ``g D = relu(a_hi) - relu(a_lo)
    + log1p((e^-|a_hi| - e^-|a_lo|) / (1 + e^-|a_lo|))``, the softplus
    difference, whose cancellation is harmless there;

  both with exp, expm1 and log1p written as float64 polynomials (exponents
  by bit casts; one range reduction gives exp or expm1; exp arguments
  clamped at -600, and log1p(f) = f for |f| < 1e-20, so no lane underflows
  into the subnormal range, whose microcode assists cost ~100 cycles), one
  division per unit for sigmoid, log1p and ``/ D`` together (see
  :func:`_finish`), and the lane's form chosen by selects, so the loop stays
  SIMD.  A plain numba loop calling libm costs ~40 ns per unit and does not
  vectorise.

Error bound.  Per unit: exp and expm1 are Taylor series to degree 12 on
|r| <= ln2/2 after exact Cody-Waite reduction (truncation < 2e-16), log1p is
fdlibm's polynomial (< 2^-58) in s = f / (2 + f) after an exact exponent
split (its correction term, dropped, moves it by < 2.3e-16 absolute), with s
and 1/D from one division (a few roundings more than fdlibm's s: a few ulp
of the result); g is within 1e-14 relative, plus the conditioning of
rounding a_lo itself (|a_lo| ulp, shared by any
float64 implementation), or within 1e-250 absolute where g < e^-600 (the
clamps); tests/test_qnet_kernel.py checks this against mpmath over |delta|
in [0, 1e7] and |a0| up to 1e6.  Lanes with D < 1e-290 (zero slopes) or
whose expm1(D) sigmoid(a_lo) underflows are flagged (NaN in the queue) and
recomputed by the reference's formulas (libm; midpoint series).  Per ray,
|tau - tau_ref| <= sum_k |term_k| (e_k + e_ref,k) + the two summations'
rounding, e ~ 1e-14: the contract (1e-6 relative or 1e-9 absolute) holds
while the cancellation sum_k |term_k| / |tau| stays below ~1e7.  On the
auto fit of smoke128 that ratio is 85 at the median, 3.6e4 at the 99th
percentile and 2e6 at the 99.9th (bench/bench_kernels.py); the measured
agreement is |diff| <= 2e-5 of the tolerance.

Float32 is rejected for the same reason, by those numbers: a float32 unit
(6e-8 relative at best, 2.2x faster in NumPy) meets 1e-6 only on rays whose
cancellation ratio is below ~10, and the median ray's is 85.  A per-ray
error certificate with a float64 fallback would send almost every ray to
the fallback, so it would only add the float32 pass to the cost.

Measured (bench/bench_kernels.py, one core of this 2-core Xeon, CPU time,
min of 7 round-robin, load average 1.4-1.5; old = this module at 2c1ed6b,
in the same process):

  ========================================  ======  ======
  ns per ray x unit                          old     new
  ========================================  ======  ======
  plume, bricks 4x4x4 x 16 units (28/ray)     9.4     4.7
  smoke128, auto fit: 1754 nets of 8-64       12.0    6.0
  unit loop alone (queued lanes of smoke128)  5.4     3.0
  ========================================  ======  ======

On a CPU without AVX-512 (a 2-core AMD EPYC with AVX2 only,
bench/results/kernels_epyc_avx2.json) the same code costs 8.5 ns per unit
in the loop alone and 10.6 / 12.3 ns per ray x unit on the plume / smoke128
proxies: its 8-lane vectors split into two 256-bit halves.  Asking LLVM for
256-bit vectors there instead (``prefer-vector-width=256``) measured the
same (8.4 against 8.8 ns per unit).  NumPy's float64 unit formula costs
33 ns per unit on that CPU (scalar), so the kernel stays 10x faster than
the reference.

Where the time goes (plume proxy, an rdtsc-instrumented copy, 5.5 ns in
all): unit loop 2.8, lattice walk and gathers 1.0, first lattice cell 0.4,
per-ray sums 0.3, ray setup 0.3, the rest (call, rays that miss, the
counters) 0.8.  The unit loop is near the machine's limit for this formula:
about 100 vector ops per lane (two range-reduced degree-12 polynomials,
log1p, selects) at the measured 512-bit FMA throughput (0.022 ns per lane)
is ~2.2 ns per lane; the compiled loop has ~157 vector instructions per 8
lanes, a quarter of them register copies and reloads (LLVM interleaves 4
vectors and keeps the 38 constants in registers).  Its divisions are not
the limit: a 512-bit division costs ~28 cycles per 8 lanes (1.1 ns per
lane) on the divider, beside the other ports, and going from two divisions
per unit to one (log1p's s = (U - E) / (U + E) needs no 1/den) moved the
loop by less than the run-to-run noise; Newton reciprocals (from a bit-trick
or a float32 seed) made it slower (more ops on the same ports), and so did
Estrin instead of Horner, splitting the loop in two passes, and literal
constants (fewer copies, but LLVM then interleaves only 2 vectors); a lower
polynomial degree (2 FMAs fewer per exp) was within the noise.  The issue's
<= 3 ns per ray x unit, with the rest near its 1.8 ns, would need the unit
loop alone at ~1.3 ns, ~60 vector ops per lane instead of ~100: three
float64 transcendentals per unit do not fit in that, and float32 ones are
ruled out by the cancellation above.

On sparse proxies of many tiny nets the per-segment work, not the unit
loop, is the cost.  smoke256's auto fit at a 6 % target (40,905 nets of 2
units, 640 x 360 camera rays, one core): 47 ms per frame in the kernel, of
which 7 ms ray setup, first cells and flushes, 16 ms the lattice walk (103
cells per ray, 0.66 ns each), 25 ms gathers and units (4.1 segments and 8.2
units per ray).  One contiguous record per net (:class:`_Pack`) took it to
41 ms (1.10-1.15x, bit for bit the same tau; the plume's 16-unit bricks and
smoke128's auto fit within +-2 %).  Tried and dropped: crossing empty 2^S
blocks of lattice cells in one step, as the DDA does (S = 1, 2, 3: 0.76-0.88x;
per cell the walk is already cheaper than the per-axis plane loops a jump
needs).

The packed arrays are built once per :class:`Proxy` and kept on it
(``_kernel_pack``), keyed by the identity of its nets and the count of
attribute assignments on any :class:`.model.Net`; assigning new arrays or
nets re-packs, editing an array in place does not (call :func:`clear_pack`).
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
    1e-290, 700.0, -708.0, -600.0,  # 25-28: range of the batch formula (27: exp arguments clamped here)
    1e-280,                         # 29: below, expm1(D) sigmoid(a_lo) has lost digits to underflow
    40.0, -600.0,                   # 30-31: the wide form beyond
    0.70710678118654752440,         # 32: sqrt(1/2)
])
_ICONSTS = np.array([0x4338000000000000,                   # 0: bits of SHIFT
                     1023,                                 # 1: exponent bias
                     0x3ff0000000000000 - 0x3fe6a09e667f3bcd,   # 2: moves sqrt(1/2) to 1
                     0x000fffffffffffff,                   # 3: mantissa
                     0x3fe6a09e667f3bcd], dtype=np.int64)   # 4: bits of sqrt(1/2)
_LANES = 8              # float64 lanes of one AVX-512 register: the SIMD loops' block
_QPAD = 32              # the unit loop's vector body (8 lanes x 4 interleaved): the queue is padded to it
_QUEUE = 1024           # units queued (from many rays) per evaluation of the unit loop
_REC_HEAD = 8            # floats before a net's weights in its record: lo, scale, const, H
_RAYS_PER_TASK = 256     # rays per parallel task (one scratch accumulator each)


def available() -> bool:
    """True when the compiled kernel can run (numba imports)."""
    return _numba is not None


# --------------------------------------------------------------------------
# Packing a proxy into flat arrays
# --------------------------------------------------------------------------
class _Pack:
    """A proxy as the kernel reads it: lattice planes, cell -> record map and one record per net.

    A net's record is contiguous, so a segment's gather touches one run of cache lines (a
    2-unit net: 2 lines; with the weights in 5 rows across all nets and the box, scale and
    constant in 4 more arrays it was 9 lines from 9 places, each a cache miss on a proxy of
    40,000 nets): ``[lo (3), scale (3), const, H, W1x, W1y, W1z, b1, y_scale w2]``, started on
    a 64-byte boundary, the five rows of H units at the stride :func:`_row_stride`.  A block
    load of 8 units reads up to 7 floats past its row (into the next row or record, or the
    array's slack); those lanes are never summed (the queue advances by H)."""

    def __init__(self, proxy):
        nets = proxy.nets
        self.planes = [np.unique(np.concatenate([[n.lo[j] for n in nets], [n.hi[j] for n in nets]]))
                       for j in range(3)]
        dims = tuple(len(p) - 1 for p in self.planes)
        size = [-(-(_REC_HEAD + 5 * _row_stride(n.hidden)) // _LANES) * _LANES for n in nets]
        start = np.concatenate([[0], np.cumsum(size)]).astype(np.int64)
        total = int(start[-1])
        cell_rec = np.full(dims, -1, dtype=np.int32 if total < 2 ** 31 - _LANES else np.int64)
        self.overlap = False
        R = _aligned_zeros((total + _LANES,))
        for b, net in enumerate(nets):
            sl = tuple(slice(int(np.searchsorted(self.planes[j], net.lo[j])),
                             int(np.searchsorted(self.planes[j], net.hi[j]))) for j in range(3))
            if np.any(cell_rec[sl] >= 0):
                self.overlap = True
            k = int(start[b])
            cell_rec[sl] = k
            h = net.hidden
            R[k:k + 3] = net.lo
            R[k + 3:k + 6] = 2.0 / (net.hi - net.lo)      # the reference's normalisation
            R[k + 6] = net.y_shift + net.y_scale * net.b2
            R[k + 7] = h
            w, st = k + _REC_HEAD, _row_stride(h)
            for r, row in enumerate((net.W1[:, 0], net.W1[:, 1], net.W1[:, 2], net.b1, net.y_scale * net.w2)):
                R[w + r * st:w + r * st + h] = row
        self.cell_rec = cell_rec
        self.R = R
        self.hmax = -(-max(n.hidden for n in nets) // _LANES) * _LANES


def _row_stride(h):
    """Floats between a record's weight rows: H below _LANES (a 2-unit net's rows share a cache
    line), else H padded to a multiple of _LANES (every block load starts on a cache line: split
    loads cost the gather about a third more)."""
    return h if h < _LANES else -(-h // _LANES) * _LANES


def _aligned_zeros(shape):
    """np.zeros(shape) whose data starts on a 64-byte boundary (rows too, when the last axis is a
    multiple of 8)."""
    n = int(np.prod(shape))
    buf = np.zeros(n + _LANES)
    k = (-buf.ctypes.data % 64) // 8
    return buf[k:k + n].reshape(shape)


def _pack_key(proxy):
    """The nets (by identity) and the count of attribute assignments on any Net: a new net, a
    reordered list or a new weight array gives a new key.  (Comparing every net's arrays took
    0.4 ms per call on a proxy of 1754 nets.)"""
    return proxy.nets_key()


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
               pack.planes[0], pack.planes[1], pack.planes[2], pack.cell_rec, pack.R, pack.hmax, tau,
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

    @_intrinsic
    def _wide_vectors(typingctx):
        """Let LLVM vectorise the calling function's loops with 512-bit registers.  Its cost model
        for this CPU (rocketlake: "prefer-256-bit") otherwise picks 4 float64 lanes of 8."""
        def codegen(context, builder, signature, args):
            set.add(builder.function.attributes, '"prefer-vector-width"="512"')   # (a string attribute)
            return context.get_dummy_value()
        return _numba.types.none(), codegen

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
    def _finish(alo, ahi, D, e1, e2, wide, c, ci):
        """(g, flagged), with one division.

        Main:  g D = log1p(z), z = expm1(D) sigmoid(a_lo) = N / den, N = e2 num, den = 1 + e1.
        Wide:  g D = softplus(a_hi) - softplus(a_lo) = relu(a_hi) - relu(a_lo) + log1p(z),
               z = (e2 - e1) / den, whose cancellation is harmless for D > 40 (and whose value
               is < e^-600 otherwise).

        log1p(z) as fdlibm's log: 1 + z = U / den (U = den + N) = 2^k (1 + f) with 1 + f in
        [sqrt(1/2), sqrt(2)), s = f / (2 + f), log1p(z) = k ln2 + 2s + s R(s^2).  k comes from
        U's exponent and one comparison with den (no division), and s without f:
        s = (U - E) / (U + E) with E = den 2^k (U - E exact, Sterbenz); for k = 0,
        s = N / (2 den + N) from N itself, exact to its rounding.  (Rounding U moves log1p by
        < 2.3e-16 absolute when k != 0, fdlibm's dropped correction term.)  The division
        r = 1 / (D (U + E)) gives both s = (U - E) D r and 1 / D = (U + E) r."""
        one = c[22]
        num = one if alo >= 0.0 else e1
        den = one + e1
        N = (e2 - e1) if wide else e2 * num
        U = den + N
        b = _f2i(U) + ci[2]
        kU = (b >> 52) - ci[1]
        mU = _i2f((b & ci[3]) + ci[4])               # U = 2^kU mU, mU in [sqrt(1/2), sqrt(2))
        k = kU - (1 if mU < den * c[32] else 0)      # U / den = 2^k (1 + f)
        E = den * _i2f((k + ci[1]) << 52)
        k0 = k == 0
        sn = N if k0 else U - E
        sd = (den + den) + N if k0 else U + E
        r = one / (max(D, c[25]) * sd)
        s = sn * (D * r)
        ss = 0.0 if abs(s) < 1e-20 else s            # 2s is log1p there; keeps s^4 clear of underflow
        z2 = ss * ss
        w = z2 * z2
        t1 = w * (c[16] + w * (c[18] + w * c[20]))
        t2 = z2 * (c[15] + w * (c[17] + w * (c[19] + w * c[21])))
        kf = float(k)
        lg = kf * c[13] + ((s + s) + (s * (t1 + t2) + kf * c[14]))
        relu_diff = (D if alo >= 0.0 else max(ahi, 0.0)) if wide else 0.0
        flagged = (D < c[25]) | ((N < c[29] * den) & ~wide)
        return (relu_diff + lg) * (sd * r), flagged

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
             C[30], C[31], C[32])
        ci = (CI[0], CI[1], CI[2], CI[3], CI[4])
        return c, ci

    @_njit(cache=True, fastmath=_FLAGS, error_model="numpy")
    def _mean_sigmoid_array(a0, delta, out, C, CI):
        c, ci = _consts(C, CI)
        for i in range(a0.size):
            alo, ahi, D, e1, e2, wide = _exps(a0[i], delta[i], c, ci)
            v, bad = _finish(alo, ahi, D, e1, e2, wide, c, ci)
            out[i] = _mean_sigmoid_ref(a0[i], delta[i]) if bad else v

    @_intrinsic
    def _gather_block(typingctx, R, i, h, Q, j, u0x, u0y, u0z, udx, udy, udz, L):
        """Units i..i+7 of a record's weights (rows W1x, W1y, W1z, b1, y_scale w2 at R[i + r h],
        h the row stride) over one ray segment, as one SIMD register per quantity: Q[0, j:j+8] =
        a0 (eq 2.14: W1 . u0 + b1), Q[1, j:j+8] = delta (W1 . u_d L), Q[2, j:j+8] = y_scale w2 L.
        Written as LLVM vector code because the loop vectoriser leaves loops of 8-32 iterations
        scalar (its vector body takes 32 lanes)."""
        sig = _numba.types.none(R, i, h, Q, j, u0x, u0y, u0z, udx, udy, udz, L)

        def codegen(context, builder, signature, args):
            set.add(builder.function.attributes, '"prefer-vector-width"="512"')
            r_arr = context.make_array(signature.args[0])(context, builder, args[0])
            q_arr = context.make_array(signature.args[3])(context, builder, args[3])
            qn = builder.extract_value(q_arr.shape, 1)
            f64 = _ir.DoubleType()
            vt = _ir.VectorType(f64, _LANES)
            i, h, j = args[1], args[2], args[4]

            def load(row):
                at = builder.add(i, builder.mul(h, _ir.Constant(h.type, row)))
                return builder.load(builder.bitcast(builder.gep(r_arr.data, [at]), vt.as_pointer()), align=8)

            def store(v, row):
                at = builder.add(builder.mul(qn, _ir.Constant(qn.type, row)), j)
                builder.store(v, builder.bitcast(builder.gep(q_arr.data, [at]), vt.as_pointer()), align=8)

            def splat(x):
                v = builder.insert_element(_ir.Constant(vt, _ir.Undefined), x, _ir.Constant(_ir.IntType(32), 0))
                return builder.shuffle_vector(v, _ir.Constant(vt, _ir.Undefined),
                                              _ir.Constant(_ir.VectorType(_ir.IntType(32), _LANES), [0] * _LANES))

            fma_fn = builder.module.globals.get("llvm.fma.v8f64") or _ir.Function(
                builder.module, _ir.FunctionType(vt, [vt, vt, vt]), "llvm.fma.v8f64")

            def fma(a, b, c):
                return builder.call(fma_fn, [a, b, c])

            wx, wy, wz, b, w2 = (load(r) for r in range(5))
            ux, uy, uz, dx, dy, dz, ll = (splat(a) for a in args[5:])
            a0 = builder.fadd(fma(uz, wz, fma(uy, wy, builder.fmul(ux, wx))), b)
            delta = builder.fmul(fma(dz, wz, fma(dy, wy, builder.fmul(dx, wx))), ll)
            store(a0, 0)
            store(delta, 1)
            store(builder.fmul(w2, ll), 2)
            return context.get_dummy_value()
        return sig, codegen

    @_intrinsic
    def _add_block(typingctx, ACC, V, j, n):
        """ACC[0:8] += V[j:j+8], lanes k >= n counting 0 (V is readable 8 past its last lane):
        one vector add per 8 units of a ray, in a fixed order."""
        sig = _numba.types.none(ACC, V, j, n)

        def codegen(context, builder, signature, args):
            set.add(builder.function.attributes, '"prefer-vector-width"="512"')
            acc = context.make_array(signature.args[0])(context, builder, args[0])
            v = context.make_array(signature.args[1])(context, builder, args[1])
            vt = _ir.VectorType(_ir.DoubleType(), _LANES)
            it = _ir.VectorType(args[3].type, _LANES)
            pacc = builder.bitcast(acc.data, vt.as_pointer())
            x = builder.load(builder.bitcast(builder.gep(v.data, [args[2]]), vt.as_pointer()), align=8)
            nv = builder.insert_element(_ir.Constant(it, _ir.Undefined), args[3], _ir.Constant(_ir.IntType(32), 0))
            nv = builder.shuffle_vector(nv, _ir.Constant(it, _ir.Undefined),
                                        _ir.Constant(_ir.VectorType(_ir.IntType(32), _LANES), [0] * _LANES))
            keep = builder.icmp_signed("<", _ir.Constant(it, list(range(_LANES))), nv)
            x = builder.select(keep, x, _ir.Constant(vt, [0.0] * _LANES))
            builder.store(builder.fadd(builder.load(pacc, align=8), x), pacc, align=8)
            return context.get_dummy_value()
        return sig, codegen

    _row_stride_nb = _njit(inline="always")(_row_stride)    # the packer's stride rule, compiled

    @_njit(inline="always")
    def _gather(R, k, ox, oy, oz, dx, dy, dz, ta, L, Q, j):
        """Queue the units of the net whose record starts at R[k] over the ray segment [ta, ta + L]
        at Q[:, j:]: rows get each unit's a0, delta and y_scale w2 L, in blocks of _LANES (the
        last block's lanes past the net's H units are overwritten by the next net).  Returns H,
        by which the caller advances j."""
        h = int(R[k + 7])
        st = _row_stride_nb(h)
        udx = dx * R[k + 3]
        udy = dy * R[k + 4]
        udz = dz * R[k + 5]
        u0x = ((ox - R[k]) * R[k + 3] - 1.0) + ta * udx     # normalised start of the sub-domain
        u0y = ((oy - R[k + 1]) * R[k + 4] - 1.0) + ta * udy
        u0z = ((oz - R[k + 2]) * R[k + 5] - 1.0) + ta * udz
        w = k + _REC_HEAD
        for k0 in range(0, h, _LANES):
            _gather_block(R, w + k0, st, Q, j + k0, u0x, u0y, u0z, udx, udy, udz, L)
        return h

    @_njit(fastmath=_FLAGS, error_model="numpy")
    def _units_eval(Q, V, m, C, CI):
        """V[j] = y_scale w2 L g for the m queued units (rows of Q as _gather writes them; m a
        multiple of _QPAD, the tail zero units): one branch-free loop over the queued units of
        many rays, which LLVM vectorises with 512-bit registers.  Flagged lanes get NaN
        (or 0 for zero units); returns their count."""
        _wide_vectors()
        c, ci = _consts(C, CI)
        nbad = 0
        for j in range(m):
            alo, ahi, D, e1, e2, wide = _exps(Q[0, j], Q[1, j], c, ci)
            v, bad = _finish(alo, ahi, D, e1, e2, wide, c, ci)
            w = Q[2, j]
            flag = bad & (w != 0.0)
            V[j] = np.nan if flag else (0.0 if bad else w * v)
            nbad += 1 if flag else 0
        return nbad

    @_njit(inline="always")
    def _flush(Q, V, ACC, m, start, const, r0, r1, out, C, CI):
        """Evaluate the queue (rays r0..r1-1, ray r's units at start[r - r0]..start[r - r0 + 1])
        and write out[r] = const + its units' sum, in a fixed order per ray (8 partial sums over
        the ray's own units, _add_block), so a ray's bits do not depend on the rays queued with it."""
        mp = -(-m // _QPAD) * _QPAD
        for j in range(m, mp):
            Q[0, j] = 0.0
            Q[1, j] = 0.0
            Q[2, j] = 0.0
        nbad = _units_eval(Q, V, mp, C, CI)
        if nbad:
            for j in range(m):
                if V[j] != V[j]:
                    V[j] = Q[2, j] * _mean_sigmoid_ref(Q[0, j], Q[1, j])
        for r in range(r0, r1):
            a = start[r - r0]
            b = start[r - r0 + 1]
            for k in range(_LANES):
                ACC[k] = 0.0
            for j in range(a, b, _LANES):
                _add_block(ACC, V, j, b - j)
            out[r] = const[r - r0] + (((ACC[0] + ACC[1]) + (ACC[2] + ACC[3])) + ((ACC[4] + ACC[5]) + (ACC[6] + ACC[7])))

    @_njit(error_model="numpy")
    def _setup_block(o_w, d_w, tmin, tmax, M, px, py, pz, S):
        """Up to _RAYS_PER_TASK rays (o_w, d_w flattened, xyz per ray; slices indexed from 0)
        -> rows of S (row i at S[i * _RAYS_PER_TASK:], a constant stride, so LLVM proves the rows
        apart instead of giving up on run-time alias checks): index-space origin (0-2),
        direction (3-5, components below 1e-300 zeroed: parallel, the reference's rule), their
        reciprocals (6-8, 0 where parallel), the range [t0, t1] clipped to the union box (9, 10;
        closed faces) and 1.0 where the ray crosses it, else 0.0 (11).  The arithmetic of
        closed_form._rays_to_index and of its slab tests in the same order and without contraction,
        as selects instead of branches, so this loop runs in SIMD lanes (its divisions and square
        root, a latency chain of some 70 cycles per ray when scalar, overlap across rays)."""
        _wide_vectors()
        P0x = px[0]
        P1x = px[px.size - 1]
        P0y = py[0]
        P1y = py[py.size - 1]
        P0z = pz[0]
        P1z = pz[pz.size - 1]
        for r in range(tmin.size):
            a0, a1, a2 = d_w[3 * r], d_w[3 * r + 1], d_w[3 * r + 2]
            big = max(abs(a0), max(abs(a1), abs(a2)))
            ok = big > 0.0
            a0 = a0 / big
            a1 = a1 / big
            a2 = a2 / big
            nrm = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
            a0 = a0 / nrm
            a1 = a1 / nrm
            a2 = a2 / nrm
            dlen = big * nrm
            p0, p1, p2 = o_w[3 * r], o_w[3 * r + 1], o_w[3 * r + 2]
            ox = p0 * M[0, 0] + p1 * M[0, 1] + p2 * M[0, 2] + M[0, 3]
            oy = p0 * M[1, 0] + p1 * M[1, 1] + p2 * M[1, 2] + M[1, 3]
            oz = p0 * M[2, 0] + p1 * M[2, 1] + p2 * M[2, 2] + M[2, 3]
            dx = a0 * M[0, 0] + a1 * M[0, 1] + a2 * M[0, 2]
            dy = a0 * M[1, 0] + a1 * M[1, 1] + a2 * M[1, 2]
            dz = a0 * M[2, 0] + a1 * M[2, 1] + a2 * M[2, 2]
            t0 = tmin[r] * dlen
            t0 = 0.0 if (t0 != t0 or t0 < 0.0) else t0
            t1 = tmax[r] * dlen
            t1 = np.inf if t1 != t1 else t1
            dx = 0.0 if abs(dx) < 1e-300 else dx
            dy = 0.0 if abs(dy) < 1e-300 else dy
            dz = 0.0 if abs(dz) < 1e-300 else dz
            ix = 1.0 / (dx if dx != 0.0 else 1.0)
            iy = 1.0 / (dy if dy != 0.0 else 1.0)
            iz = 1.0 / (dz if dz != 0.0 else 1.0)
            ix = ix if dx != 0.0 else 0.0
            iy = iy if dy != 0.0 else 0.0
            iz = iz if dz != 0.0 else 0.0
            # slab test against the union box (closed faces); a parallel axis only tests the origin
            ta = (P0x - ox) * ix
            tb = (P1x - ox) * ix
            t0 = max(t0, min(ta, tb)) if dx != 0.0 else t0
            t1 = min(t1, max(ta, tb)) if dx != 0.0 else t1
            ta = (P0y - oy) * iy
            tb = (P1y - oy) * iy
            t0 = max(t0, min(ta, tb)) if dy != 0.0 else t0
            t1 = min(t1, max(ta, tb)) if dy != 0.0 else t1
            ta = (P0z - oz) * iz
            tb = (P1z - oz) * iz
            t0 = max(t0, min(ta, tb)) if dz != 0.0 else t0
            t1 = min(t1, max(ta, tb)) if dz != 0.0 else t1
            miss = (((dx == 0.0) & ((ox < P0x) | (ox > P1x))) | ((dy == 0.0) & ((oy < P0y) | (oy > P1y)))
                    | ((dz == 0.0) & ((oz < P0z) | (oz > P1z))))
            live = ok & ~miss & (t1 > t0) & (abs(t0) < np.inf) & (abs(t1) < np.inf)
            k = r
            S[0 * _RAYS_PER_TASK + k] = ox
            S[1 * _RAYS_PER_TASK + k] = oy
            S[2 * _RAYS_PER_TASK + k] = oz
            S[3 * _RAYS_PER_TASK + k] = dx
            S[4 * _RAYS_PER_TASK + k] = dy
            S[5 * _RAYS_PER_TASK + k] = dz
            S[6 * _RAYS_PER_TASK + k] = ix
            S[7 * _RAYS_PER_TASK + k] = iy
            S[8 * _RAYS_PER_TASK + k] = iz
            S[9 * _RAYS_PER_TASK + k] = t0
            S[10 * _RAYS_PER_TASK + k] = t1
            S[11 * _RAYS_PER_TASK + k] = 1.0 if live else 0.0

    @_njit(inline="always")
    def _axis_cell(P, o, d, inv, t0):
        """Lattice cell along one axis at t0 and the time of its exit plane (inf if parallel).

        Parallel (d = 0): lo <= o < hi, the outermost upper face closed: the count of inner
        planes at or below o.  d > 0: the last plane with T <= t0 (T = (P[i] - o) * inv, the
        crossing time the walk uses).  d < 0: the first cell whose lower plane has T <= t0.  T is
        monotone in i (correctly rounded operations are), so each rule is a count of the inner
        planes 1..n-1 that pass a test: a loop without branches (a binary search mispredicts
        about every other step)."""
        n = P.size - 1
        cnt = 0
        if d == 0.0:
            for i in range(1, n):
                cnt += 1 if P[i] <= o else 0
            return cnt, np.inf
        for i in range(1, n):
            cnt += 1 if (P[i] - o) * inv <= t0 else 0
        if d > 0.0:
            return cnt, (P[cnt + 1] - o) * inv
        c = n - 1 - cnt
        return c, (P[c] - o) * inv

    @_njit(cache=True, fastmath=_FLAGS, error_model="numpy")
    def _trace_rays(first, last, o_w, d_w, tmin, tmax, M, px, py, pz, cell_rec, rec, hmax, out, C, CI):
        """Rays first..last-1, one at a time: setup, union slab test, lattice DDA, net segments."""
        nx = px.size - 1
        ny = py.size - 1
        nz = pz.size - 1
        cap = (nx + ny + nz + 1) * hmax + _LANES       # units a ray can queue (cells crossed x hmax)
        qcap = max(_QUEUE, cap) + cap + _QPAD
        qcap = -(-qcap // _LANES) * _LANES
        buf = np.zeros(3 * qcap + _LANES)    # the queue, 64-byte aligned (see _aligned_zeros)
        k = (-buf.ctypes.data % 64) // 8
        Q = buf[k:k + 3 * qcap].reshape((3, qcap))
        V = np.empty(qcap)
        ACC = np.zeros(_LANES)
        start = np.zeros(last - first + 1, dtype=np.int64)
        const = np.zeros(last - first)
        S = np.empty(12 * _RAYS_PER_TASK)
        m = 0                  # queued units
        r0 = first             # first ray of the queue
        for r in range(first, last):
            k = (r - first) % _RAYS_PER_TASK
            if k == 0:
                b1 = min(last, r + _RAYS_PER_TASK)
                _setup_block(o_w[r:b1].reshape(-1), d_w[r:b1].reshape(-1), tmin[r:b1], tmax[r:b1], M, px, py, pz, S)
            if m >= _QUEUE:
                start[r - r0] = m
                _flush(Q, V, ACC, m, start, const, r0, r, out, C, CI)
                m = 0
                r0 = r
            start[r - r0] = m
            const[r - r0] = 0.0
            R = _RAYS_PER_TASK
            if S[11 * R + k] == 0.0:
                continue
            ox, oy, oz = S[k], S[R + k], S[2 * R + k]
            dx, dy, dz = S[3 * R + k], S[4 * R + k], S[5 * R + k]
            ix, iy, iz = S[6 * R + k], S[7 * R + k], S[8 * R + k]
            t0, t1 = S[9 * R + k], S[10 * R + k]
            cx, tx = _axis_cell(px, ox, dx, ix, t0)
            cy, ty = _axis_cell(py, oy, dy, iy, t0)
            cz, tz = _axis_cell(pz, oz, dz, iz, t0)
            sx = 1 if dx > 0.0 else -1
            sy = 1 if dy > 0.0 else -1
            sz = 1 if dz > 0.0 else -1
            fx = 1 if dx > 0.0 else 0      # the exit plane of cell c is P[c + f]
            fy = 1 if dy > 0.0 else 0
            fz = 1 if dz > 0.0 else 0
            s = 0.0
            cur = -1               # record of the net of the open segment [seg0, t]
            seg0 = t0
            t = t0
            while True:
                b = cell_rec[cx, cy, cz]
                if b != cur:
                    if cur >= 0 and t > seg0:
                        L = t - seg0
                        m += _gather(rec, cur, ox, oy, oz, dx, dy, dz, seg0, L, Q, m)
                        s += L * rec[cur + 6]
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
                    tx = (px[cx + fx] - ox) * ix
                elif axis == 1:
                    cy += sy
                    if cy < 0 or cy >= ny:
                        break
                    ty = (py[cy + fy] - oy) * iy
                else:
                    cz += sz
                    if cz < 0 or cz >= nz:
                        break
                    tz = (pz[cz + fz] - oz) * iz
            if cur >= 0 and t > seg0:
                L = t - seg0
                m += _gather(rec, cur, ox, oy, oz, dx, dy, dz, seg0, L, Q, m)
                s += L * rec[cur + 6]
            const[r - r0] = s
        start[last - r0] = m
        _flush(Q, V, ACC, m, start, const, r0, last, out, C, CI)

    @_njit(parallel=True, cache=True)
    def _trace(o_w, d_w, tmin, tmax, M, px, py, pz, cell_rec, rec, hmax, out, C, CI):
        """All rays, in parallel tasks of _RAYS_PER_TASK rays."""
        nrays = o_w.shape[0]
        ntask = (nrays + _RAYS_PER_TASK - 1) // _RAYS_PER_TASK
        for task in _prange(ntask):
            _trace_rays(task * _RAYS_PER_TASK, min(nrays, (task + 1) * _RAYS_PER_TASK), o_w, d_w, tmin, tmax, M,
                        px, py, pz, cell_rec, rec, hmax, out, C, CI)
