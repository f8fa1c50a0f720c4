"""Fit a neural density proxy (one sigmoid MLP, or a grid of small ones) to a Volume.

The proxy approximates the voxel values at the voxel centres of the volume's
tight bounds.  Each net is ``f(u) = w2 . sigmoid(W1 u + b1) + b2`` on the
normalised coordinates ``u = 2 (x_idx - lo) / (hi - lo) - 1`` of its box, and
the density is ``y_shift + y_scale * f(u)``: both normalisations live inside
the proxy, so the fitted proxy speaks the volume's original units (the
dissertation's section 3.2.3 rescaling bug cannot happen).

Training (all full-batch, all bricks of a bricked proxy batched together, their
products run in cache-sized tiles of bricks, :meth:`_Trainer._blocks`; on CPU an
auto round's batches, large ones split into shards of bricks, train side by
side, one per torch thread, :func:`_parallel`):

* ``"vp-lm"``    variable projection + Levenberg-Marquardt: the linear output
  layer (w2, b2) is solved exactly by ridge-regularised weighted least squares
  after every step, and LM steps move only (W1, b1) with Kaufman's Jacobian of
  the projected residual (the Jacobian at the solved output layer, projected
  off the features' span: :meth:`_Trainer._normal_equations`).  Against the
  unprojected one (both with today's AUTO_UNITS), on auto fits of fresh bakes
  (target 3 %, 60 s): s43 3.59 against 3.60 % and s41 3.20 against 3.23 %
  (float cap), s42 2.97 against 2.98 % at 4 % less render cost, the plume's
  3 % at 6.4 instead of 10.1 units per ray; 15 steps on a blob reach 6-25 %
  lower error;
* ``"lm"``       plain Levenberg-Marquardt on all parameters;
* ``"vp-lbfgs"`` variable projection + L-BFGS (torch.optim.LBFGS, strong Wolfe
  line search) on (W1, b1); by the envelope theorem the gradient of the
  projected loss is the partial gradient at the solved output layer;
* ``"lbfgs"``    L-BFGS on all parameters;
* ``"adam"``     Adam on all parameters (the baseline).

``method=None`` picks the measured winner (``bench/bench_fit.py`` on the
sample plume, 46x46x62 tight voxels, same seed, 30 s each, float32, 1 thread):

=========  ==========================  ============================
method     single net, 256 neurons     4x4x4 bricks, 24 neurons
=========  ==========================  ============================
vp-lbfgs   RMSE 0.087  (winner)        0.037
vp-lm      0.105  (4 LM steps)         0.029  (winner)
lm         0.100                       0.030
lbfgs      0.111                       0.072
adam       0.121                       0.062
=========  ==========================  ============================

so ``DEFAULT_METHOD`` (vp-lm) for nets of at most ``LM_MAX_NEURONS`` neurons
and ``DEFAULT_METHOD_LARGE`` (vp-lbfgs) above, where an LM step, O(samples x
params^2), gets too few steps into the budget.  float32 and float64 came out
even (0.087 vs 0.088 single, 0.029 vs 0.028 bricked); float32 is the default.
Whatever the training dtype, the normal equations of the output layer are
formed and solved in float64 and the reported errors are evaluated in float64.

Initialisation: ``edge_fraction`` of the hidden units get a plane through a
voxel drawn with probability ~ |grad density|, normal along the gradient
(the edges a hard-edged plume is made of); the others a plane through a random
occupied voxel with a random unit normal; steepness log-uniform (transition
from ~1 voxel to the box).  Then the output layer is solved exactly.

Samples: every voxel of the brick when the tight bounds fit the sample budget
(``DEFAULT_MAX_SAMPLES``), otherwise a stratified draw: up to 7/8 of the
budget from the dilated non-zero mask ("near": the occupied voxels and their
edges, ``DILATION`` voxels) and the rest from the empty remainder ("far"),
each stratum weighted by population / samples so the weighted loss estimates
the full-grid MSE.  (Residual-weighted resampling was considered but not
needed: the sampled loss and the full-grid error agree to a few per cent.)
"""
from __future__ import annotations

import functools
import math
import threading
import time

import numpy as np

from ..errors import FitCancelled, FitError, QNetError, cancel_test
from ..proxy.model import layout_words, nets_words, units_dtype

METHODS = ("vp-lm", "lm", "vp-lbfgs", "lbfgs", "adam")
DEFAULT_METHOD = "vp-lm"
DEFAULT_METHOD_LARGE = "vp-lbfgs"
LM_MAX_NEURONS = 128
DEFAULT_NEURONS_SINGLE = 256
DEFAULT_NEURONS_BRICK = 24
DEFAULT_MAX_SAMPLES = {"single": 32768, "bricked": 131072}
DILATION = 2
PROGRESS_INTERVAL = 0.1
SMALL_WORK = 1_000_000      # samples x neurons below which CPU fits use one thread
# The trainer's batched products run tile by tile: runs of bricks x sample chunks whose temporaries
# hold about BLOCK_ELEMS numbers (rows of at least BLOCK_MIN_ROWS samples; see _Trainer._blocks).
BLOCK_ELEMS = 1 << 18
BLOCK_ELEMS_GPU = 1 << 24     # (on a GPU, few and large: each tile is a few kernel launches)
BLOCK_MIN_ROWS = 256
STEP_TILE = 16                # an LM step's tiles: this many of the products' (see _Trainer._lm)
SHARD_MIN_WORK = 100_000    # training samples x units per thread, at least, before a batch of bricks is split
STALL_WINDOW = 25
STALL_REL = 1e-4
# Auto search (see _auto_fit).
# The per-brick unit ladder.  Steps of about 1.5x below 64 (against doubling from 2: at the float
# cap, on fresh bakes at 3 % and 60 s, s43 3.60 against 3.68 %, s41 3.23 against 3.32 %; where the
# target is met, the same error at 10-20 % less render cost: s42 35.1 against 41.5 units per ray,
# seq64 16.0 against 18.0, the plume 10.1 against 12.7), from one unit (a faint brick's slope).
AUTO_UNITS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 128, 256, 512)
AUTO_START_UNITS = 8
# Voxels per brick side of the auto grid (coarsened to fit the float cap; see _auto_fit).  At the float
# cap on a fresh noise bake (s131 frame 30, 3 %, 120 s) edges 4 / 6 / 8 reached 3.69 / 3.71 / 4.39 % at
# 53 / 119 / 202 units per camera ray: no accuracy to gain from bigger bricks, and rays pay for them.
AUTO_BRICK_EDGE = 4
AUTO_FLOAT_RATIO = 10         # never more floats than grid voxels / this, unless asked
AUTO_TARGET_FRACTION = 0.03   # default target: 3 % of the peak density
AUTO_SMOOTH = 0.25            # bricks under this x target^2 per voxel try fewer units
AUTO_RESTART = True
AUTO_COARSE_CELLS = 16        # the coarse-lattice trial: about this many bricks across the longest side
AUTO_COARSE_MIN_RATIO = 2     # ... tried where its edge is at least this x the first search's
AUTO_COARSE_SHARE = 0.25      # ... in what the first search took, at least this share of the budget
AUTO_COARSE_GAIN = 0.9        # ... and kept below this x the first's kernel cost
AUTO_RESTART_EVERY = 2
# Every other restart keeps a brick's best units but the one of least |w2|, which a fresh draw
# replaces: near convergence a whole fresh draw seldom ends lower, one redrawn unit often does.
# s239 frame 30 (3 %, 120 s, at the float cap; format 3 in both): at round 13, 5.834e-2 against
# 5.889e-2, and the target met in round 14 at 50.7 s against round 19 at 58.9 s (every restart
# partial instead: round 16 at 50.3 s, about the same).
AUTO_RESTART_PARTIAL = True
# A warm-started auto fit: round 1 measures the previous frame's nets on this frame (about 2x the
# target), round 2 trains them as they are, and only then are steps planned, as in a cold search,
# the shrinking ones included.  Planned from round 1's error (before fcd2750), the units only grew:
# the fresh smooth bake s191 (frames 21-30, 30 s a frame) rendered a mean 17.8 units per ray warm
# where each frame fitted cold renders 11.3; now 11.9, in 13.2 s for the ten frames against 12.7 s.
# A warm fit still more than WARM_GIVE_UP x its target RMSE after WARM_ROUNDS training rounds starts
# again cold (see fit): on noise bakes the warm units crawl near the target (s173 frame 23: 27 rounds
# where a cold fit needs 12), while the cold search, which grows every net from one unit, gets lower
# sooner.  The warm frames of s173 that went on to meet the target within a few rounds stood at
# 1.00-1.06 x after these rounds, those that crawled or missed higher.  Sequences at 8229723 against
# c018066 (README, footnote 7): s173 8 against 7 of 10 frames at the cold error in 81.3 against
# 94.8 s; s157 3 against 2, frames 23-30 0.05-0.11 % points lower, in 163.7 against 131.3 s
# (the float cap binds: the cold searches run on where the warm crawl's slow pace stopped it).
WARM_ROUNDS = 2
WARM_GIVE_UP = 1.07       # ... and is then more than this factor above the target RMSE
MAX_SLOPE = 4.0               # a hidden unit's steepness per voxel, at most (LM methods; see _Trainer._cap_slope)
# Weight of a cell-corner sample against a voxel centre's (see _Problem).  It trades density RMSE (voxel
# centres) for tau (the trilinear field between them), measured at the float cap on s131 frame 30 (3 %,
# 120 s): weights 0.3 / 0.1 / 0 gave RMSE 3.69 / 3.28 / 3.13 % against T err p99 0.0145 / 0.0159 / 0.040
# and MRE(0.1) 0.45 / 0.48 / 1.05 %: without corners the nets swing between the centres even with the
# slope cap, and the target is missed either way there.
CORNER_WEIGHT = 0.3
AUTO_MAX_SAMPLES = 4_000_000  # every voxel of the bricks up to this: a subsample lets 4-64-unit nets overfit
AUTO_FIRST_ROUND = 0.4        # share of the budget left for the first round
AUTO_LATER_ROUND = 0.35       # ... and for each later one
AUTO_MIN_ROUND_S = 0.3
AUTO_MIN_GROUP_S = 0.5
AUTO_MIN_GAIN = 1e-3          # a round that moves no brick must lower the error by this much
AUTO_CAP_BOUND = 0.98         # at this share of the float cap the search stops once the target is out of reach
AUTO_DROP_FRACTION = 0.05     # the faintest bricks, together this share of the error budget, get no net
AUTO_DROP_MASS = 1e-3         # ... and at most this share of the mass (tau sees the missing mass)
AUTO_TRADE = 0.7              # at the float cap, steps down may cost at most this share of the step up's gain
# Iterations per auto round and batch.  LM on 4-voxel bricks makes 78-92 % of an 80-step round's gain
# in its first 10 steps and 90-95 % in 20 (seq64, warm frame 29, 2-8 units), and a brick left short trains on next round,
# after the plan has moved floats: 25 against 80 gave s42 f25 2.92 % in 16.8 s against 2.96 % in
# 47 s, s43 f30 3.63 % against 3.69 % in 120 s, seq64 21-30 6.3 s against 13.5 s (same load).
AUTO_MAX_ITER = {"vp-lm": 25, "lm": 80, "vp-lbfgs": 400, "lbfgs": 400, "adam": 3000}
WARM_MARGIN = 2.0             # sigmoid(+-2) = 0.12 / 0.88: still a live unit inside the brick
# The budget promise: fit() returns within 1.1 x seconds + SETUP_S, counted
# from the call (torch's first import included).  SETUP_S covers what runs
# after the deadline: the last optimiser step's final float64 evaluation and
# building the Proxy (measured under 0.5 s for a 475k-voxel grid on the loaded
# 2-core machine; 2 s leaves a margin for a machine 4x busier).  On the 7.9 M-voxel
# s227 (31,292 nets) building the Proxy took 3.9 s, and seconds=10 returned after
# 14.9 s; with Net's checks made cheap, 11.5 s (and 6.8 s for seconds=5, whose
# samples alone take 4.5 s of it).
SETUP_S = 2.0




class _OutOfTime(Exception):
    """Internal: the time budget ran out inside an optimiser step."""


# Relative diagonal jitters tried, in order, for the matrices whose Cholesky
# factorisation failed (info != 0) at the first attempt.
SPD_JITTER = (1e-10, 1e-7, 1e-4, 1e-1)


def _ragged(arrays):
    """Arrays of different lengths along axis 0 as one: (concatenated, offsets, lengths)."""
    n = np.array([len(a) for a in arrays], dtype=np.int64)
    off = np.concatenate([[0], np.cumsum(n)[:-1]]).astype(np.int64)
    return np.concatenate(arrays) if len(arrays) else np.zeros(0), off, n


def _draw_index(u, off, n):
    """Uniform indices into each row's segment of a ragged array: u (B, k) in [0, 1) -> off + floor(u n)."""
    return off[:, None] + np.minimum((u * n[:, None]).astype(np.int64), np.maximum(n - 1, 0)[:, None])


def _weighted_index(u, p, off, n, rows):
    """Indices drawn with probabilities ``p`` within each row's segment of a ragged array, for the
    rows ``rows`` (whose segments are not empty), from u (len(rows), k) in [0, 1): one search for
    all rows, since row b's probabilities (each segment's sum to 1), cumulated, span (b, b + 1]."""
    owner = np.repeat(np.arange(len(n)), n)
    cum = np.cumsum(p)
    key = owner + (cum - np.repeat(np.concatenate([[0.0], cum])[off], n))
    idx = np.searchsorted(key, rows[:, None] + u, side="right")
    return np.clip(idx, off[rows, None], (off + n - 1)[rows, None])


class _one_thread:
    """torch pinned to one thread on CPU for a LAPACK call (see _spd_solve), restored after."""

    def __init__(self, torch, dev):
        self.torch = torch
        self.threads = torch.get_num_threads()
        self.pin = dev.type == "cpu" and self.threads > 1

    def __enter__(self):
        if self.pin:
            self.torch.set_num_threads(1)

    def __exit__(self, *exc):
        if self.pin:
            self.torch.set_num_threads(self.threads)


def _spd_factor(torch, A):
    """Batched Cholesky factors of the symmetric positive definite ``A`` (B, P, P):
    (L (B, P, P), ok (B,) bool); see _spd_solve.  Where a factorisation fails L is the
    identity and ok False."""
    with _one_thread(torch, A.device):
        L, info = torch.linalg.cholesky_ex(A)
        ok = info == 0
        if not bool(ok.all()):
            bad = torch.nonzero(~ok)[:, 0]
            Ab = A[bad]
            scale = torch.diagonal(Ab, dim1=1, dim2=2).abs().mean(dim=1).clamp_min(1e-30)
            eye = torch.eye(A.shape[1], dtype=A.dtype, device=A.device)
            for jit in SPD_JITTER:
                Lb, ib = torch.linalg.cholesky_ex(Ab + (jit * scale)[:, None, None] * eye)
                fixed = ib == 0
                L[bad[fixed]] = Lb[fixed]
                ok[bad[fixed]] = True
                bad, Ab, scale = bad[~fixed], Ab[~fixed], scale[~fixed]
                if bad.numel() == 0:
                    break
            if bad.numel():
                L[bad] = eye
    return L, ok


def _spd_apply(torch, L, ok, b):
    """x = A^-1 b from _spd_factor's (L, ok); x is 0 where ok is False or x is not finite."""
    with _one_thread(torch, L.device):
        x = torch.cholesky_solve(b, L)
    return torch.where(ok[:, None, None] & torch.isfinite(x), x, torch.zeros_like(x))


def _spd_solve(torch, A, b):
    """Solve the batched symmetric positive definite systems ``A x = b``.

    A (B, P, P), b (B, P, 1) -> (x (B, P, 1), ok (B,) bool).  Batched Cholesky
    (``cholesky_ex`` + ``cholesky_solve``) with torch pinned to one thread on
    CPU: a batched ``torch.linalg.solve`` with more than one thread runs MKL's
    getrf inside torch's OpenMP ``parallel_for`` and deadlocks or fails with
    "Parameter 6 was incorrect on entry to DLASWP" (pytorch#141358, #142815;
    reproduced here at 8 x 512^2 and 27 x 257^2).  One thread runs the batch
    loop inline, so no nested parallel region exists to deadlock, and it was
    also the fastest (``bench/bench_solve.py``).  A matrix whose factorisation
    fails (numerically indefinite) is retried with growing diagonal jitter
    (``SPD_JITTER``, relative to its mean diagonal); where all fail, x is 0 and
    ok False, so the caller treats that brick as a rejected step.
    """
    L, ok = _spd_factor(torch, A)
    return _spd_apply(torch, L, ok, b), ok


_WARM = []


def _import_torch(warm=True):
    try:
        import torch
    except ImportError:
        raise FitError("Fitting needs PyTorch; install it with `pip install torch==2.13.0` "
                       "(into Blender's Python or the worker environment) and try again.") from None
    if warm and not _WARM:
        # The first torch.optim optimiser of a process imports torch._dynamo
        # (and sympy): seconds of one-time work that must not eat a fit's budget.
        torch.optim.Adam([torch.zeros(1, requires_grad=True)])
        _WARM.append(True)
    return torch


# --------------------------------------------------------------------- clock
class _Clock:
    """Deadline, cancellation and throttled progress reports."""

    def __init__(self, seconds, progress, cancel, start=None):
        self.start = time.perf_counter() if start is None else start
        self.deadline = self.start + float(seconds)
        self.progress = progress
        self.cancelled = cancel_test(cancel)
        self.last = -1e9
        self.stage = "prepare"
        self.prefix = ""          # put before the trainers' stages (the coarse trial's)
        self.iteration = 0
        self.loss = float("nan")
        self.rmse = float("nan")
        # While strict, every tick past the deadline raises _OutOfTime: the
        # optimisers keep their last accepted parameters, so any step can stop.
        self.strict = False

    def elapsed(self):
        return time.perf_counter() - self.start

    def left(self):
        return self.deadline - time.perf_counter()

    def tick(self, force=False):
        """Raise FitCancelled if asked to; report progress every PROGRESS_INTERVAL s."""
        if self.cancelled():
            raise FitCancelled("The fit was cancelled; nothing was saved.")
        now = time.perf_counter()
        if self.progress is not None and (force or now - self.last >= PROGRESS_INTERVAL):
            self.last = now
            self.progress(dict(iteration=int(self.iteration), loss=float(self.loss), rmse=float(self.rmse),
                               elapsed=now - self.start, eta=max(0.0, self.deadline - now), stage=self.stage))
        if self.strict and now > self.deadline:
            raise _OutOfTime()

    def shard(self, abort):
        """This clock for one thread of :func:`_parallel`: the same start and deadline, its own
        strictness, stage and loss (the trainer sets them), no progress reports, and it stops
        when ``abort`` is set (a cancel, which the calling thread reads, or another task's error)."""
        c = _Clock(self.deadline - self.start, None, abort, start=self.start)
        c.stage = self.stage
        return c


# ------------------------------------------------------------------ bricking
def _normalise_bricks(bricks, shape):
    if bricks is None:
        return (1, 1, 1)
    if isinstance(bricks, (int, np.integer)):
        bricks = (int(bricks),) * 3
    try:
        b = tuple(int(v) for v in bricks)
    except (TypeError, ValueError):
        raise FitError(f"bricks must be None, an int, 'auto' or three ints, got {bricks!r}.") from None
    if len(b) != 3 or min(b) < 1:
        raise FitError(f"bricks must be three positive ints, got {bricks!r}.")
    return tuple(min(v, n) for v, n in zip(b, shape))


def _edges(n, b):
    """Integer voxel boundaries splitting n voxels into b near-equal runs."""
    return [int(round(v)) for v in np.linspace(0, n, b + 1)]


def _dilate(mask, r):
    """Binary dilation by a (2r+1)^3 cube, numpy only (no scipy in Blender)."""
    out = mask.copy()
    for axis in range(3):
        acc = out.copy()
        for s in range(1, r + 1):
            sl_a = [slice(None)] * 3
            sl_b = [slice(None)] * 3
            sl_a[axis] = slice(s, None)
            sl_b[axis] = slice(None, -s)
            acc[tuple(sl_a)] |= out[tuple(sl_b)]
            acc[tuple(sl_b)] |= out[tuple(sl_a)]
        out = acc
    return out


@functools.lru_cache(maxsize=64)
def _brick_points(shape, corner_weight=None):
    """A brick's sample points in its normalised coordinates, shared by every brick of that
    shape (read-only): its voxel centres u (n, 3); with a ``corner_weight``, [u; its cell
    corners] and their weights [1 ...; corner_weight ...] (else u and ones)."""
    shape = tuple(int(v) for v in shape)
    ext = np.array(shape, dtype=np.float64)
    u = 2.0 * (np.indices(shape).reshape(3, -1).T + 0.5) / ext - 1.0
    w = np.ones(len(u))
    u_all = u
    if corner_weight is not None:
        cu = 2.0 * np.indices(tuple(n + 1 for n in shape)).reshape(3, -1).T / ext - 1.0
        u_all = np.concatenate([u, cu])
        w = np.concatenate([w, np.full(len(cu), float(corner_weight))])
    for a in (u, u_all, w):
        a.setflags(write=False)
    return u, u_all, w


class _Problem:
    """Tight-bounds data, brick partition and (weighted) training samples."""

    def __init__(self, volume, bricks, max_samples, rng, corners=False, edges=None):
        """``corners``: where a brick is sampled in full, also train on the
        corners of its voxel cells (the points halfway between voxel centres,
        its box's faces included), each with the trilinear value there and
        weight CORNER_WEIGHT.  The renderer integrates the net everywhere in
        the box, not only at voxel centres, and the reference (the trilinear
        DDA) is that interpolant: without them a net with nearly as many
        weights as its brick has voxels fits the centres and swings between
        them, and neighbouring bricks disagree on their shared faces (seams in
        tau).  Errors are still reported over the voxel centres only."""
        d = np.asarray(volume.density)
        if d.size == 0:
            raise FitError("The volume is empty (a zero-size grid); bake or load a frame with smoke before fitting.")
        if not np.all(np.isfinite(d)):
            bad = int(np.count_nonzero(~np.isfinite(d)))
            raise FitError(f"The density grid has {bad} NaN or infinite voxels; clean the grid "
                           "(e.g. numpy.nan_to_num) or re-bake the simulation before fitting.")
        if not np.any(d):
            raise FitError("The density grid is all zero; there is nothing to fit (pick a frame with smoke).")
        self.source_shape = tuple(int(v) for v in d.shape)
        self.offset, tmask = _tight(d)
        lo, hi = self.offset, self.offset + np.array(tmask.shape)
        t = np.ascontiguousarray(d[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]], dtype=np.float64)
        self.tight = t
        self.shape = t.shape
        self.n_total = int(t.size)
        self.y_scale = float(np.max(np.abs(t)))
        self.y_shift = 0.0
        near = _dilate(tmask, DILATION)
        grads = np.gradient(t / self.y_scale) if min(t.shape) > 1 else [np.zeros_like(t)] * 3
        if edges is not None:      # explicit brick boundaries per axis, tight-array voxels 0..n
            e = [[int(v) for v in x] for x in edges]
            self.grid = tuple(len(x) - 1 for x in e)
        else:
            self.grid = _normalise_bricks(bricks, self.shape)
            e = [_edges(n, b) for n, b in zip(self.shape, self.grid)]
        self.edges = e
        self.bricks = []   # dicts for the non-empty bricks
        self.empty = 0
        sizes = []
        # which bricks hold smoke, in one pass (the edges strictly increase: _edges with at most
        # one brick per voxel, _anchored_edges a sorted set)
        occupied = _brick_occupancy(tmask, e).reshape(self.grid)
        for bi in range(self.grid[0]):
            for bj in range(self.grid[1]):
                for bk in range(self.grid[2]):
                    sl = (slice(e[0][bi], e[0][bi + 1]), slice(e[1][bj], e[1][bj + 1]), slice(e[2][bk], e[2][bk + 1]))
                    if not occupied[bi, bj, bk]:
                        self.empty += 1
                        continue
                    start = np.array([s.start for s in sl])
                    stop = np.array([s.stop for s in sl])
                    self.bricks.append(dict(index=(bi, bj, bk), sl=sl,
                                            lo=self.offset + start - 0.5, hi=self.offset + stop - 0.5))
                    sizes.append(int(np.prod(stop - start)))
        total_nonempty = sum(sizes)
        if max_samples is None:
            max_samples = DEFAULT_MAX_SAMPLES["single" if self.grid == (1, 1, 1) else "bricked"]
        budget = max(int(max_samples), 64 * len(self.bricks))
        if corners:
            # the trilinear interpolant at every cell corner: the mean of the 8 voxels around it
            tp = np.pad(t / self.y_scale, 1)
            corner_vals = sum(tp[i:i + self.shape[0] + 1, j:j + self.shape[1] + 1, k:k + self.shape[2] + 1]
                              for i in (0, 1) for j in (0, 1) for k in (0, 1)) * 0.125
        # the gradient's length once for the whole grid (per brick it was 6 % of an auto fit's setup)
        g_len = np.sqrt(sum(gr * gr for gr in grads))
        for b, n_b in zip(self.bricks, sizes):
            sl = b["sl"]
            vals = t[sl] / self.y_scale
            u, u_corners, w_corners = _brick_points(vals.shape, CORNER_WEIGHT if corners else None)
            y = vals.reshape(-1)
            b["u_full"], b["y_full"] = u, y
            cap = n_b if total_nonempty <= budget else max(64, int(budget * n_b / total_nonempty))
            if cap >= n_b:
                b["u"], b["y"], b["w"] = u, y, w_corners[:n_b]
                if corners:
                    cs = tuple(slice(q.start, q.stop + 1) for q in sl)
                    b["u"], b["w"] = u_corners, w_corners
                    b["y"] = np.concatenate([y, corner_vals[cs].reshape(-1)])
            else:
                nm = near[sl].reshape(-1)
                i_near = np.flatnonzero(nm)
                i_far = np.flatnonzero(~nm)
                m_far = min(len(i_far), max(cap // 8, cap - len(i_near)))
                m_near = min(len(i_near), cap - m_far)
                s_near = rng.choice(i_near, m_near, replace=False) if m_near < len(i_near) else i_near
                s_far = rng.choice(i_far, m_far, replace=False) if m_far < len(i_far) else i_far
                sel = np.concatenate([np.sort(s_near), np.sort(s_far)])
                w = np.concatenate([np.full(len(s_near), len(i_near) / max(1, len(s_near))),
                                    np.full(len(s_far), len(i_far) / max(1, len(s_far)))])
                b["u"], b["y"], b["w"] = u[sel], y[sel], w
            occ = np.flatnonzero(tmask[sl].reshape(-1))
            b["occ_u"] = u[occ]
            gn = g_len[sl].reshape(-1)
            sel = np.flatnonzero(gn > 1e-3 * max(gn.max(), 1e-30))
            g = np.stack([gr[sl].reshape(-1)[sel] for gr in grads], axis=1)
            b["grad_u"] = u[sel]
            b["grad_v"] = g / gn[sel, None]               # unit normals in index space
            b["grad_p"] = gn[sel] / gn[sel].sum() if len(sel) else gn[sel]
            b["extent"] = np.array(vals.shape, dtype=np.float64)


# ------------------------------------------------------------- the trainer
class _Trainer:
    edge_fraction = 0.8
    ridge_override = None
    edge_steep = (0.1, 1.0)
    kaufman = True        # vp-lm takes Kaufman's projected Jacobian (see _normal_equations)
    reuse_projection = True  # vp-lm steps start from the last projection's features and Gram factor
    max_slope = MAX_SLOPE  # LM steps keep every unit's steepness per voxel at most this (see _cap_slope)

    def __init__(self, torch, prob, neurons, dtype, device, seed, clock, bricks=None, init=None):
        """``bricks``: the subset of ``prob.bricks`` to train (default all).
        ``init``: optional warm start, a list with one (W1 (h, 3), b1 (h,)) per
        brick (h <= neurons): those hidden units replace the first h random ones."""
        self.torch = torch
        self.prob = prob
        self.bricks = bricks = list(prob.bricks if bricks is None else bricks)
        self.H = H = int(neurons)
        self.dtype = dtype
        self.dev = device
        self.clock = clock
        B = len(bricks)
        self.B = B
        rng = np.random.default_rng(seed)
        nmax = max(len(b["y"]) for b in bricks)
        U = np.zeros((B, nmax, 3))
        Y = np.zeros((B, nmax))
        Wt = np.zeros((B, nmax))
        for i, b in enumerate(bricks):
            n = len(b["y"])
            U[i, :n], Y[i, :n], Wt[i, :n] = b["u"], b["y"], b["w"]
        Wt /= prob.n_total     # weighted sum of squares = full-grid MSE estimate (normalised units)
        t = lambda a: torch.as_tensor(a, dtype=dtype, device=device)
        self.U, self.Y, self.Wt = t(U), t(Y), t(Wt)
        self.sw = self.Wt.sqrt()
        W1, b1 = self._initial_units(bricks, H, rng)
        fresh_W1, fresh_b1 = W1.copy(), b1.copy()
        if init is not None:
            for i in range(B):
                w_old, b_old = init[i]
                h = min(H, len(b_old))
                W1[i, :h], b1[i, :h] = w_old[:h], b_old[:h]
        self.W1, self.b1 = t(W1), t(b1)
        self.to_voxel = t(2.0 / np.stack([b["extent"] for b in bricks]))[:, None, :]   # unit -> voxel space
        if init is not None and self.max_slope is not None:
            self.W1, self.b1 = self._cap_slope(self.W1, self.b1)    # a warm start from a fit without the cap
        self.ridge = self.ridge_override if self.ridge_override is not None else 1e-9
        self.w2, self.b2, loss0 = self.project(self.W1, self.b1)
        if init is not None:
            # Warm where it helps: per brick, the warm start only where its
            # projected loss beats the fresh initialisation's.
            fW1, fb1 = t(fresh_W1), t(fresh_b1)
            fw2, fb2, floss = self.project(fW1, fb1)
            use = floss < loss0
            if bool(use.any()):
                self.W1 = torch.where(use[:, None, None], fW1, self.W1)
                self.b1 = torch.where(use[:, None], fb1, self.b1)
                self.w2 = torch.where(use[:, None], fw2, self.w2)
                self.b2 = torch.where(use, fb2, self.b2)
                loss0 = torch.where(use, floss, loss0)
        clock.loss = float(loss0.sum())
        clock.rmse = math.sqrt(max(clock.loss, 0.0)) * prob.y_scale
        self.iterations = 0
        self.history = []

    def _initial_units(self, bricks, H, rng):
        """Initial hidden layers (W1 (B, H, 3), b1 (B, H)) of all bricks at once: hyperplanes
        through random occupied voxels with random unit normals and steepness log-uniform per
        voxel (transition 1 voxel .. the box); edge_fraction of the units instead through a
        voxel drawn with probability ~ |grad density| (bricks without a gradient keep the
        random ones), normal along the gradient, steepness log-uniform in edge_steep.  (A
        loop over bricks drawing each one's numbers took 6-9 % of an auto fit of 2,000-4,500
        bricks in Python and numpy calls.)"""
        B = len(bricks)
        ext = np.stack([b["extent"] for b in bricks])                      # (B, 3) voxels per side
        occ, o_off, o_len = _ragged([b["occ_u"] for b in bricks])
        p = occ[_draw_index(rng.random((B, H)), o_off, o_len)] + rng.uniform(-1, 1, (B, H, 3)) / ext[:, None, :]
        v = rng.normal(size=(B, H, 3))
        lo = np.log(4.0 / ext.max(axis=1))
        s = np.exp(lo[:, None] + rng.random((B, H)) * (math.log(4.0) - lo)[:, None])   # per voxel
        m = int(round(self.edge_fraction * H))
        gu, g_off, g_len = _ragged([b["grad_u"] for b in bricks])
        has = g_len > 0
        if m and has.any():
            gv, _, _ = _ragged([b["grad_v"] for b in bricks])
            gp, _, _ = _ragged([b["grad_p"] for b in bricks])
            k = np.flatnonzero(has)
            pick = _weighted_index(rng.random((len(k), m)), gp, g_off, g_len, k)
            e = ext[k, None, :]
            p[k, :m] = gu[pick] + rng.uniform(-0.5, 0.5, (len(k), m, 3)) / e
            v[k, :m] = gv[pick] + 0.15 * rng.normal(size=(len(k), m, 3))
            s[k, :m] = np.exp(rng.uniform(math.log(self.edge_steep[0]), math.log(self.edge_steep[1]), (len(k), m)))
        v /= np.linalg.norm(v, axis=2, keepdims=True)
        W1 = (s[:, :, None] * v) * (ext / 2.0)[:, None, :]
        b1 = -np.einsum("bhd,bhd->bh", W1, p)
        return W1, b1

    # ---------------------------------------------------------- primitives
    def feats(self, W1, b1, U=None):
        torch = self.torch
        U = self.U if U is None else U
        return torch.sigmoid(torch.baddbmm(b1[:, None, :], U, W1.transpose(1, 2)))

    def _all_feats(self, W1, b1, U):
        """feats() of every sample of U, tile by tile into one array (no batch-sized temporaries)."""
        torch = self.torch
        S = torch.empty(U.shape[:2] + (W1.shape[1],), dtype=U.dtype, device=U.device)
        for ts in self._blocks(W1.shape[1], len(U))[0]:
            self.clock.tick()
            torch.baddbmm(b1[ts, None, :], U[ts], W1[ts].transpose(1, 2), out=S[ts])
            torch.sigmoid(S[ts], out=S[ts])
        return S

    def predict(self, S, w2, b2):
        return self.torch.bmm(S, w2[:, :, None])[:, :, 0] + b2[:, None]

    def _ridged(self, G):
        """The features' Gram matrices G (B, H+1, H+1) with the output layer's ridge on the
        diagonal, relative to each one's mean diagonal: (G + lam I, lam (B,))."""
        torch = self.torch
        lam = self.ridge * torch.diagonal(G, dim1=1, dim2=2).mean(dim=1).clamp_min(1e-30)
        return G + lam[:, None, None] * torch.eye(G.shape[1], dtype=G.dtype, device=G.device), lam

    def _tile_elems(self):
        return BLOCK_ELEMS if self.dev.type == "cpu" else BLOCK_ELEMS_GPU

    def _blocks(self, width, bricks=None, elems=None, samples=None, min_rows=None):
        """The batched products' tiles, (brick slices, sample chunk): runs of bricks and of
        their samples whose temporaries of ``width`` columns hold about ``elems`` numbers
        (default BLOCK_ELEMS on CPU, BLOCK_ELEMS_GPU on a GPU), so that they stay in cache
        however many bricks the batch has (a batch-wide float64 Jacobian of 41,513 bricks x
        189 samples x 32 columns is 2 GB, and its pages, faulted in afresh at every step,
        took more system time than the products took).  ``samples``: the padded samples per
        brick (default the training samples'); ``min_rows``: the least chunk (BLOCK_MIN_ROWS)."""
        N = self.U.shape[1] if samples is None else int(samples)
        B = self.B if bricks is None else int(bricks)
        if elems is None:
            elems = self._tile_elems()
        chunk = max(BLOCK_MIN_ROWS if min_rows is None else int(min_rows), elems // max(1, width))
        per = max(1, elems // (min(N, chunk) * max(1, width)))
        return [slice(b0, b0 + per) for b0 in range(0, B, per)], chunk

    def project(self, W1, b1, S=None, state=False, bs=slice(None)):
        """Exact ridge least-squares output layer for the hidden layer (W1, b1).

        Returns (w2, b2, per-brick loss) where loss = weighted SSE + ridge term; with
        ``state``, also what the next LM step needs of it (see _normal_equations): the
        features S, the fit f, and the Cholesky factor of the ridged Gram matrix.
        ``bs``: a run of the bricks (default all); W1, b1 and S are then those bricks',
        and so is what it returns."""
        torch = self.torch
        Y, Wt = self.Y[bs], self.Wt[bs]
        with torch.no_grad():
            if S is None:
                S = self._all_feats(W1, b1, self.U[bs])
            # The normal equations are formed in float64 whatever the training
            # dtype: the sigmoid features are strongly collinear, and a float32
            # Gram matrix would need a ridge large enough to spoil the fit.
            # Row chunks keep the temporaries small and let cancel act promptly.
            # The Gram matrix and the right-hand side are one product: Phi^T W [Phi, y].
            B, N, H = S.shape
            Gr = torch.zeros((B, H + 1, H + 2), dtype=torch.float64, device=S.device)
            tiles, step = self._blocks(H + 2, B)
            for ts in tiles:
                for s0 in range(0, N, step):
                    self.clock.tick()
                    sl = slice(s0, s0 + step)
                    Sc = S[ts, sl].double()
                    K = torch.cat([Sc, torch.ones_like(Sc[:, :, :1]), Y[ts, sl, None].double()], dim=2)
                    Pw = K[:, :, :H + 1] * Wt[ts, sl, None].double()
                    Gr[ts] += torch.bmm(Pw.transpose(1, 2), K)
            G, lam = self._ridged(Gr[:, :, :H + 1])
            L, ok = _spd_factor(torch, G)
            c = _spd_apply(torch, L, ok, Gr[:, :, H + 1:])[:, :, 0]
            c_t = c.to(self.dtype)
            f = self.predict(S, c_t[:, :-1], c_t[:, -1])
            loss = ((f - Y) ** 2 * Wt).sum(dim=1).double() + lam * (c * c).sum(dim=1)
        out = (c_t[:, :-1].contiguous(), c_t[:, -1].contiguous(), loss)
        return out + (dict(S=S, f=f, L=L, ok=ok),) if state else out

    def data_loss(self, W1, b1, w2, b2, bs=slice(None)):
        S = self.feats(W1, b1, self.U[bs])
        return ((self.predict(S, w2, b2) - self.Y[bs]) ** 2 * self.Wt[bs]).sum(dim=1)

    def report(self, loss_total):
        c = self.clock
        c.iteration = self.iterations
        c.loss = float(loss_total)
        c.rmse = math.sqrt(max(float(loss_total), 0.0)) * self.prob.y_scale
        self.history.append((c.elapsed(), c.rmse))
        c.tick()

    # ------------------------------------------------------ full-grid error
    def full_error(self, W1=None, b1=None, w2=None, b2=None, chunk_elems=1 << 20, per_brick=False):
        """(sse, max_abs) over every voxel of the trained bricks, ORIGINAL units
        (with ``per_brick``: sse and max_abs as arrays, one entry per brick).

        Always in float64, like the proxy's own evaluation.  The bricks go in batches
        (their voxels padded to the batch's largest brick, the padding masked out), a few
        batched products per batch: one product per brick per chunk cost an auto round on
        4,547 bricks 0.1 s of tensor set-up per thousand bricks."""
        torch = self.torch
        f64 = torch.float64
        W1 = (self.W1 if W1 is None else W1).to(f64)
        b1 = (self.b1 if b1 is None else b1).to(f64)
        w2 = (self.w2 if w2 is None else w2).to(f64)
        b2 = (self.b2 if b2 is None else b2).to(f64)
        sse = np.zeros(self.B)
        mx = np.zeros(self.B)
        U, Y, M = self._full_samples()
        n = U.shape[1]
        tiles, step = self._blocks(self.H, elems=chunk_elems, samples=n, min_rows=1)
        ys = self.prob.y_scale
        with torch.no_grad():
            for sl in tiles:
                for v in range(0, n, step):
                    self.clock.tick()
                    vs = slice(v, v + step)
                    S = self.feats(W1[sl], b1[sl], U[sl, vs])
                    err = (self.predict(S, w2[sl], b2[sl]) - Y[sl, vs]) * M[sl, vs]
                    sse[sl] += ((err * err).sum(dim=1) * (ys * ys)).cpu().numpy()
                    mx[sl] = np.maximum(mx[sl], (err.abs().amax(dim=1) * ys).cpu().numpy())
        if per_brick:
            return sse, mx
        return float(sse.sum()), float(mx.max())

    def _full_samples(self):
        """Every voxel centre of the trained bricks as padded float64 tensors (U (B, n, 3),
        Y (B, n), mask (B, n)), built once per trainer."""
        cached = getattr(self, "_full", None)
        if cached is not None:
            return cached
        torch = self.torch
        n = max(len(b["y_full"]) for b in self.bricks)
        U = np.zeros((self.B, n, 3))
        Y = np.zeros((self.B, n))
        M = np.zeros((self.B, n))
        for i, b in enumerate(self.bricks):
            k = len(b["y_full"])
            U[i, :k], Y[i, :k], M[i, :k] = b["u_full"], b["y_full"], 1.0
        t = lambda a: torch.as_tensor(a, dtype=torch.float64, device=self.dev)
        self._full = (t(U), t(Y), t(M))
        return self._full

    def full_rmse(self, **kw):
        sse, _ = self.full_error(**kw)
        return math.sqrt(sse / self.prob.n_total)

    # ------------------------------------------------------------- methods
    def run(self, method, target_rmse, max_iter=None):
        self.max_iter = max_iter
        fn = {"vp-lm": self._lm_vp, "lm": self._lm_full, "vp-lbfgs": self._lbfgs_vp,
              "lbfgs": self._lbfgs_full, "adam": self._adam}[method]
        self.target = target_rmse
        self._last_check = -1e9
        self._losses = []
        # Adam is not monotone (its best loss can sit still for a while).
        self.stall_window = STALL_WINDOW * (20 if method == "adam" else 1)
        self.stalled = False
        self.reached = False
        self.clock.stage = self.clock.prefix + "training"
        self.clock.iteration = 0
        self.clock.tick(force=True)
        if max_iter is not None and max_iter <= 0:
            return
        self.clock.strict = True
        try:
            fn()
        except _OutOfTime:
            pass        # the last accepted parameters stand
        finally:
            self.clock.strict = False

    def _stop(self, loss_total):
        """True when time or iterations are up or the target is met on the full grid."""
        if self.clock.left() <= 0:
            return True
        if self.max_iter is not None and self.iterations >= self.max_iter:
            return True
        # Converged / stalled: under STALL_REL relative gain over the last
        # STALL_WINDOW reports (a deterministic test: it looks at losses only).
        hist = self._losses
        hist.append(float(loss_total))
        window = self.stall_window
        if len(hist) > window:
            old = hist[-1 - window]
            if hist[-1] >= old * (1.0 - STALL_REL):
                self.stalled = True
                return True
        if self.target is not None:
            est = math.sqrt(max(float(loss_total), 0.0)) * self.prob.y_scale
            now = self.clock.elapsed()
            if est <= self.target and now - self._last_check > 0.5:
                self._last_check = now
                if self.full_rmse() <= self.target:
                    self.reached = True
                    return True
        return False

    # J columns for the hidden parameters, ordered [W1[:,:,0], W1[:,:,1], W1[:,:,2], b1].
    def _jac(self, S, U, sw, w2, full, f64=False):
        """J (b, n, P) for the samples U (b, n, 3) with features S, square-root weights
        sw (b, n) and output weights w2 (b, H); with ``f64`` (vp-lm's float64 system)
        written as float64 straight into one array, without a float32 copy to convert."""
        torch = self.torch
        sw = sw[:, :, None]
        A = S * (1 - S) * w2[:, None, :] * sw
        if f64 and not full:
            H = A.shape[2]
            A = A.double()
            J = torch.empty(A.shape[:2] + (4 * H,), dtype=torch.float64, device=A.device)
            for i in range(3):
                torch.mul(A, U[:, :, i:i + 1], out=J[:, :, i * H:(i + 1) * H])
            J[:, :, 3 * H:] = A
            return J
        cols = [A * U[:, :, 0:1], A * U[:, :, 1:2], A * U[:, :, 2:3], A]
        if full:
            cols += [S * sw, sw]
        return torch.cat(cols, dim=2)

    def _normal_equations(self, full, kaufman, state=None, bs=slice(None)):
        """The Gauss-Newton system of one LM step, (J^T J (B, P, P), J^T r (B, P)) in float64,
        accumulated over sample chunks; None when the time ran out meanwhile.  ``bs``: for
        that run of the bricks only (``state`` is still the whole batch's).

        ``state``: what :meth:`project` of the current hidden layer left (``state=True``):
        its features, fit and Gram factor are this step's, so they are not computed again
        (``reuse_projection``; ``None`` computes everything here, G weighted by the float32
        ``sqrt(w)`` squared rather than by ``w``, so the two agree to rounding only).

        With ``kaufman`` (variable projection): the output layer is re-solved after every
        step, so the residual's Jacobian is Kaufman's P J, P the projector off the span of
        the weighted features [S, 1]; the matrix is J^T P J = J^T J - M^T G^-1 M with
        G = Phi^T Phi (+ the output layer's ridge) and M = Phi^T J.  The gradient stays J^T r:
        at the solved output layer r is orthogonal to the features.  Without the projection,
        a step moves the hidden layer as if the output layer stayed fixed (it is re-solved
        anyway): slower where the two are coupled, as a unit's steepness and its weight are.

        Tried and dropped: the system in float32 from the projected Jacobian itself
        (P J = J - Phi G^-1 Phi^T J, then (P J)^T P J: no subtraction of near-equal matrices,
        and its batched products 3-4x faster than these float64 ones).  Its steps were worse:
        the fresh bake s157 frame 30 met 3 % in 55.9 s against 35.3 s, and s131 reached 3.70
        against 3.66 % at the float cap.  Also dropped: J^T J assembled from its ten distinct
        H x H blocks, A^T diag(u_i u_j) A with A = J's bias block (1.6x fewer flops in the
        product, but six more column blocks to write and a gather): 0.75-0.8x the speed at 4
        and 8 units, 1.05x at 16 (s211, all 3,413 bricks, one thread)."""
        torch = self.torch
        H = self.H
        U, Y, sw_b = self.U[bs], self.Y[bs], self.sw[bs]
        W1, b1, w2, b2 = self.W1[bs], self.b1[bs], self.w2[bs], self.b2[bs]
        if state is not None:
            S_b, f_b = state["S"][bs], state["f"][bs]
        B, N = U.shape[:2]
        P = 5 * H + 1 if full else 4 * H
        f64 = torch.float64
        JtJ = torch.zeros((B, P, P), dtype=f64, device=self.dev)
        g = torch.zeros((B, P), dtype=f64, device=self.dev)
        if kaufman:
            if state is None:
                G = torch.zeros((B, H + 1, H + 1), dtype=f64, device=self.dev)
            M = torch.zeros((B, H + 1, P), dtype=f64, device=self.dev)
        tiles, chunk = self._blocks(P, B)
        for ts in tiles:
            for s in range(0, N, chunk):
                self.clock.tick()
                if self.clock.left() <= 0:
                    return None
                sl = slice(s, s + chunk)
                sw = sw_b[ts, sl]
                if state is None:
                    S = self.feats(W1[ts], b1[ts], U[ts, sl])
                    r = (self.predict(S, w2[ts], b2[ts]) - Y[ts, sl]) * sw
                else:
                    S = S_b[ts, sl]
                    r = (f_b[ts, sl] - Y[ts, sl]) * sw
                # float64 products with Kaufman's form: J^T J - M^T G^-1 M cancels where J lies
                # near the features' span
                J = self._jac(S, U[ts, sl], sw, w2[ts], full, f64=kaufman)
                if kaufman:
                    Phi = torch.cat([S, torch.ones_like(S[:, :, :1])], dim=2).double() * sw[:, :, None].double()
                    if state is None:
                        G[ts] += torch.bmm(Phi.transpose(1, 2), Phi)
                    M[ts] += torch.bmm(Phi.transpose(1, 2), J)
                Jt = J.transpose(1, 2)
                JtJ[ts] += torch.bmm(Jt, J).double()
                g[ts] += torch.bmm(Jt, r[:, :, None].to(J.dtype))[:, :, 0].double()
        if kaufman:
            if state is None:
                G, _ = self._ridged(G)
                X, _ = _spd_solve(torch, G, M)
            else:
                X = _spd_apply(torch, state["L"][bs], state["ok"][bs], M)
            JtJ = JtJ - torch.bmm(M.transpose(1, 2), X)
            JtJ = 0.5 * (JtJ + JtJ.transpose(1, 2))
        return JtJ, g

    def _lm(self, full):
        """Levenberg-Marquardt, one damping per brick.  Each step runs tile by tile over the
        batch (runs of bricks, ``_blocks``; the bricks' problems are independent): a tile's
        system, its damped solves and its trial projection, and the bricks whose error fell
        take their step in place, so no step allocates batch-sized temporaries.  A tile tries
        up to 8 dampings, until one of its bricks improves."""
        torch = self.torch
        B, H = self.B, self.H
        P = 5 * H + 1 if full else 4 * H
        mu = torch.full((B,), 1e-3, dtype=torch.float64, device=self.dev)
        kaufman = (not full) and self.kaufman
        reuse = kaufman and self.reuse_projection
        state = None
        if full:
            loss = self.data_loss(self.W1, self.b1, self.w2, self.b2).double()
        elif reuse:
            self.w2, self.b2, loss, state = self.project(self.W1, self.b1, state=True)
        else:
            self.w2, self.b2, loss = self.project(self.W1, self.b1)
        # in-place updates below: the trainer's own copies (a caller's tensors stay as they were)
        self.W1, self.b1, self.w2, self.b2 = (t.clone() for t in (self.W1, self.b1, self.w2, self.b2))
        eye = torch.eye(P, dtype=torch.float64, device=self.dev)
        tiles = self._blocks(P, elems=STEP_TILE * self._tile_elems())[0]
        with torch.no_grad():
            while True:
                self.report(loss.sum())
                if self._stop(loss.sum()):
                    return
                for bs in tiles:
                    if not self._lm_tile(bs, full, kaufman, reuse, state, mu, loss, eye):
                        return             # out of time
                self.iterations += 1

    def _lm_tile(self, bs, full, kaufman, reuse, state, mu, loss, eye):
        """One LM step of the bricks ``bs``, in place (W1, b1, w2, b2, ``mu``, ``loss`` and
        ``state``); False when the time ran out."""
        torch = self.torch
        H = self.H
        normal = self._normal_equations(full, kaufman, state, bs)
        if normal is None:
            return False           # out of time while forming them
        JtJ, g = normal
        diag = torch.diagonal(JtJ, dim1=1, dim2=2)
        dmean = diag.mean(dim=1, keepdim=True).clamp_min(1e-30)
        mu_t, loss_t = mu[bs], loss[bs]
        W1, b1 = self.W1[bs], self.b1[bs]
        # Try damping until some brick improves (at most a few solves per J).
        for _ in range(8):
            self.clock.tick()
            A = JtJ + (mu_t[:, None, None] * (diag + 1e-6 * dmean)[:, :, None]) * eye
            x, solved = _spd_solve(torch, A, g[:, :, None])
            if not bool(solved.any()):
                mu_t *= 10
                continue
            delta = (-x[:, :, 0]).to(self.dtype)
            W1n = W1 + torch.stack([delta[:, 0:H], delta[:, H:2 * H], delta[:, 2 * H:3 * H]], dim=2)
            b1n = b1 + delta[:, 3 * H:4 * H]
            if self.max_slope is not None:
                W1n, b1n = self._cap_slope(W1n, b1n, bs)
            if full:
                w2n = self.w2[bs] + delta[:, 4 * H:5 * H]
                b2n = self.b2[bs] + delta[:, 5 * H]
                lossn = self.data_loss(W1n, b1n, w2n, b2n, bs).double()
            elif reuse:
                w2n, b2n, lossn, state_n = self.project(W1n, b1n, state=True, bs=bs)
            else:
                w2n, b2n, lossn = self.project(W1n, b1n, bs=bs)
            ok = solved & torch.isfinite(lossn) & (lossn < loss_t)
            mu_t = torch.where(ok, (mu_t / 3).clamp_min(1e-12), (mu_t * 4).clamp_max(1e12))
            if ok.any():
                # the step's values, brick by brick, and nothing that can time out between them
                self.W1[bs] = torch.where(ok[:, None, None], W1n, W1)
                self.b1[bs] = torch.where(ok[:, None], b1n, b1)
                self.w2[bs] = torch.where(ok[:, None], w2n, self.w2[bs])
                self.b2[bs] = torch.where(ok, b2n, self.b2[bs])
                loss[bs] = torch.where(ok, lossn, loss_t)
                if reuse:
                    for k, v in state.items():
                        v[bs] = torch.where(ok.view((-1,) + (1,) * (v.dim() - 1)), state_n[k], v[bs])
                break
            if self.clock.left() <= 0:
                break
        mu[bs] = mu_t
        return True

    def _cap_slope(self, W1, b1, bs=slice(None)):
        """(W1, b1) with every unit whose steepness per voxel |W1 . (2 / extent)| exceeds
        max_slope scaled down to it, W1 and b1 by the same factor: its plane w.u + b = 0 stays
        where it is, and only the width of its rise grows.

        Why: the renderer integrates the net between the voxel centres it was fitted at,
        where the exact reference is the trilinear interpolant, which rises between two
        neighbouring voxels over one voxel.  A free LM fit of a 4-voxel brick leaves 10 % of
        its units steeper than 170 per voxel (1 % steeper than 3,000): steps that fit the
        samples wherever they sit between them, so tau errs by the step's offset times its
        height along every ray through it.  At 4 per voxel a unit's 10-90 % rise spans 1.1
        voxels: no steeper than the interpolant can be.  (Measured on a fresh noise bake,
        s83 frame 30, auto at 3 %: T error p99 over the camera 0.0156 -> 0.0135, MRE
        0.48 % -> 0.42 %, same floats and fit time; caps 8 / 3 / 2 / 1.5 per voxel gave
        0.0150 / 0.0132 / 0.0131 / 0.0121 at 34 / 36 / 40 / 46 units per ray against 35.)"""
        f = (self.max_slope / (W1 * self.to_voxel[bs]).norm(dim=2).clamp_min(1e-30)).clamp_max(1.0)
        return W1 * f[:, :, None], b1 * f

    def _lm_vp(self):
        self._lm(full=False)

    def _lm_full(self):
        self._lm(full=True)

    def _lbfgs(self, vp):
        torch = self.torch
        W1 = self.W1.clone().requires_grad_(True)
        b1 = self.b1.clone().requires_grad_(True)
        if vp:
            params = [W1, b1]
            w2, b2 = self.w2, self.b2
        else:
            w2 = self.w2.clone().requires_grad_(True)
            b2 = self.b2.clone().requires_grad_(True)
            params = [W1, b1, w2, b2]
        state = dict(w2=self.w2, b2=self.b2, loss=float("inf"))
        scale = 1.0 / max(float(self.project(self.W1, self.b1)[2].sum()), 1e-30)
        best = dict(loss=float("inf"))
        per = 10 if self.max_iter is None else max(1, min(10, self.max_iter))
        opt = torch.optim.LBFGS(params, lr=1.0, max_iter=per, history_size=50, tolerance_grad=0.0,
                                tolerance_change=0.0, line_search_fn="strong_wolfe")

        def closure():
            self.clock.tick()
            if "W1" in best and self.clock.left() <= 0:
                raise _OutOfTime()
            opt.zero_grad()
            if vp:
                S = self.feats(W1, b1)
                cw2, cb2, ploss = self.project(W1, b1, S=S.detach())
                state["w2"], state["b2"] = cw2, cb2
                loss = ((self.predict(S, cw2, cb2) - self.Y) ** 2 * self.Wt).sum()
                extra = float(ploss.sum()) - float(loss.detach())    # the ridge term: constant in (W1, b1)
                total = (loss + extra) * scale
            else:
                loss = self.data_loss(W1, b1, w2, b2).sum()
                total = loss * scale
            total.backward()
            val = float(total.detach()) / scale
            if math.isfinite(val) and val < best["loss"]:
                best.update(loss=val, W1=W1.detach().clone(), b1=b1.detach().clone(),
                            w2=(state["w2"] if vp else w2.detach()).clone(),
                            b2=(state["b2"] if vp else b2.detach()).clone())
            return total

        stalls = 0
        while True:
            before = best["loss"]
            base = self.iterations
            try:
                opt.step(closure)
            except _OutOfTime:
                self.iterations = base + int(opt.state[params[0]].get("n_iter", 0))
                if "W1" in best:
                    self.W1, self.b1, self.w2, self.b2 = best["W1"], best["b1"], best["w2"], best["b2"]
                return
            self.iterations = base + per
            self.W1, self.b1, self.w2, self.b2 = best["W1"], best["b1"], best["w2"], best["b2"]
            self.report(best["loss"])
            if self._stop(best["loss"]):
                return
            if not best["loss"] < before:
                stalls += 1
                if stalls >= 3:
                    return
                # restart the quasi-Newton memory from the best point
                with torch.no_grad():
                    W1.copy_(self.W1)
                    b1.copy_(self.b1)
                    if not vp:
                        w2.copy_(self.w2)
                        b2.copy_(self.b2)
                opt = torch.optim.LBFGS(params, lr=1.0, max_iter=per, history_size=50, tolerance_grad=0.0,
                                        tolerance_change=0.0, line_search_fn="strong_wolfe")
            else:
                stalls = 0

    def _lbfgs_vp(self):
        self._lbfgs(vp=True)

    def _lbfgs_full(self):
        self._lbfgs(vp=False)

    def _adam(self):
        torch = self.torch
        params = [p.clone().requires_grad_(True) for p in (self.W1, self.b1, self.w2, self.b2)]
        lr0 = 1e-2
        opt = torch.optim.Adam(params, lr=lr0)
        total_t = max(self.clock.left(), 1e-3)
        best = float("inf")
        scale = 1.0 / max(float(self.data_loss(*[p.detach() for p in params]).sum()), 1e-30)
        while True:
            opt.zero_grad()
            loss = self.data_loss(*params).sum()
            (loss * scale).backward()
            val = float(loss.detach())
            if val < best:
                best = val
                self.W1, self.b1, self.w2, self.b2 = [p.detach().clone() for p in params]
            self.iterations += 1
            self.report(best)
            if self._stop(best):
                return
            if self.max_iter is not None:
                frac = min(1.0, self.iterations / self.max_iter)
            else:
                frac = min(1.0, 1.0 - self.clock.left() / total_t)
            for gr in opt.param_groups:
                gr["lr"] = lr0 * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac)))
            opt.step()

    def params_numpy(self):
        return [a.detach().double().cpu().numpy() for a in (self.W1, self.b1, self.w2, self.b2)]

    def brick_params(self):
        """One (W1, b1, w2, b2) tuple of numpy arrays per trained brick."""
        W1, b1, w2, b2 = self.params_numpy()
        return [(W1[i], b1[i], w2[i], float(b2[i])) for i in range(self.B)]


# ------------------------------------------------------------------ public
def _resolve_dtype(torch, dtype):
    if dtype is None:
        return torch.float32
    if isinstance(dtype, str):
        name = dtype.replace("torch.", "")
        if name in ("float32", "float", "single"):
            return torch.float32
        if name in ("float64", "double"):
            return torch.float64
        raise FitError(f"dtype must be 'float32' or 'float64', got {dtype!r}.")
    if dtype in (torch.float32, np.float32):
        return torch.float32
    if dtype in (torch.float64, np.float64):
        return torch.float64
    raise FitError(f"dtype must be float32 or float64, got {dtype!r}.")


def _resolve_device(torch, device):
    try:
        dev = torch.device(device or "cpu")
    except (RuntimeError, TypeError):
        raise FitError(f"Unknown torch device {device!r}; use 'cpu' or 'cuda'.") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise FitError("device='cuda' was asked for but PyTorch sees no CUDA GPU; use device='cpu'.")
    return dev


def _pick_method(method, neurons):
    if method is None:
        return DEFAULT_METHOD if neurons <= LM_MAX_NEURONS else DEFAULT_METHOD_LARGE
    if method not in METHODS:
        raise FitError(f"Unknown fit method {method!r}; choose one of {', '.join(METHODS)}.")
    return method


def _shards(torch, dev, bricks, neurons, target_rmse):
    """How many threads train this batch of bricks (an auto round's): one per torch thread on
    CPU, each with at least SHARD_MIN_WORK training samples x units; 1 on a GPU, for a small
    batch, or with a target (the trainer's target test is on the whole batch's error).  The
    split depends on the thread count, as an auto fit already does on the machine's speed."""
    threads = torch.get_num_threads()
    if dev.type != "cpu" or threads < 2 or target_rmse is not None or len(bricks) < 2:
        return 1
    work = sum(len(b["y"]) for b in bricks) * int(neurons)
    return int(max(1, min(threads, len(bricks), work // SHARD_MIN_WORK)))


def _workers(torch, dev):
    """Threads that train a round's batches side by side: torch's threads on CPU, 1 on a GPU."""
    return max(1, torch.get_num_threads()) if dev.type == "cpu" else 1


def _split(bricks, n):
    """``n`` runs of consecutive bricks with about equal training samples (index arrays)."""
    cum = np.cumsum([len(b["y"]) for b in bricks], dtype=np.float64)
    cuts = np.searchsorted(cum, cum[-1] * np.arange(1, n) / n, side="left") + 1
    cuts = np.unique(np.clip(cuts, 1, len(bricks) - 1))
    return [r for r in np.split(np.arange(len(bricks)), cuts) if len(r)]


class _Sharded:
    """The trainers of one batch's shards, read as one: ``brick_params()`` in the batch's
    order, ``iterations`` (steps run side by side: the most any shard ran) and ``history``
    ((elapsed, rmse) of the whole batch: each shard's latest loss summed)."""

    def __init__(self, trainers):
        self.trainers = trainers
        self.iterations = max(t.iterations for t in trainers)
        events = sorted((t_, j, r) for j, tr in enumerate(trainers) for t_, r in tr.history)
        latest = [None] * len(trainers)
        self.history = []
        for t_, j, r in events:
            latest[j] = r
            if all(v is not None for v in latest):
                self.history.append((t_, math.sqrt(sum(v * v for v in latest))))

    def brick_params(self):
        return [p for tr in self.trainers for p in tr.brick_params()]


def _parallel(torch, clock, prob, tasks, workers):
    """Run ``tasks`` (each a function of a clock that trains bricks) on ``workers`` threads;
    their results, in order.

    The bricks' problems are independent, and a batch of tiny nets leaves torch's
    own threads idle (a 32 s auto fit of s157 frame 21: 32.4 s of CPU with 2 threads
    against 33.4 s with 1), so batches run side by side, each with torch at one
    thread (two 1-thread fits in two threads: 36.0 s wall for both, 1.85x).  One
    thread per batch also keeps every solve single-threaded, which is what makes it
    safe (:func:`_spd_solve`).  A task gets its own clock (:meth:`_Clock.shard`) when it
    starts (its deadline is set from there, within the fit's); the calling thread
    reports progress (the running tasks' losses summed) and watches for a cancel.
    A cancel or any task's error stops them all; it is raised here once every
    thread has returned."""
    if int(workers) <= 1:
        return [t(clock) for t in tasks]      # one thread: in this one, with the fit's own clock
    abort = threading.Event()
    lock = threading.Lock()
    todo = list(range(len(tasks)))
    out = [None] * len(tasks)
    clocks = {}
    errors = []

    def work():
        while not abort.is_set():
            with lock:
                if not todo:
                    return
                j = todo.pop(0)
                c = clocks[j] = clock.shard(abort)
            try:
                out[j] = tasks[j](c)
            except BaseException as e:       # noqa: BLE001 - handed to the caller's thread below
                errors.append(e)
                abort.set()

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    pool = [threading.Thread(target=work, name=f"qnet-fit-{j}", daemon=True)
            for j in range(max(1, min(int(workers), len(tasks))))]
    try:
        for w in pool:
            w.start()
        try:
            for w in pool:
                while w.is_alive():
                    w.join(PROGRESS_INTERVAL)
                    with lock:
                        running = [clocks[j] for j in clocks if out[j] is None]
                    if running:
                        clock.stage = clock.prefix + running[0].stage
                        clock.iteration = max(c.iteration for c in running)
                        clock.loss = float(sum(c.loss for c in running))
                        clock.rmse = math.sqrt(max(clock.loss, 0.0)) * prob.y_scale
                    clock.tick()            # progress, and FitCancelled on a cancel
        except BaseException:
            abort.set()
            for w in pool:
                w.join()
            raise
    finally:
        torch.set_num_threads(threads)
    if errors:
        # the error that stopped the rest (theirs are FitCancelled from the abort)
        raise next((e for e in errors if not isinstance(e, FitCancelled)), errors[0])
    return out


def _train_tasks(torch, prob, bricks, neurons, seconds, dev, seed, dt, method, max_iter, init, n):
    """:func:`_train` of ``bricks`` in ``n`` shards of consecutive bricks, as tasks for
    :func:`_parallel`, and the function that joins their results into one."""
    parts = _split(bricks, n) if n > 1 else [np.arange(len(bricks))]

    def task(idx, j):
        return lambda c: _train(torch, prob, [bricks[i] for i in idx], neurons, seconds, None, dev,
                                seed if j == 0 else [int(seed), j], dt, c, method, max_iter,
                                init=None if init is None else [init[i] for i in idx])

    def join(res):
        if len(res) == 1:
            return res[0]
        return _Sharded([r[0] for r in res]), np.concatenate([r[1] for r in res]), np.concatenate([r[2] for r in res])

    return [task(idx, j) for j, idx in enumerate(parts)], join


def _train(torch, prob, bricks, neurons, seconds, target_rmse, dev, seed, dt, clock, method, max_iter=None,
           init=None):
    """Train one batch of bricks with the same unit count for at most ``seconds``
    (the final float64 evaluation included).  Returns (trainer, sse, max_abs),
    sse and max_abs per brick over every voxel, original units."""
    clock.stage = "init"
    clock.tick(force=True)
    outer = clock.deadline
    n_vox = sum(len(b["y_full"]) for b in bricks)
    # Reserve time for the final float64 full-grid evaluation (measured ~4e7
    # voxel x neuron evaluations a second on one busy core).
    reserve = min(0.25 * seconds, 0.05 + n_vox * neurons / 3e7)
    clock.deadline = min(outer, time.perf_counter() + seconds - reserve)
    # Tiny problems run single-threaded on CPU: their ops are too small to
    # split, and OpenMP threads on a busy machine cost more than they give
    # (measured: 60 LM steps of a 16^3, 32-neuron fit, 0.3 s vs 10+ s).
    threads = torch.get_num_threads()
    work = len(bricks) * max(len(b["y"]) for b in bricks) * neurons
    small = dev.type == "cpu" and work < SMALL_WORK and threads > 1
    if small:
        torch.set_num_threads(1)
    try:
        tr = _Trainer(torch, prob, neurons, dt, dev, seed, clock, bricks=bricks, init=init)
        tr.run(method, target_rmse, max_iter)
        clock.deadline = outer
        clock.stage = "evaluating"
        clock.tick(force=True)
        sse, mx = tr.full_error(per_brick=True)
    finally:
        clock.deadline = outer
        if small:
            torch.set_num_threads(threads)
    return tr, sse, mx


def _warm_units(prob, warm, index_to_world):
    """Warm start from ``warm`` (a Proxy, e.g. the previous frame's): per brick
    of ``prob``, the hidden units (W1, b1) of the warm net whose box holds the
    brick's centre, re-expressed exactly in this brick's normalised coordinates
    (an affine transform of each unit's plane), or None where no net does:
    (W1, b1, the warm net, the mask of its units kept).

    The two index spaces differ (each frame's volume is cropped to its smoke):
    x_o = R x_n + q with [R q] = warm.world_to_index @ index_to_world.  This
    brick's x_n = m + h u_n (centre m, half-size h); the warm net's input is
    u_o = a (x_o - lo_o) - 1 with a = 2 / (hi_o - lo_o).  So
    W1 u_o + b1 = (W1 diag(a) R diag(h)) u_n + W1 (a (R m + q - lo_o) - 1) + b1."""
    A = warm.world_to_index @ np.asarray(index_to_world, dtype=np.float64)
    R, q = A[:3, :3], A[:3, 3]
    lat = warm.lattice()
    if lat is not None:
        # the warm net under a point: its lattice cell (a lookup, not a scan over every net)
        edges, cell = lat
        cells = tuple(len(e) - 1 for e in edges)
        by_cell = dict(zip(cell.tolist(), warm.nets))

        def holder(c):
            ijk = [int(np.searchsorted(e, v, side="right")) - 1 for e, v in zip(edges, c)]
            if any(i < 0 or i >= n for i, n in zip(ijk, cells)):
                return None
            src = by_cell.get(int(np.ravel_multi_index(ijk, cells)))
            return src if src is not None and src.contains(c[None, :])[0] else None
    else:
        def holder(c):
            return next((n for n in warm.nets if n.contains(c[None, :])[0]), None)
    out = []
    for b in prob.bricks:
        lo_n, hi_n = np.asarray(b["lo"], dtype=np.float64), np.asarray(b["hi"], dtype=np.float64)
        m, h = 0.5 * (lo_n + hi_n), 0.5 * (hi_n - lo_n)
        c = R @ m + q
        src = holder(c)
        if src is None:
            out.append(None)
            continue
        a = 2.0 / (src.hi - src.lo)
        W1 = src.W1 @ (a[:, None] * R * h[None, :])
        b1 = src.b1 + src.W1 @ (a * (c - src.lo) - 1.0)
        # Only units whose transition crosses this brick carry over: a unit
        # saturated over the whole brick (|b1| > |W1|_1 + WARM_MARGIN on
        # [-1, 1]^3) is a constant here, collinear with the bias and with no
        # gradient to move it; those rows are drawn afresh by the trainer.
        live = np.abs(b1) <= np.abs(W1).sum(axis=1) + WARM_MARGIN
        out.append((W1[live], b1[live], src, live))
    return out


def _fit_one(torch, volume, prob, neurons, seconds, target_rmse, dev, seed, dt, clock, method, max_iter=None,
             warm=None):
    method = _pick_method(method, neurons)
    t0 = clock.elapsed()
    init = None
    if warm is not None:
        init = [u[:2] if u is not None else (np.zeros((0, 3)), np.zeros(0)) for u in _warm_units(prob, warm, volume.index_to_world)]
    # one batch, whatever the thread count: fixed settings with max_iter and no target give the
    # same proxy on any machine (the cluster runs' bit-for-bit promise); auto fits stop on a clock anyway
    tr, sse, mx = _train(torch, prob, prob.bricks, neurons, seconds, target_rmse, dev, seed, dt, clock, method,
                         max_iter, init=init)
    mse = float(sse.sum()) / prob.n_total
    rmse = math.sqrt(mse)
    info = dict(method=method, neurons=int(neurons), iterations=int(tr.iterations),
                mse=mse, rmse=rmse, max_abs=float(mx.max()), rmse_rel=rmse / prob.y_scale,
                train_seconds=clock.elapsed() - t0, target_met=(None if target_rmse is None else bool(rmse <= target_rmse)),
                history=tr.history)
    return tr.brick_params(), info


def _build_proxy(volume, prob, params, info, extra_meta):
    from .._version import __version__
    from ..proxy import Net, Proxy
    from ..proxy.model import density_fingerprint
    nets = []
    for b, p in zip(prob.bricks, params):
        if p is None:
            continue                      # auto mode found this brick's density worth less than a net
        W1, b1, w2, b2 = p
        nets.append(Net(W1=np.ascontiguousarray(W1), b1=np.ascontiguousarray(b1),
                        w2=np.ascontiguousarray(w2), b2=float(b2),
                        lo=np.asarray(b["lo"], dtype=np.float64), hi=np.asarray(b["hi"], dtype=np.float64),
                        y_scale=float(prob.y_scale), y_shift=float(prob.y_shift)))
    grid = None if prob.grid == (1, 1, 1) else tuple(int(v) for v in prob.grid)
    lo = prob.offset - 0.5
    hi = prob.offset + np.array(prob.shape) - 0.5
    meta = dict(volume.meta) if getattr(volume, "meta", None) else {}
    meta.update(extra_meta)
    meta.update(dict(
        density_fingerprint=density_fingerprint(volume.density),    # what it was fitted to (check_matches)
        training=dict(mse=info["mse"], rmse=info["rmse"], max_abs=info["max_abs"], rmse_rel=info["rmse_rel"],
                      max_density=prob.y_scale, evaluated_on="every voxel centre of the tight bounds"),
        neurons=info["neurons"], bricks=list(prob.grid), bricks_nonempty=len(nets),
        bricks_empty=int(prob.empty + len(prob.bricks) - len(nets)), method=info["method"], iterations=info["iterations"],
        tight_shape=list(prob.shape), tight_offset=[int(v) for v in prob.offset],
        bounds_index=[lo.tolist(), hi.tolist()], voxel_floats=int(prob.n_total),
        library_version=__version__))
    args = dict(index_to_world=np.array(volume.index_to_world, dtype=np.float64),
                shape=tuple(int(v) for v in prob.source_shape), nets=nets, meta=meta)
    proxy = Proxy(brick_grid=grid, **args)
    proxy.meta["floats"] = proxy.n_floats()
    return proxy


def _net_floats(neurons):
    # what one more net of H units adds to Proxy.n_floats in the lattice layout (8-byte words): W1 (3H)
    # + b1 (H) + w2 (H) + b2, and its unit count's byte or two (the planning estimate; _nets_floats is
    # exact, and _lattice_floats counts the lattice's own words)
    return 5 * int(neurons) + 1 + units_dtype(int(neurons)).itemsize / 8


def _nets_floats(units):
    # exactly what Proxy.n_floats counts for nets of these unit counts (0: no net), less the lattice's
    return nets_words(h for h in units if h > 0)


def _float_cap(voxels, max_floats=None):
    # the most floats an auto fit may store: max_floats when asked, else the grid's voxels / AUTO_FLOAT_RATIO
    return int(max_floats) if max_floats is not None else max(1, int(voxels) // AUTO_FLOAT_RATIO)


def _lattice_floats(grid):
    # the lattice planes (n + 1 per axis), the shared y_scale / y_shift, and one bit per cell (which hold a net)
    return int(sum(int(n) + 1 for n in grid)) + 2 + layout_words(0, 0, int(np.prod([int(n) for n in grid])))


def _columns(grid_shape, edges, units):
    """Per axis, the brick columns along it: (units summed along each, nets along each, voxel
    columns in each), the axis-aligned rays that render_cost and walk_cost average over.

    ``units``: (nx, ny, nz) array of units per brick cell (0 = empty)."""
    units = np.asarray(units, dtype=np.float64).reshape(grid_shape)
    widths = [np.diff(e).astype(np.float64) for e in edges]
    for axis in range(3):
        o = [w for i, w in enumerate(widths) if i != axis]
        yield units.sum(axis=axis), (units > 0).sum(axis=axis), np.outer(o[0], o[1])


def render_cost(grid_shape, edges, units):
    """Mean hidden units a ray evaluates, summed over the bricks it crosses,
    over the axis-aligned rays through the tight bounds that cross a brick
    with units (one ray per voxel column, the three axes averaged).

    ``units``: (nx, ny, nz) array of units per brick cell (0 = empty)."""
    vals = []
    for per_ray, _, rays in _columns(grid_shape, edges, units):
        hit = per_ray > 0
        if hit.any():
            vals.append(float((per_ray[hit] * rays[hit]).sum() / rays[hit].sum()))
    return float(np.mean(vals)) if vals else 0.0


def walk_cost(grid_shape, edges, units):
    """What the compiled kernel pays per ray, over the axis-aligned rays of every voxel column
    of the tight bounds (the three axes averaged), as mean counts: ``units`` (hidden units
    evaluated), ``segments`` (net sub-domains: one gather and one record load each) and ``cells``
    (lattice cells walked).  Unlike :func:`render_cost` every column counts, those that cross no
    net too, so two lattices over the same bounds compare on the same rays.

    ``units``: (nx, ny, nz) array of units per brick cell (0 = empty)."""
    out = np.zeros(3)
    for axis, (per_ray, nets, rays) in enumerate(_columns(grid_shape, edges, units)):
        out += [float((per_ray * rays).sum() / rays.sum()), float((nets * rays).sum() / rays.sum()),
                float(grid_shape[axis])]
    return dict(zip(("units", "segments", "cells"), (out / 3).tolist()))


#: The kernel's cost of a net entered (a segment) and of a lattice cell walked, in units
#: (walk_cost).  From the frame times of nine auto fits of smoke128 and smoke256 with 4-, 8- and
#: 16-voxel bricks, one core of an AVX2 EPYC (bench/bench_auto_edges.py,
#: bench/results/issue10_auto_edges.json): with cells at 0.08 (the kernel's rdtsc breakdown:
#: 0.66 ns a cell against ~8.5 ns a unit), least squares puts a segment at 5.0 units (rms
#: residual 1.9 ms; 4.1 in an earlier run of the same fits); 3 orders every sample's fits as
#: their frame times do in both runs, 5 did not in the earlier one.
SEGMENT_UNITS = 3.0
CELL_UNITS = 0.08


def kernel_cost(grid_shape, edges, units):
    """One number for the kernel's work per ray: units + SEGMENT_UNITS x segments + CELL_UNITS x cells
    (:func:`walk_cost`); what the auto mode's coarse-lattice trial is judged by."""
    w = walk_cost(grid_shape, edges, units)
    return w["units"] + SEGMENT_UNITS * w["segments"] + CELL_UNITS * w["cells"]


#: Explicit neurons and bricks may ask for a model of up to this many floats per voxel of the grid.
MAX_FLOATS_PER_VOXEL = 4


def _check_fit_size(volume, neurons, bricks, max_samples, max_floats):
    """Refuse, before anything is allocated, a network or a brick grid that cannot be fitted here:
    more memory than this machine has, or (explicit bricks) more floats than the grid is worth --
    for auto units the float cap, else MAX_FLOATS_PER_VOXEL per voxel."""
    from ..limits import available_memory, check_memory

    d = np.asarray(volume.density)
    voxels = int(d.size)
    if voxels == 0 or not np.any(d):
        return                                   # _Problem says it in words
    _, mask = _tight(d)
    grid = (1, 1, 1) if bricks in (None, "auto") else _normalise_bricks(bricks, mask.shape)
    auto_n = neurons == "auto"
    units = AUTO_UNITS[0] if auto_n else int(neurons or (DEFAULT_NEURONS_SINGLE if grid == (1, 1, 1)
                                                          else DEFAULT_NEURONS_BRICK))
    if grid != (1, 1, 1):
        # non-empty bricks, counted without building them (each axis split as _Problem splits it)
        nets = _count_bricks(mask, [_edges(n, b) for n, b in zip(mask.shape, grid)])
        floats = nets_words([units] * nets)
        if auto_n:
            cap = _float_cap(voxels, max_floats)
            why = f"the float cap of {cap} (max_floats; default voxels / {AUTO_FLOAT_RATIO})"
        else:
            cap = MAX_FLOATS_PER_VOXEL * voxels
            why = f"{MAX_FLOATS_PER_VOXEL} floats for each of the grid's {voxels} voxels"
        if floats > cap:
            per_axis = max(1, int((cap / _net_floats(units)) ** (1 / 3)))
            raise FitError(f"bricks={bricks!r} splits the smoke into {nets} non-empty bricks whose nets of "
                           f"{units} unit{'s' if units != 1 else ''} would store {floats} floats, more than {why}; use at most about "
                           f"{per_axis} bricks per axis, fewer units, or bricks='auto'.")
    else:
        nets = 1
    # Memory: the training samples x units (activations, gradients, Jacobian) and each net's units^2 solve.
    samples = min(int(max_samples) if max_samples is not None else AUTO_MAX_SAMPLES, voxels)
    h = units if not auto_n else AUTO_UNITS[-1]
    need = 8 * (6 * samples * h + 3 * nets * h * h)
    avail = available_memory()
    if not auto_n and avail is not None and need > 0.8 * avail:
        room = 0.8 * avail / 8
        most = max(1, int((-6 * samples + math.sqrt(36 * samples ** 2 + 12 * nets * room)) / (6 * nets)))
        check_memory(need, f"A fit with neurons={neurons!r}{'' if nets == 1 else f' on {nets} bricks'}",
                     f"use at most about {most} neurons here", error=FitError, available=avail)


def fit(volume, neurons=None, bricks=None, seconds=60.0, target_rmse=None, device="cpu", seed=0,
        dtype=None, progress=None, cancel=None, method=None, max_samples=None, max_iter=None, max_floats=None,
        warm_start=None, whole_budget=False, coarse_trial=True):
    """Fit a neural density proxy to ``volume`` and return a ``Proxy``.

    neurons: hidden units per net (default 256 single / 24 per brick), or "auto".
    bricks:  None or (1,1,1) for one net over the tight bounds; an int or three
             ints for a grid of bricks over the tight bounds (empty bricks get no
             net); or "auto".
    seconds: wall-clock budget for the whole call (sampling, training, final
             evaluation, counted from the call), a promise: the call returns
             within 1.1 x seconds + SETUP_S, whatever the mode
             (``tests/test_train.py`` checks it).
             target_rmse: stop as soon as the density RMSE over
             every voxel of the tight bounds (original units) is at most this.
    method:  None (the measured default) or one of METHODS.
    max_iter: optional cap on optimiser iterations (with it, and no target, a
             fit on CPU is bit-for-bit reproducible whatever the machine load;
             a pure time budget is not, since it decides the iteration count).
    max_samples: training-sample budget (see the module docstring); default
             DEFAULT_MAX_SAMPLES["single"] for one net, ["bricked"] for bricks.
    max_floats: auto mode only: the most floats the proxy may store (default
             the voxel count of the grid / AUTO_FLOAT_RATIO).
    coarse_trial: auto bricks only: after a search that met its target early,
             try a coarser lattice and keep the model the kernel renders
             cheaper (see _coarse_trial); False keeps the first search's.
    warm_start: a Proxy (the previous frame's) whose hidden units start the
             fit: each brick takes the units of the warm net holding its centre
             (see _warm_units); in auto mode also its unit count (see
             WARM_ROUNDS: a warm start far from the target gives way to a cold
             search).  The output layer is solved afresh (variable projection).
    progress(dict(iteration, loss, rmse, elapsed, eta, stage)) is called at
    every stage change and then at most every PROGRESS_INTERVAL (0.1 s); the
    work between two polls is chunked so the longest gap measured on the plume
    was 0.20 s (512-neuron L-BFGS) / 0.13 s (bricked LM).  ``rmse`` is the
    sampled estimate in density units, ``eta`` the budget left.  ``cancel``
    (callable or threading.Event) is polled at the same points (every
    optimiser step and inside it) and raises FitCancelled (measured 6-90 ms
    after the event was set).

    The returned proxy's ``meta["training"]`` holds the error over every voxel
    centre of the tight bounds, in float64 and original units (mse, rmse,
    max_abs, rmse_rel = rmse / max density).  Empty bricks get no net; as
    proxy.Proxy (format v1) wants one net per grid cell when ``brick_grid`` is
    set, a bricked proxy with empty bricks has ``brick_grid=None`` and the grid
    in ``meta["bricks"]``.  Tiny CPU problems run with one torch thread
    (restored afterwards).

    Auto mode (``neurons="auto"`` and/or ``bricks="auto"``): see _auto_fit.
    ``meta["target_met"]`` says whether the target was reached;
    ``meta["auto_search"]`` holds the rounds, the reached error and the target.
    """
    # The budget counts from the call, one-time imports included (torch, and
    # torch._dynamo with the first optimiser: up to several seconds on a loaded
    # machine), so that the promise holds for a fresh process too.
    called = time.perf_counter()
    # Arguments first: a refusal costs no torch import and prints no progress.
    if not hasattr(volume, "density") or not hasattr(volume, "index_to_world"):
        raise FitError("fit() needs a qnet_addon Volume (density array + index_to_world matrix).")
    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
        raise FitError(f"seconds must be a positive finite number, got {seconds!r}.")
    auto_n = isinstance(neurons, str)
    auto_b = isinstance(bricks, str)
    if auto_n and neurons != "auto" or auto_b and bricks != "auto":
        raise FitError("neurons and bricks take a number or the string 'auto'.")
    if not auto_n and neurons is not None and (isinstance(neurons, bool) or not isinstance(neurons, (int, np.integer))
                                               or neurons < 1):
        raise FitError(f"neurons must be a positive int or 'auto', got {neurons!r}.")
    if target_rmse is not None and not (isinstance(target_rmse, (int, float)) and target_rmse > 0
                                        and math.isfinite(target_rmse)):
        raise FitError(f"target_rmse must be a positive finite number, got {target_rmse!r}.")
    if max_floats is not None and not (isinstance(max_floats, (int, float)) and max_floats >= 1):
        raise FitError(f"max_floats must be a positive number, got {max_floats!r}.")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise FitError(f"seed must be a whole number of 0 or more, got {seed!r}.")
    _check_fit_size(volume, neurons, bricks, max_samples, max_floats)
    auto = isinstance(neurons, str) or isinstance(bricks, str)
    may_optim = (method in ("vp-lbfgs", "lbfgs", "adam") or auto
                 or (method is None and isinstance(neurons, (int, np.integer)) and neurons > LM_MAX_NEURONS)
                 or (method is None and neurons is None and bricks in (None, 1, (1, 1, 1))
                     and DEFAULT_NEURONS_SINGLE > LM_MAX_NEURONS))
    torch = _import_torch(warm=may_optim)
    clock = _Clock(seconds, progress, cancel, start=called)
    clock.tick(force=True)
    dt = _resolve_dtype(torch, dtype)
    dev = _resolve_device(torch, device)
    threads = torch.get_num_threads()
    rng = np.random.default_rng(seed)
    clock.stage = "sampling"
    if not (auto_n or auto_b):
        prob = _Problem(volume, bricks, max_samples, rng)
        if neurons is None:
            neurons = DEFAULT_NEURONS_SINGLE if prob.grid == (1, 1, 1) else DEFAULT_NEURONS_BRICK
        left = clock.left()
        params, info = _fit_one(torch, volume, prob, int(neurons), left, target_rmse, dev, seed, dt, clock, method,
                                max_iter, warm=warm_start)
        search = None
    else:
        prob, params, info, search = _auto_fit(torch, volume, neurons, bricks, target_rmse, max_samples,
                                              dev, seed, dt, clock, method, max_floats, warm_start,
                                              whole_budget=whole_budget)
        if search["stopped"] == "warm start given up":
            # The warm units were still far from the target after WARM_ROUNDS training rounds, where
            # they crawl: the search starts again cold in the time left, on the same samples, and
            # the better of the two stands.
            clock.stage = "cold search (the warm start missed)"
            cold = _auto_fit(torch, volume, neurons, bricks, target_rmse, max_samples, dev, seed, dt, clock,
                             method, max_floats, None, whole_budget=whole_budget, prob=prob)
            given_up = dict(rmse=info["rmse"], rounds=len(search["rounds"]),
                            seconds=search["rounds"][-1]["seconds"], kept=bool(info["rmse"] < cold[2]["rmse"]))
            if given_up["kept"]:       # the warm model is the better one (the cold search's time was short)
                search = dict(search, stopped=cold[3]["stopped"], cold_rmse=cold[2]["rmse"])
            else:
                prob, params, info, search = cold
            search["warm_start_given_up"] = given_up
        elif coarse_trial and (edge := _coarse_trial_edge(prob, bricks, warm_start, whole_budget, search)):
            prob, params, info, search = _coarse_trial(torch, volume, neurons, max_samples, dev, seed, dt, clock,
                                                       method, max_floats, seconds, edge, prob, params, info, search)
        target_rmse = search["target_rmse"]
    units = [0 if p is None else len(p[1]) for p in params]    # None: a brick auto mode left without a net
    extra = dict(seed=int(seed), dtype=str(dt).replace("torch.", ""), device=str(dev), torch_threads=threads,
                 seconds=clock.elapsed(), seconds_budget=float(seconds), target_rmse=target_rmse,
                 target_met=info["target_met"],
                 units_per_brick=[h for h in units if h], bricks_dropped=units.count(0),
                 render_cost=_prob_render_cost(prob, units),
                 train_samples=int(sum(len(b["y"]) for b in prob.bricks)))
    if search is not None:
        extra["auto_search"] = search
    clock.stage = "done"
    clock.tick(force=True)
    hist = info["history"]
    extra["history"] = [[round(t, 3), r] for t, r in hist[:: max(1, len(hist) // 200)]]   # (elapsed s, est. rmse)
    return _build_proxy(volume, prob, params, info, extra)


def _coarse_trial_edge(prob, bricks, warm, whole_budget, search):
    """The brick edge of the auto mode's coarse-lattice trial (see _coarse_trial), or None where it
    is not tried: explicit bricks, a warm start (it keeps its lattice), ``whole_budget``, a missed
    target, or a lattice already within AUTO_COARSE_CELLS x AUTO_COARSE_MIN_RATIO cells across."""
    edge = getattr(prob, "brick_edge", None)
    if bricks != "auto" or warm is not None or whole_budget or not search["target_met"] or not edge:
        return None
    coarse = int(math.ceil(max(prob.shape) / AUTO_COARSE_CELLS))
    return coarse if coarse >= AUTO_COARSE_MIN_RATIO * edge else None


def _coarse_trial(torch, volume, neurons, max_samples, dev, seed, dt, clock, method, max_floats, seconds,
                  edge, prob, params, info, search):
    """After an auto search met its target early on a fine lattice of many cells: the same search
    on a lattice of about AUTO_COARSE_CELLS bricks across, in at most the time the first took
    (at least AUTO_COARSE_SHARE of the budget, never past it); the coarse model stands if it meets
    the target too at a :func:`kernel_cost` below AUTO_COARSE_GAIN x the first's.  The trial stops
    early ("out of reach") once even its best pace of the last two rounds, held for the time it has
    left, would not reach the target (:func:`_reachable_rmse`, the float-cap stop's test).

    Why: the fine lattice's many small nets are the cheapest in units and floats at tight targets,
    but each lattice cell a ray walks and each net it enters costs the kernel as well; where the
    target leaves room, fewer, larger bricks render faster.  Measured on one core of a 2-core AVX2
    EPYC (bench/results/issue10_auto_edges.json): on smoke256 at a 12 % target the 4-voxel search
    met it in 41 s at a kernel cost of 82, the 16-voxel trial in 38 s at 44, and the frame took
    34.7 ms at MRE 0.86 %; on a fresh 256-across bake (s227 frame 30) 19.5 ms against the 4-voxel
    model's 36.4 ms, at MRE 0.74 against 0.33 %.  At 3 % and 6 % on smoke256 the 16-voxel lattice
    missed the target in the whole 120 s (6.0 and 6.2 %): there the fine lattice stands.
    ``search["coarse_trial"]`` records the trial either way.  ``edge``: its brick edge
    (:func:`_coarse_trial_edge`)."""
    t0 = clock.elapsed()
    allowed = min(clock.left(), max(t0, AUTO_COARSE_SHARE * float(seconds)))
    trial = dict(brick_edge=edge, seconds_allowed=round(float(allowed), 3), first_kernel_cost=search["kernel_cost"])
    if allowed < AUTO_MIN_ROUND_S * 4:
        search["coarse_trial"] = dict(trial, kept=False, why="no time left")
        return prob, params, info, search
    deadline, strict = clock.deadline, clock.strict
    clock.deadline = time.perf_counter() + allowed
    clock.stage = clock.prefix = f"coarser bricks ({edge} voxels, fewer cells per ray): "
    try:
        coarse = _auto_fit(torch, volume, neurons, "auto", search["target_rmse"], max_samples, dev, seed, dt, clock,
                           method, max_floats, None, edge=edge, pace_stop=True)
    finally:
        clock.deadline, clock.strict, clock.prefix = deadline, strict, ""
    c = coarse[3]
    kept = bool(c["target_met"] and c["kernel_cost"] < AUTO_COARSE_GAIN * search["kernel_cost"])
    trial.update(kept=kept, brick_edge=c["brick_edge"], kernel_cost=c["kernel_cost"], target_met=c["target_met"],
                 reached_rmse=c["reached_rmse"], stopped=c["stopped"], seconds=round(clock.elapsed() - t0, 3),
                 rounds=len(c["rounds"]))
    if kept:
        coarse[3]["coarse_trial"] = dict(trial, first_brick_edge=search["brick_edge"],
                                         first_reached_rmse=search["reached_rmse"])
        return coarse
    search["coarse_trial"] = trial
    return prob, params, info, search


def _unit_cells(prob, units):
    cells = np.zeros(prob.grid)
    for b, h in zip(prob.bricks, units):
        cells[b["index"]] = h
    return cells


def _prob_render_cost(prob, units):
    return render_cost(prob.grid, prob.edges, _unit_cells(prob, units))


def _auto_grid(shape, edge):
    return tuple(max(1, int(math.ceil(n / edge))) for n in shape)


def _tight(d):
    """(offset, mask) of the non-zero voxels' bounding box."""
    mask = d != 0
    lo, hi = [], []
    for axis in range(3):
        nz = np.flatnonzero(mask.any(axis=tuple(a for a in range(3) if a != axis)))
        lo.append(int(nz[0]))
        hi.append(int(nz[-1]) + 1)
    return np.array(lo), mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]


def _lattice_anchor(index_to_world):
    """The integer index (per axis) of a fixed world point, the origin: brick
    planes sit at anchor + k * edge, so the frames of a sequence whose grids
    differ by whole voxels (an adaptive domain following its smoke) share one
    lattice in world space, and a warm start finds the same brick under every
    brick.  (0.3 is an arbitrary offset, so that a domain centred on the origin,
    whose origin sits on a voxel face, does not round differently per frame.)"""
    p = np.linalg.solve(np.asarray(index_to_world, dtype=np.float64), np.array([0.0, 0.0, 0.0, 1.0]))[:3]
    return np.floor(p + 0.3).astype(np.int64) if np.all(np.isfinite(p)) and np.all(np.abs(p) < 2 ** 52) \
        else np.zeros(3, dtype=np.int64)


def _anchored_edges(offset, shape, edge, anchor):
    """Brick boundaries over the tight box (tight-array voxels 0..n per axis)
    on the planes anchor + k * edge (the outer bricks may be thinner)."""
    out = []
    for a in range(3):
        n = int(shape[a])
        first = int((anchor[a] - offset[a]) % edge)
        out.append(sorted({0, n, *range(first, n, edge)}))
    return out


def _brick_occupancy(mask, edges):
    """Per brick of the lattice ``edges`` over the tight ``mask``: whether it holds smoke (flat)."""
    occ = mask
    for axis, e in enumerate(edges):
        occ = np.logical_or.reduceat(occ, np.asarray(e[:-1], dtype=np.intp), axis=axis)
    return occ.reshape(-1)


def _count_bricks(mask, edges):
    return int(np.count_nonzero(_brick_occupancy(mask, edges)))


def _brick_sums(a, edges):
    """Per brick of the lattice ``edges`` over the tight array ``a``: the sum of ``a`` (flat)."""
    for axis, e in enumerate(edges):
        a = np.add.reduceat(a, np.asarray(e[:-1], dtype=np.intp), axis=axis)
    return a.reshape(-1)


def _drop_plan(mass, zero_sse, budget_sse):
    """The auto fit's rule for bricks that go without a net, on per-brick ``mass`` (sum of |density|)
    and ``zero_sse`` (the error of no net: the sum of squared density): (may_drop, drop), boolean
    masks.  May drop: the faintest by mass, together at most AUTO_DROP_MASS of the mass (a dropped
    brick's density is missing from every ray through it, always with the same sign, so tau feels
    its mass, not its squared error).  Dropped at once: the faintest of those, together at most
    AUTO_DROP_FRACTION of the error budget (exact, no training)."""
    by_mass = np.argsort(mass, kind="stable")
    may_drop = np.zeros(len(mass), dtype=bool)
    may_drop[by_mass[np.cumsum(mass[by_mass]) <= AUTO_DROP_MASS * mass.sum()]] = True
    drop = np.zeros(len(mass), dtype=bool)
    acc = 0.0
    for k in by_mass[may_drop[by_mass]]:
        if acc + zero_sse[k] > AUTO_DROP_FRACTION * budget_sse:
            break
        acc += zero_sse[k]
        drop[k] = True
    return may_drop, drop


def _nets_needed(mask, abs_d, sq_d, edges, budget_sse):
    """How many bricks of the lattice ``edges`` get a net at the start of an auto fit: the occupied
    ones, less those the drop rule (:func:`_drop_plan`) leaves without one.  ``abs_d`` and ``sq_d``:
    |density| and density² over the tight box (computed once for every lattice tried)."""
    occ = _brick_occupancy(mask, edges)
    mass = _brick_sums(abs_d, edges)[occ]
    sse = _brick_sums(sq_d, edges)[occ]
    _, drop = _drop_plan(mass, sse, budget_sse)
    return int(np.count_nonzero(occ)) - int(np.count_nonzero(drop))


def _auto_problem(volume, bricks, target_rmse, cap, net_floats, drops, max_samples, seed, edge=None):
    """The auto search's problem: the brick grid ``bricks`` when given, else bricks of
    ``edge`` (default AUTO_BRICK_EDGE) voxels a side on a lattice anchored in world space, coarsened (counted
    before anything is built) while even the smallest nets, ``net_floats`` each, would not
    fit the float cap ``cap``.  With ``drops`` the bricks the drop rule leaves without a net
    take no floats, so they are not counted.  Every voxel of a brick is sampled, with its
    cell corners (``max_samples`` default AUTO_MAX_SAMPLES)."""
    rng = np.random.default_rng(seed)
    max_samples = max_samples or AUTO_MAX_SAMPLES
    if bricks != "auto":
        return _Problem(volume, bricks, max_samples, rng, corners=True)
    d = np.asarray(volume.density)
    offset, mask = _tight(d)
    if drops:
        tight_d = np.asarray(d[tuple(slice(o, o + n) for o, n in zip(offset, mask.shape))], dtype=np.float64)
        abs_d, sq_d = np.abs(tight_d), tight_d * tight_d
        del tight_d
    anchor = _lattice_anchor(volume.index_to_world)
    edge = int(edge or AUTO_BRICK_EDGE)
    while True:
        edges = _anchored_edges(offset, mask.shape, edge, anchor)
        if all(len(x) <= 2 for x in edges):
            break
        nets = _nets_needed(mask, abs_d, sq_d, edges, target_rmse ** 2 * mask.size) if drops else \
            _count_bricks(mask, edges)
        if nets * net_floats + _lattice_floats(tuple(len(x) - 1 for x in edges)) <= cap:
            break
        edge = int(math.ceil(edge * 1.5))
    if drops:
        del abs_d, sq_d
    prob = _Problem(volume, None, max_samples, rng, corners=True, edges=edges)
    prob.brick_edge = edge
    return prob


def _auto_fit(torch, volume, neurons, bricks, target_rmse, max_samples, dev, seed, dt, clock, method, max_floats,
              warm=None, whole_budget=False, prob=None, pace_stop=False, edge=None):
    """Adaptive search for the least render cost that meets the target.

    The grid: ``bricks`` when given, else bricks of about ``edge`` (default: a
    warm start's, else AUTO_BRICK_EDGE) voxels a side over the tight bounds (coarsened while even the smallest nets
    would not fit the float cap).  Empty bricks get nothing.  The unit ladder
    (AUTO_UNITS with ``neurons="auto"``, else the given count alone) starts at 0 (no net): a brick whose
    whole density is worth less than its net is dropped, its error known
    exactly (the sum of its squared voxels), so before any training the
    faintest bricks, together at most AUTO_DROP_FRACTION of the error budget,
    get no net.  Every other brick starts at AUTO_START_UNITS units (or the
    given ``neurons``); then rounds, each training the bricks that changed
    (batched per unit count, warm-started from their previous hidden layer):

    * while the full-grid RMSE misses the target, floats go where they buy
      the most error: the bricks above the target per voxel move one step up
      AUTO_UNITS, best gain per float first (a step's gain is measured when
      the brick has been at that level before, else estimated as half its
      error).  Within the float cap (``max_floats``, default grid voxels /
      AUTO_FLOAT_RATIO) a step is free; at the cap it is paid for by steps
      down where the error per freed float is least (measured, exact for a
      drop, else estimated as doubling), and only when the loss is under
      AUTO_TRADE x the gain;
    * once it is met, the smoothest bricks (error per voxel under
      AUTO_SMOOTH x target^2) try one step down, keeping the step where the
      total stays within the target;
    * bricks that did not move keep training where they stopped.

    A brick keeps whichever of its candidates had the lower error (upward) or
    the fewer units within the error budget (downward); a step down that pays
    for a step up is kept whatever it costs (it was planned to).  It stops
    when the target is met and nothing is left to shrink, or the budget runs
    out, or a round changes nothing, or the model is at the float cap (at least
    AUTO_CAP_BOUND of it) and even its best pace of the last two rounds, held
    for the rest of the budget, would not reach the target.  (Fresh noise bakes
    at 3 %: s131 frame 30 stops at 53 s with 3.66 %, where the whole 120 s gave
    3.69 %; s157 frame 24 at 29 s with 3.54 % where running on gave 3.45 % at
    87 s; a 10-frame s157 sequence took 36 % less time, each frame 0.03-0.08 %
    points higher.  The target was missed either way; ``whole_budget=True``
    trains on to the end instead.)  The result says the reached RMSE, the target and why
    it stopped (``stopped``: "target met", "budget", "float cap" or "no
    progress"; with ``pace_stop``, the coarse trial's, also "out of reach") either way, its brick
    edge and its :func:`kernel_cost`.

    When this search meets the target early on a lattice of many cells,
    :func:`fit` runs it once more on a lattice about AUTO_COARSE_CELLS bricks
    across and keeps whichever renders cheaper (:func:`_coarse_trial`).
    """
    d = np.asarray(volume.density)
    if target_rmse is None:
        peak = float(np.max(np.abs(d))) if d.size else 0.0
        target_rmse = AUTO_TARGET_FRACTION * peak
    voxels = int(d.size)
    cap = _float_cap(voxels, max_floats)
    # level 0 is no net, for a given unit count too (its ladder is that count alone: level 0 once
    # meant its nets, which every "level > 0" below read as none, so a fit with neurons=N and
    # bricks="auto" trained nothing and failed in building its proxy)
    ladder = (0,) + (AUTO_UNITS if neurons == "auto" else (int(neurons or DEFAULT_NEURONS_BRICK),))
    start = ladder.index(AUTO_START_UNITS) if neurons == "auto" else 1
    lowest = 1                                 # the smallest real net
    fl = [0 if h == 0 else _net_floats(h) for h in ladder]
    if prob is None:      # (given: the same volume's problem, built by a call before, a warm start given up)
        # ``edge`` (a coarse trial's), else a warm start keeps its lattice (the previous frame's
        # brick edge, coarse if its trial won), else AUTO_BRICK_EDGE
        if edge is None and warm is not None:
            edge = (warm.meta.get("auto_search") or {}).get("brick_edge")
        prob = _auto_problem(volume, bricks, target_rmse, cap, fl[lowest], True, max_samples, seed,
                             edge=edge)
    cap_total = cap
    cap = max(1, cap - _lattice_floats(prob.grid))     # what the nets may take
    B = len(prob.bricks)
    n_b = np.array([len(b["y_full"]) for b in prob.bricks], dtype=np.float64)
    ys = prob.y_scale
    zero_sse = np.array([float(np.dot(b["y_full"], b["y_full"])) for b in prob.bricks]) * ys * ys
    zero_mx = np.array([float(np.abs(b["y_full"]).max()) for b in prob.bricks]) * ys
    T2 = target_rmse ** 2
    budget_sse = T2 * prob.n_total
    level = np.full(B, start)

    def floats_of(lv):
        return _nets_floats([ladder[v] for v in lv])

    while level.max() > lowest and floats_of(level) > cap:
        level = np.maximum(level - 1, lowest)
    params = [None] * B
    warm_init = [None] * B
    if warm is not None:
        # each brick starts where the warm proxy's net over it stopped: its units and its unit count;
        # a brick the warm proxy gave no net (empty or dropped there) starts with the smallest net
        no_warm = np.zeros(B, dtype=bool)
        for k, u in enumerate(_warm_units(prob, warm, volume.index_to_world)):
            if u is not None:
                warm_init[k] = u[:2]
                level[k] = lowest + int(np.argmin([abs(h - u[2].hidden) for h in ladder[lowest:]]))
            else:
                level[k] = lowest
                no_warm[k] = True
    sse = np.full(B, np.inf)
    mx = np.zeros(B)
    seen = [dict() for _ in range(B)]   # per brick: level -> (sse, max_abs, params), the best met there
    # Bricks that may go without a net: the faintest by mass, together at
    # most AUTO_DROP_MASS of the mass (a dropped brick's density is missing
    # from every ray through it, always the same sign, so tau feels its
    # mass, not its squared error); the faintest of them, together at most
    # AUTO_DROP_FRACTION of the error budget, go at once: exact, no training.
    mass = np.array([float(np.abs(b["y_full"]).sum()) for b in prob.bricks])
    may_drop, drop = _drop_plan(mass, zero_sse, budget_sse)
    level[drop] = 0
    dropped = int(np.count_nonzero(drop))
    if warm is not None:
        level[no_warm & may_drop] = 0      # empty or dropped in the frame before, and still faint
    for k in np.flatnonzero(may_drop):
        seen[k][0] = (float(zero_sse[k]), float(zero_mx[k]), None)
        if level[k] == 0:
            sse[k], mx[k] = zero_sse[k], zero_mx[k]
    if warm is not None:
        while level.max() > lowest and floats_of(level) > cap:
            # over the cap (the smoke grew): the biggest nets give a step first
            top = level.max()
            level = np.where(level == top, top - 1, level)
    trial = level.copy()           # the unit level each brick trains at next
    floor = np.zeros(B, dtype=int)  # the lowest level a brick may still try when shrinking
    forced = np.zeros(B, dtype=bool)  # a planned step down that pays for a step up: kept whatever it costs
    todo = level > 0               # bricks trained in the next round
    rounds = []
    iterations = 0
    history = []
    seconds0 = clock.left()
    rnd = 0
    total_prev = float("inf")
    level_prev = level.copy()
    # The first round always runs to the end: every brick needs a net, if only
    # its initial one (out of time, _train returns the initial hidden layer
    # with its exact output layer).
    stopped = None
    while (rnd == 0 or clock.left() > AUTO_MIN_ROUND_S) and todo.any():
        rnd += 1
        share = clock.left() * (AUTO_FIRST_ROUND if rnd == 1 else AUTO_LATER_ROUND)
        share = max(share, min(clock.left(), AUTO_MIN_ROUND_S))
        idx = np.flatnonzero(todo)
        work = {lv: float(sum(n_b[i] for i in idx if trial[i] == lv)) * ladder[lv] for lv in set(trial[idx])}
        total_work = sum(work.values())
        moved = []
        batches = []
        for lv in sorted(work):
            members = [int(i) for i in idx if trial[i] == lv]
            H = ladder[lv]
            # every group gets at least AUTO_MIN_GROUP_S (a small group's share
            # would be too short for one LM step), within what is left
            secs = max(0.0, min(clock.left(), max(share * work[lv] / total_work, AUTO_MIN_GROUP_S)))
            if secs <= 0.05 and all(params[i] is not None and not forced[i] for i in members):
                continue
            init = None
            # A brick that stays at its level restarts from a fresh draw every
            # other round (AUTO_RESTART): small nets stall in local minima, and
            # the fresh start is kept only where it ends lower.
            restart = AUTO_RESTART and rnd % AUTO_RESTART_EVERY == 1 % AUTO_RESTART_EVERY
            partial = AUTO_RESTART_PARTIAL and restart and (rnd // AUTO_RESTART_EVERY) % 2 == 0 and H > 1
            if any(params[i] is not None or warm_init[i] is not None for i in members):
                init = [(_shrink(params[i], H - 1) if partial else (np.zeros((0, 3)), np.zeros(0)))
                        if restart and params[i] is not None and level[i] == lv else
                        _shrink(params[i], H) if params[i] is not None else
                        (warm_init[i] if warm_init[i] is not None else (np.zeros((0, 3)), np.zeros(0)))
                        for i in members]
            m = _pick_method(method, H)
            # a warm start's first round only measures it: a frame like the one before may already meet the target
            iters = 0 if (rnd == 1 and warm is not None) else AUTO_MAX_ITER[m]
            group = [prob.bricks[i] for i in members]
            n_sh = _shards(torch, dev, group, H, None)
            tasks, join = _train_tasks(torch, prob, group, H, secs, dev, seed + rnd, dt, m, iters, init, n_sh)
            batches.append((lv, members, tasks, join, secs))
        # The round's batches (a group of one unit count each, a large one in shards) run side
        # by side on torch's threads, the longest time share first; each keeps its own share.
        flat = sorted(((t, secs) for _, _, ts, _, secs in batches for t in ts), key=lambda ts: -ts[1])
        clock.stage = f"{clock.prefix}auto round {rnd}: {len(idx)} bricks in {len(batches)} groups"
        res = _parallel(torch, clock, prob, [t for t, _ in flat], _workers(torch, dev)) if flat else []
        by_task = {id(t): r for (t, _), r in zip(flat, res)}
        for lv, members, tasks, join, _ in batches:
            tr, s_new, m_new = join([by_task[id(t)] for t in tasks])
            iterations += tr.iterations
            history += tr.history
            for j, i in enumerate(tr.brick_params()):
                k = members[j]
                moved.append((k, lv, s_new[j], m_new[j], i))
        # accept: upward / same level if the error dropped; downward within the budget
        down = []
        for k, lv, s_k, m_k, p_k in moved:
            if lv not in seen[k] or s_k < seen[k][lv][0]:
                seen[k][lv] = (float(s_k), float(m_k), p_k)
            if forced[k] and lv < level[k]:
                params[k], sse[k], mx[k], level[k] = p_k, s_k, m_k, lv
            elif lv >= level[k]:
                if s_k < sse[k]:      # (inf before a brick's first net; a dropped brick's exact error)
                    params[k], sse[k], mx[k], level[k] = p_k, s_k, m_k, lv
            else:
                down.append((s_k - sse[k], k, lv, s_k, m_k, p_k))
        forced[:] = False
        slack = budget_sse - float(sse.sum())
        for inc, k, lv, s_k, m_k, p_k in sorted(down, key=lambda t: t[0]):
            if inc <= slack:
                slack -= max(inc, 0.0)
                params[k], sse[k], mx[k], level[k] = p_k, s_k, m_k, lv
            else:
                floor[k] = level[k]       # this brick does not try fewer units again
        before = total_prev
        total = total_prev = float(sse.sum())
        floats = floats_of(level)
        units = [ladder[v] for v in level]
        changed = any(lv != level_prev[k] for k, lv in enumerate(level))
        level_prev = level.copy()
        rounds.append(dict(round=rnd, rmse=math.sqrt(total / prob.n_total), floats=int(floats),
                           render_cost=_prob_render_cost(prob, units), trained=int(len(moved)),
                           dropped=int(np.count_nonzero(level == 0)),
                           seconds=round(seconds0 - clock.left(), 3)))
        if not moved or (not changed and total > before * (1.0 - AUTO_MIN_GAIN)):
            stopped = "no progress"
            break                  # nothing trained, or no brick moved and the error stood still
        if (warm is not None and rnd == 1 + WARM_ROUNDS and total > WARM_GIVE_UP ** 2 * budget_sse
                and clock.left() > AUTO_MIN_ROUND_S):
            stopped = "warm start given up"
            break                  # the warm units crawl: a cold search gets there sooner (see fit)
        at_cap = floats >= AUTO_CAP_BOUND * cap
        if (not whole_budget and total > budget_sse and (at_cap or pace_stop)
                and _reachable_rmse(rounds, clock.left()) > target_rmse):
            # at the cap (or in a coarse trial, anywhere), and even the best recent pace would
            # not get there in time
            stopped = "float cap" if at_cap else "out of reach"
            break
        # next round
        trial = level.copy()
        todo = np.zeros(B, dtype=bool)
        if total > budget_sse and warm is not None and rnd == 1:
            # The warm units measured on the new frame: its error says little about the floats it
            # needs (a training round halves it), so they train as they are before any step is planned.
            todo = level > 0
        elif total > budget_sse:
            _plan_steps(level, trial, todo, forced, sse, n_b, seen, fl, ladder, lowest, cap - floats,
                        total - budget_sse, T2)
            for k in np.flatnonzero(trial != level):
                rec = seen[k].get(int(trial[k]))
                if trial[k] < level[k] and rec is not None:
                    # back to a level this brick has been at (or a drop): known exactly, no training
                    params[k] = rec[2]
                    sse[k], mx[k], level[k] = rec[0], rec[1], trial[k]
                    todo[k] = forced[k] = False
            # the rest keep training where they are.  (Tried: leaving out bricks that two
            # same-level rounds in a row, continued and fresh, improved by under 1 % or 0.2 %:
            # in the tail 90 % of a round's gain comes from 5-15 % of its bricks, so later rounds
            # trained 5-50x fewer, but s157 frame 30 then stalled at 3.03 or 3.01 % where every
            # brick training reaches 3.00 %: the many small gains are the tail's progress.)
            todo |= (sse / n_b > 0.25 * T2) & (level > 0)
        else:
            per = sse / n_b
            for k in np.flatnonzero((per < AUTO_SMOOTH * T2) & (level > np.maximum(floor, lowest))):
                trial[k] = level[k] - 1
                todo[k] = True
            if not todo.any():
                break
    total = float(sse.sum())
    rmse = math.sqrt(total / prob.n_total)
    units = [ladder[v] for v in level]
    met = bool(rmse <= target_rmse)
    info = dict(method=_pick_method(method, max(units)), neurons=int(max(units)), iterations=int(iterations),
                mse=total / prob.n_total, rmse=rmse, max_abs=float(mx.max()), rmse_rel=rmse / prob.y_scale,
                target_met=met, history=sorted(history))
    if met:
        stopped = "target met"
    elif stopped is None:
        stopped = "budget" if clock.left() <= AUTO_MIN_ROUND_S else "no progress"
    search = dict(target_rmse=float(target_rmse), reached_rmse=rmse, target_met=met, max_floats=int(cap_total),
                  stopped=stopped, brick_edge=getattr(prob, "brick_edge", None),
                  kernel_cost=kernel_cost(prob.grid, prob.edges, _unit_cells(prob, units)),
                  rounds=rounds, units_ladder=list(ladder), dropped_at_start=int(dropped),
                  rule="per-brick units: up where the error misses (paid for at the float cap by steps down "
                       "where they cost least), down where smooth, none where the density is worth less "
                       "than a net; least render cost meeting the target within the float cap")
    return prob, params, info, search


def shortfall(meta):
    """Why a fit missed its target and what to do, as (cause, remedy) clauses for one sentence
    (the CLI names its flags, Blender its settings); None when the target was met or not given.
    ``meta``: a fitted proxy's meta."""
    if meta.get("target_met") is not False:
        return None
    search = meta.get("auto_search") or {}
    stopped = search.get("stopped")
    secs, budget = (_seconds_text(meta.get(k)) for k in ("seconds", "seconds_budget"))
    cap, floats = search.get("max_floats"), meta.get("floats")
    at_cap = isinstance(cap, (int, float)) and isinstance(floats, (int, float)) and floats >= AUTO_CAP_BOUND * cap
    if stopped == "float cap":
        return (f"the model is at its float cap ({int(cap)} floats) and its error was no longer falling fast "
                f"enough to reach the target, so it stopped after {secs} s of the {budget} s budget",
                "allow more floats or a larger target error")
    if stopped == "no progress":
        return ("the error stopped falling before the budget ran out",
                "allow more floats or a larger target error" if at_cap else "give a larger target error")
    cause = f"the {budget} s budget ran out"
    if at_cap:
        return cause + f" with the model at its float cap ({int(cap)} floats)", \
            "give the fit more time, more floats or a larger target error"
    return cause, "give the fit more time or a larger target error"


def _seconds_text(x):
    x = float(x or 0.0)
    return f"{x:.0f}" if x >= 10 else f"{x:.1f}"


def shortfall_text(meta):
    """:func:`shortfall` as one clause "cause; remedy", or None."""
    why = shortfall(meta)
    return None if why is None else f"{why[0]}; {why[1]}"


def _reachable_rmse(rounds, seconds_left):
    """The RMSE the auto search could still reach in ``seconds_left`` at its best pace of the last two
    rounds (error per second, held constant: an optimistic bound, since the gains of later rounds shrink,
    and two rounds cover the restart rounds, whose gains come every other round).  Before its third round
    it cannot tell: 0."""
    if len(rounds) < 3:
        return 0.0
    pace = max((a["rmse"] - b["rmse"]) / max(b["seconds"] - a["seconds"], 1e-9)
               for a, b in zip(rounds[-3:-1], rounds[-2:]))
    return rounds[-1]["rmse"] - max(pace, 0.0) * max(seconds_left, 0.0)


def _plan_steps(level, trial, todo, forced, sse, n_b, seen, fl, ladder, lowest, room, excess, T2):
    """The next round's steps while the target is missed (see _auto_fit): up
    steps best gain per float first, free within ``room`` floats, else paid
    for by the cheapest steps down.  Writes trial / todo / forced in place."""
    per = sse / n_b
    ups = []
    for k in np.flatnonzero((per > T2) & (level + 1 < len(ladder))):
        nxt = int(level[k]) + 1
        rec = seen[k].get(nxt)
        gain = sse[k] - rec[0] if rec is not None else 0.5 * sse[k]
        if gain > 0:
            ups.append((gain / (fl[nxt] - fl[level[k]]), int(k), gain))
    ups.sort(key=lambda t: -t[0])
    downs = []
    for k in np.flatnonzero(level > 0):
        low = int(level[k]) - 1
        if low < lowest and (low != 0 or 0 not in seen[k]):
            continue                   # no smaller net; and no drop unless its mass may go (see _auto_fit)
        rec = seen[k].get(low)
        loss = max(rec[0] - sse[k], 0.0) if rec is not None else sse[k]
        downs.append((loss / (fl[level[k]] - fl[low]), int(k), loss, fl[level[k]] - fl[low]))
    downs.sort(key=lambda t: t[0])
    taken = set()
    gained = 0.0
    di = 0
    for _, k, gain in ups:
        if gained >= excess:
            break
        if k in taken:
            continue                   # already paying for another brick's step up
        need = fl[level[k] + 1] - fl[level[k]]
        picks, loss_acc, freed = [], 0.0, 0
        j = di
        while room + freed < need and j < len(downs):
            _, kd, loss, f = downs[j]
            j += 1
            if kd == k or kd in taken:
                continue
            picks.append(kd)
            loss_acc += loss
            freed += f
        if room + freed < need or loss_acc >= AUTO_TRADE * gain:
            break                  # the cheapest remaining steps down cost more than this step up gains
        di = j
        room += freed - need
        gained += gain - loss_acc
        taken.add(k)
        trial[k] = level[k] + 1
        todo[k] = True
        for kd in picks:
            taken.add(kd)
            trial[kd] = level[kd] - 1
            todo[kd] = trial[kd] > 0
            forced[kd] = True


def _shrink(p, H):
    """Warm start for H units from a brick's (W1, b1, w2, b2): its units by
    decreasing |w2| (the largest contributions survive a step down)."""
    W1, b1, w2, _ = p
    order = np.argsort(-np.abs(w2))[:H]
    return W1[order], b1[order]
