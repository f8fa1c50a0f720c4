"""Tests of qnet_addon.fitting.train: fitting sigmoid-MLP proxies with PyTorch.

Tiny grids, short fits, fixed seeds; iteration caps (max_iter) wherever a
result must not depend on the machine's speed.
"""
import math
import sys
import threading
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from qnet_addon import QNetError, Volume  # noqa: E402
from qnet_addon.fitting import train  # noqa: E402
from qnet_addon.fitting.train import FitCancelled, fit  # noqa: E402


def _grid(n=16):
    return np.stack(np.meshgrid(*[np.arange(n, dtype=np.float64)] * 3, indexing="ij"), axis=-1)


def _blob(n=16, centre=(7.5, 7.0, 8.0), sigma=3.0, amp=0.8, cut=1e-3):
    x = _grid(n)
    r2 = ((x - np.array(centre)) ** 2).sum(-1)
    d = amp * np.exp(-r2 / (2 * sigma ** 2))
    d[d < cut * amp] = 0.0
    return d.astype(np.float32)


def _volume(d, scale=0.1):
    m = np.diag([scale, scale * 1.5, scale, 1.0])
    m[:3, 3] = [1.0, -2.0, 0.5]
    return Volume(d, m)


def _tight_voxels(vol):
    """Index coords of every voxel centre of the tight bounds, and their values."""
    d = vol.density
    nz = np.argwhere(d != 0)
    lo, hi = nz.min(0), nz.max(0) + 1
    idx = np.indices(tuple(hi - lo)).reshape(3, -1).T + lo
    return idx.astype(np.float64), d[tuple(idx.T)].astype(np.float64)


def _rmse(proxy, vol):
    idx, y = _tight_voxels(vol)
    return float(np.sqrt(np.mean((proxy.density_index(idx) - y) ** 2)))


# --------------------------------------------------------------- accuracy
def test_smooth_blob_fits_to_low_rmse_and_meta_is_recorded():
    vol = _volume(_blob())
    peak = float(vol.density.max())
    p = fit(vol, neurons=32, seconds=20, max_iter=60, seed=1, method="vp-lm")
    rmse = _rmse(p, vol)
    # measured 0.0077 (1.0 % of the 0.79 peak; 0.068 with the exact output
    # layer on the initial hidden layer); 0.013 leaves a margin of ~1.7
    assert rmse < 0.013
    t = p.meta["training"]
    assert t["rmse"] == pytest.approx(rmse, rel=1e-5)
    assert t["mse"] == pytest.approx(rmse ** 2, rel=1e-5)
    assert t["rmse_rel"] == pytest.approx(rmse / peak, rel=1e-5)
    assert t["max_abs"] >= rmse
    for key in ("neurons", "bricks", "method", "seconds", "iterations", "dtype", "device", "seed"):
        assert key in p.meta
    assert p.meta["neurons"] == 32 and p.meta["seed"] == 1 and p.meta["device"] == "cpu"
    assert len(p.nets) == 1 and p.nets[0].hidden == 32
    # world and index evaluation agree (the proxy carries the volume's matrix)
    idx, _ = _tight_voxels(vol)
    world = idx @ vol.index_to_world[:3, :3].T + vol.index_to_world[:3, 3]
    np.testing.assert_allclose(p.density(world), p.density_index(idx), atol=1e-9)


def test_single_net_box_is_tight_bounds_plus_half_voxel():
    d = np.zeros((16, 16, 16), np.float32)
    d[3:9, 5:12, 2:6] = 0.5
    p = fit(_volume(d), neurons=6, seconds=10, max_iter=3)
    net = p.nets[0]
    np.testing.assert_array_equal(net.lo, [2.5, 4.5, 1.5])
    np.testing.assert_array_equal(net.hi, [8.5, 11.5, 5.5])
    assert p.density_index(np.array([[1.0, 6.0, 3.0], [9.0, 6.0, 3.0], [5.0, 6.0, 6.0]])).tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("method", train.METHODS)
def test_every_method_lowers_the_error(method):
    vol = _volume(_blob(12, centre=(5.5, 6.0, 5.0), sigma=2.5))
    p0 = fit(vol, neurons=8, seconds=10, max_iter=0, method=method, seed=3)
    p1 = fit(vol, neurons=8, seconds=10, max_iter=30, method=method, seed=3)
    assert p1.meta["method"] == method and p1.meta["iterations"] >= 30
    # first-order steps (Adam, plain L-BFGS) are slow here; the LM and VP ones are not
    gain = 0.99 if method in ("adam", "lbfgs") else 0.7
    assert p1.meta["training"]["rmse"] < gain * p0.meta["training"]["rmse"]


# ------------------------------------------------------ variable projection
def test_variable_projection_output_layer_is_exact_least_squares():
    vol = _volume(_blob(12, centre=(5.0, 6.0, 5.5), sigma=2.0))
    prob = train._Problem(vol, None, 1 << 20, np.random.default_rng(0))
    clock = train._Clock(60, None, None)
    tr = train._Trainer(torch, prob, 10, torch.float64, torch.device("cpu"), 0, clock)
    tr.ridge = 0.0
    w2, b2, loss = tr.project(tr.W1, tr.b1)
    S = tr.feats(tr.W1, tr.b1)[0].numpy()
    Phi = np.hstack([S, np.ones((S.shape[0], 1))])
    sw = np.sqrt(tr.Wt[0].numpy())
    c, *_ = np.linalg.lstsq(Phi * sw[:, None], tr.Y[0].numpy() * sw, rcond=None)
    pred_vp = Phi @ np.append(w2[0].numpy(), b2[0].item())
    np.testing.assert_allclose(pred_vp, Phi @ c, atol=1e-7)
    sse = float(np.sum((Phi @ c - tr.Y[0].numpy()) ** 2 * sw ** 2))
    assert loss[0].item() == pytest.approx(sse, rel=1e-6)


def test_fitted_proxy_output_layer_is_least_squares_for_its_hidden_layer():
    vol = _volume(_blob(12, centre=(5.0, 6.0, 5.5), sigma=2.0))
    p = fit(vol, neurons=10, seconds=20, max_iter=10, method="vp-lm", dtype="float64")
    net = p.nets[0]
    idx, y = _tight_voxels(vol)
    u = net.to_unit(idx)
    S = 1.0 / (1.0 + np.exp(-(u @ net.W1.T + net.b1)))
    Phi = np.hstack([S, np.ones((len(y), 1))])
    c, *_ = np.linalg.lstsq(Phi, y / net.y_scale, rcond=None)
    best = np.sqrt(np.mean((Phi @ c * net.y_scale - y) ** 2))
    got = _rmse(p, vol)
    assert got >= best * (1 - 1e-9)
    assert got <= best * (1 + 1e-4) + 1e-9     # only the tiny ridge separates them



def test_kaufman_gauss_newton_matrix_is_j_transpose_p_j(monkeypatch):
    """J^T J - M^T G^-1 M, formed chunk by chunk, is J^T P J with P = I - Phi G^-1 Phi^T the
    explicit projector off the weighted features' span (G with the output layer's ridge); the
    gradient is J^T r either way."""
    vol = _volume(_blob(12, centre=(5.0, 6.0, 5.5), sigma=2.0))
    prob = train._Problem(vol, None, 1 << 20, np.random.default_rng(0))
    tr = train._Trainer(torch, prob, 6, torch.float64, torch.device("cpu"), 0, train._Clock(60, None, None))
    tr.w2, tr.b2, _ = tr.project(tr.W1, tr.b1)
    monkeypatch.setattr(train, "BLOCK_MIN_ROWS", 1)
    monkeypatch.setattr(train, "BLOCK_ELEMS", 300 * 4 * 6)       # chunks of 300 samples
    assert tr._blocks(4 * 6)[1] == 300 < tr.U.shape[1]
    JtJ_k, g_k = tr._normal_equations(False, True)      # several chunks
    JtJ_p, g_p = tr._normal_equations(False, False)
    S = tr.feats(tr.W1, tr.b1)
    J = tr._jac(S, tr.U, tr.sw, tr.w2, False)[0].numpy()
    sw = tr.sw[0].numpy()
    Phi = np.hstack([S[0].numpy(), np.ones((S.shape[1], 1))]) * sw[:, None]
    G = Phi.T @ Phi
    G += tr.ridge * np.mean(np.diag(G)) * np.eye(len(G))
    PJ = J - Phi @ np.linalg.solve(G, Phi.T @ J)
    scale = np.abs(J.T @ J).max()
    np.testing.assert_allclose(JtJ_k[0].numpy(), J.T @ PJ, atol=1e-9 * scale)
    np.testing.assert_allclose(JtJ_p[0].numpy(), J.T @ J, atol=1e-9 * scale)
    np.testing.assert_allclose(g_k.numpy(), g_p.numpy())
    # the projection removes the directions the output layer absorbs: a unit's steepness
    # against its weight; what is left is positive semi-definite and no larger than J^T J
    ev = np.linalg.eigvalsh(JtJ_k[0].numpy())
    assert ev.min() > -1e-9 * scale
    assert np.trace(JtJ_k[0].numpy()) < np.trace(JtJ_p[0].numpy())


def test_tiles_leave_each_bricks_sums_as_they_are(monkeypatch):
    """The trainer's products run tile by tile (runs of bricks x sample chunks, _blocks): a
    brick's projection and Gauss-Newton system are the same, to rounding, whether it trains
    in a batch of one or of many, in chunks of its samples or in tiles of several bricks."""
    rng = np.random.default_rng(5)
    d = sum(_blob(20, centre=tuple(c), sigma=1.5, amp=0.6, cut=1e-2) for c in rng.uniform(3, 17, (12, 3)))
    prob = train._Problem(_volume(d), 4, 1 << 20, np.random.default_rng(0), corners=True)
    clock = train._Clock(60, None, None)
    batch = train._Trainer(torch, prob, 6, torch.float32, torch.device("cpu"), 0, clock)
    N, P = batch.U.shape[1], 4 * 6
    assert batch.B > 8

    def systems(tr, k=slice(None)):
        if k != slice(None):       # a lone brick, with the batch's initial units (they are drawn per batch)
            tr.W1, tr.b1 = batch.W1[k].clone(), batch.b1[k].clone()
        w2, b2, loss, st = tr.project(tr.W1, tr.b1, state=True)
        tr.w2, tr.b2 = w2, b2
        return (w2, loss) + tr._normal_equations(False, True, st)

    monkeypatch.setattr(train, "BLOCK_MIN_ROWS", 1)
    results = []
    for elems, per, chunk in ((50 * P, 1, 50), (3 * N * P, 3, 3 * N)):     # chunks of samples; 3 bricks a tile
        monkeypatch.setattr(train, "BLOCK_ELEMS", elems)
        blocks, c = batch._blocks(P)
        assert c == chunk and blocks[0] == slice(0, per) and len(blocks) == -(-batch.B // per)
        whole = systems(batch)
        results.append(whole)
        for k in (0, 5, batch.B - 1):
            lone = train._Trainer(torch, prob, 6, torch.float32, torch.device("cpu"), 0, clock,
                                  bricks=[prob.bricks[k]])
            for a, b in zip(systems(lone, slice(k, k + 1)), whole):
                _close_per_brick(a, b[k:k + 1])
    for a, b in zip(*results):
        _close_per_brick(a, b)
    # on a GPU the tiles are few and large (each is a few kernel launches)
    batch.dev = torch.device("cuda")          # (only read by _blocks here: nothing is allocated)
    tiles, chunk = batch._blocks(P)
    assert len(tiles) == 1 and tiles[0].start == 0 and tiles[0].stop >= batch.B and chunk == train.BLOCK_ELEMS_GPU // P


def _close_per_brick(a, b, rel=1e-3):
    # per brick, to 1e-3 of its largest entry (the gradient J^T r near a fit cancels: float32 residuals)
    a, b = a.reshape(len(a), -1), b.reshape(len(b), -1)
    assert bool(((a - b).abs().amax(dim=1) <= rel * b.abs().amax(dim=1)).all())


@pytest.mark.parametrize("tile_elems", [None, 189 * 24])
def test_lm_steps_start_from_their_hidden_layers_own_projection(monkeypatch, tile_elems):
    """vp-lm's Gauss-Newton system takes the features, fit and Gram factor its last accepted
    projection left (reuse_projection): at every step they are those of the current hidden
    layer, on steps that moved some bricks and rejected others too (the per-brick merge), and
    the system equals the one computed afresh.  Also when a step runs in many tiles of a few
    bricks each, updated in place one after the other (``tile_elems``)."""
    if tile_elems is not None:
        monkeypatch.setattr(train, "BLOCK_ELEMS", tile_elems)
    rng = np.random.default_rng(4)
    d = sum(_blob(20, centre=tuple(c), sigma=1.5, amp=0.6, cut=1e-2) for c in rng.uniform(3, 17, (12, 3)))
    prob = train._Problem(_volume(d), 4, 1 << 20, np.random.default_rng(0), corners=True)
    seen = dict(steps=0, partial=0, prev=None)

    class Checked(train._Trainer):
        def _normal_equations(self, full, kaufman, state=None, bs=slice(None)):
            assert state is not None and kaufman
            S = self.feats(self.W1, self.b1)
            assert torch.allclose(state["S"], S, rtol=1e-6, atol=1e-7)     # (tiles of one brick: another gemm path)
            f = self.predict(S, self.w2, self.b2)
            assert torch.allclose(state["f"], f, rtol=1e-6, atol=1e-6)
            _, _, _, fresh = self.project(self.W1, self.b1, state=True)
            assert torch.allclose(state["L"], fresh["L"], rtol=1e-9, atol=1e-12)
            assert torch.equal(state["ok"], fresh["ok"])
            reused = super()._normal_equations(full, kaufman, state, bs)
            again = super()._normal_equations(full, kaufman, None, bs)
            scale = float(again[0].abs().max())
            assert torch.allclose(reused[0], again[0], rtol=0, atol=1e-3 * scale)
            # the gradients J^T r, from float32 fits and features of the same layer (tiles of one brick
            # take another gemm path): |dg_i| <= |J_i| |dr| with |dr| a few float32 roundings x
            # sqrt(sum w), far below what a stale state would give
            J_norm = torch.diagonal(super()._normal_equations(full, False, state, bs)[0], dim1=1, dim2=2).sqrt()
            dr = 1e-5 * (self.sw[bs].double() ** 2).sum(dim=1).sqrt()
            assert bool(((reused[1] - again[1]).abs() <= J_norm * dr[:, None] + 1e-30).all())
            if seen["prev"] is not None:
                moved = (self.W1 != seen["prev"]).flatten(1).any(dim=1)
                seen["partial"] += bool(moved.any() and not moved.all())
            seen["prev"], seen["steps"] = self.W1.clone(), seen["steps"] + 1
            return reused

    tr = Checked(torch, prob, 6, torch.float32, torch.device("cpu"), 0, train._Clock(60, None, None))
    assert tr.B > 8 and tr.reuse_projection
    tiles = len(tr._blocks(4 * 6, elems=train.STEP_TILE * train.BLOCK_ELEMS)[0])
    assert (tiles == 1) == (tile_elems is None) and tiles < tr.B
    loss0 = float(tr.project(tr.W1, tr.b1)[2].sum())
    tr.run("vp-lm", None, max_iter=20)
    assert tr.iterations == 20 and seen["steps"] == 20 * tiles and seen["partial"] >= 1
    assert float(tr.project(tr.W1, tr.b1)[2].sum()) < 0.5 * loss0


def test_kaufman_steps_reach_a_lower_error_in_the_same_iterations(monkeypatch):
    vol = _volume(_blob(12, centre=(5.0, 6.0, 5.5), sigma=2.0))
    out = {}
    for kaufman in (False, True):
        monkeypatch.setattr(train._Trainer, "kaufman", kaufman)
        p = fit(vol, neurons=6, seconds=30, max_iter=15, method="vp-lm", dtype="float64", seed=2)
        assert p.meta["iterations"] >= 15
        out[kaufman] = p.meta["training"]["rmse"]
    assert out[True] < out[False]


# ------------------------------------------------------------------ bricks
def _two_blobs():
    d = _blob(16, centre=(3.0, 3.0, 3.0), sigma=1.2, cut=0.02) + _blob(16, centre=(12.0, 12.0, 12.0), sigma=1.2, cut=0.02)
    return d


def test_bricked_mode_skips_empty_bricks_and_partitions_the_bounds():
    d = _two_blobs()
    vol = _volume(d)
    p = fit(vol, neurons=6, bricks=(2, 2, 2), seconds=20, max_iter=15)
    nz = np.argwhere(d != 0)
    lo, hi = nz.min(0) - 0.5, nz.max(0) + 0.5
    # exactly the bricks holding smoke have nets: the two opposite corners
    assert len(p.nets) == 2
    assert p.meta["bricks"] == [2, 2, 2] and p.meta["bricks_empty"] == 6
    assert p.brick_grid == (2, 2, 2) and len(p.nets) == 2
    boxes = [(n.lo, n.hi) for n in p.nets]
    for blo, bhi in boxes:
        assert np.all(blo >= lo) and np.all(bhi <= hi)
        # faces on voxel boundaries (half-integers in index coordinates)
        assert np.all(np.abs(np.concatenate([blo, bhi]) % 1.0 - 0.5) < 1e-12)
    (alo, ahi), (blo, bhi) = boxes
    overlap = np.clip(np.minimum(ahi, bhi) - np.maximum(alo, blo), 0, None)
    assert np.prod(overlap) == 0.0
    # every smoky voxel lies in exactly one box; the stored boxes and the empty
    # ones tile the bounds: every brick face is one of the grid planes
    inside = np.array([[np.all((v >= b[0]) & (v <= b[1])) for b in boxes] for v in nz])
    assert np.all(inside.sum(1) == 1)
    # 0 outside the bounds and inside the empty bricks
    outside = np.array([[lo[0] - 1, 8.0, 8.0], [8.0, hi[1] + 0.7, 8.0], [3.0, 12.0, 3.0], [12.0, 3.0, 12.0]])
    assert np.all(p.density_index(outside) == 0.0)
    assert _rmse(p, vol) < 0.1 * d.max()
    assert p.n_floats() < d.size


def test_full_error_per_brick_is_the_proxys_own_error_on_bricks_of_unequal_size():
    # the trainer's full-grid error goes in padded batches of bricks (and of voxels, when
    # the chunk is small): each brick's sse and max must be those of its own voxels only
    import torch
    d = _two_blobs() + _blob(16, centre=(8.0, 4.0, 11.0), sigma=2.0, cut=0.02)
    vol = _volume(d)
    prob = train._Problem(vol, (3, 2, 3), None, np.random.default_rng(0))
    sizes = {len(b["y_full"]) for b in prob.bricks}
    assert len(sizes) > 1                       # the padding is exercised
    clock = train._Clock(60.0, None, None)
    tr = train._Trainer(torch, prob, 5, torch.float64, torch.device("cpu"), 0, clock)
    for chunk in (1 << 22, 37):                 # whole bricks per chunk, and a few voxels per chunk
        sse, mx = tr.full_error(per_brick=True, chunk_elems=chunk)
        W1, b1, w2, b2 = (a.numpy() for a in (tr.W1, tr.b1, tr.w2, tr.b2))
        for i, b in enumerate(prob.bricks):
            f = 1.0 / (1.0 + np.exp(-(b["u_full"] @ W1[i].T + b1[i]))) @ w2[i] + b2[i]
            err = (f - b["y_full"]) * prob.y_scale
            assert sse[i] == pytest.approx(float(err @ err), rel=1e-12, abs=1e-300)
            assert mx[i] == pytest.approx(float(np.abs(err).max()), rel=1e-12)
        total, peak = tr.full_error(chunk_elems=chunk)
        assert total == pytest.approx(float(sse.sum()), rel=1e-12) and peak == mx.max()


def _three_blobs():
    return _two_blobs() + _blob(16, centre=(8.0, 4.0, 11.0), sigma=2.0, cut=0.02)


def _fit_threads():
    return [t for t in threading.enumerate() if t.name.startswith("qnet-fit-")]


@pytest.fixture
def two_threads():
    import torch
    saved = torch.get_num_threads()
    torch.set_num_threads(2)
    yield torch
    torch.set_num_threads(saved)


def test_a_batch_in_shards_gives_every_brick_its_own_nets_in_order(two_threads):
    # a batch of bricks split across threads: the joined result is one net per brick, in
    # the batch's order, each with the error of its own voxels; torch's threads come back
    torch = two_threads
    vol = _volume(_three_blobs())
    prob = train._Problem(vol, (3, 2, 3), None, np.random.default_rng(0))
    events = []
    clock = train._Clock(60.0, events.append, None)
    tasks, join = train._train_tasks(torch, prob, prob.bricks, 4, 30.0, torch.device("cpu"), 0, torch.float64,
                                     "vp-lm", 5, None, 3)
    tr, sse, mx = join(train._parallel(torch, clock, prob, tasks, 3))
    assert isinstance(tr, train._Sharded) and len(tr.trainers) == 3
    assert sum(t.B for t in tr.trainers) == len(prob.bricks) == len(sse) == len(mx)
    assert torch.get_num_threads() == 2 and not _fit_threads()
    assert 1 <= tr.iterations <= 5
    for (W1, b1, w2, b2), b, s_k, m_k in zip(tr.brick_params(), prob.bricks, sse, mx):
        f = 1.0 / (1.0 + np.exp(-(b["u_full"] @ W1.T + b1))) @ w2 + b2
        err = (f - b["y_full"]) * prob.y_scale
        assert s_k == pytest.approx(float(err @ err), rel=1e-9, abs=1e-300)
        assert m_k == pytest.approx(float(np.abs(err).max()), rel=1e-9)
    # the joined history is the whole batch's error (each shard's latest, summed)
    assert tr.history and tr.history[-1][1] ** 2 == pytest.approx(sum(t.history[-1][1] ** 2 for t in tr.trainers))
    assert events and all(e["stage"] for e in events)          # progress came from this thread


def test_shards_run_side_by_side_and_only_for_large_cpu_batches(monkeypatch, two_threads):
    torch = two_threads
    vol = _volume(_three_blobs())
    prob = train._Problem(vol, (3, 2, 3), None, np.random.default_rng(0))
    cpu = torch.device("cpu")
    work = sum(len(b["y"]) for b in prob.bricks) * 4
    monkeypatch.setattr(train, "SHARD_MIN_WORK", work // 2)
    assert train._shards(torch, cpu, prob.bricks, 4, None) == 2
    assert train._shards(torch, cpu, prob.bricks, 4, 0.01) == 1          # a target: one trainer sees it
    assert train._shards(torch, torch.device("meta"), prob.bricks, 4, None) == 1
    monkeypatch.setattr(train, "SHARD_MIN_WORK", work)
    assert train._shards(torch, cpu, prob.bricks, 4, None) == 1
    # side by side: both shards wait for each other before training (sequential shards would
    # break the barrier at its timeout)
    barrier = threading.Barrier(2, timeout=60)
    run = train._Trainer.run

    def meet(self, *a, **k):
        barrier.wait()
        return run(self, *a, **k)

    monkeypatch.setattr(train._Trainer, "run", meet)
    tasks, join = train._train_tasks(torch, prob, prob.bricks, 4, 30.0, cpu, 0, torch.float64, "vp-lm", 2, None, 2)
    tr, sse, _ = join(train._parallel(torch, train._Clock(60.0, None, None), prob, tasks, 2))
    assert len(tr.trainers) == 2 and np.all(np.isfinite(sse))


def test_an_auto_fit_with_two_threads_meets_its_target_in_parallel_rounds(two_threads):
    torch = two_threads
    vol = _volume(_detail_and_smooth())
    peak = float(vol.density.max())
    p = fit(vol, neurons="auto", bricks="auto", seconds=60, target_rmse=0.01 * peak, seed=0)
    assert p.meta["target_met"] is True and _rmse(p, vol) <= 0.01 * peak
    assert p.meta["torch_threads"] == 2 and torch.get_num_threads() == 2 and not _fit_threads()


@pytest.mark.parametrize("fault", ["cancel", "error"])
def test_a_cancel_or_a_shards_error_stops_every_shard(monkeypatch, two_threads, fault):
    # in a thread of a sharded batch: the caller's cancel, or one shard's own error;
    # either way every shard stops, the fit raises that one, and no thread is left
    torch = two_threads
    vol = _volume(_three_blobs())
    monkeypatch.setattr(train, "SHARD_MIN_WORK", 1)
    ev = threading.Event()
    run = train._Trainer.run

    def faulty(self, *a, **k):
        if threading.current_thread().name == "qnet-fit-1":
            if fault == "error":
                raise RuntimeError("shard 1 broke")
            ev.set()                                # the caller's cancel, seen by the calling thread
        return run(self, *a, **k)

    monkeypatch.setattr(train._Trainer, "run", faulty)
    want = FitCancelled if fault == "cancel" else RuntimeError
    with pytest.raises(want):
        fit(vol, neurons="auto", bricks="auto", seconds=300, target_rmse=1e-9, cancel=ev, whole_budget=True)
    assert torch.get_num_threads() == 2 and not _fit_threads()


def test_initial_units_are_drawn_per_brick_from_its_own_voxels_and_gradients():
    # all bricks' initial units in one draw: each unit's plane passes near a voxel of its
    # own brick, and the edge units' voxels follow that brick's |gradient| weights
    rng = np.random.default_rng(5)
    probs = [np.array([0.7, 0.2, 0.1]), np.array([1.0]), np.array([0.25, 0.25, 0.5, 0.0])]
    p, off, n = train._ragged(probs)
    rows = np.array([0, 1, 2])
    idx = train._weighted_index(rng.random((3, 200_000)), p, off, n, rows)
    for r, pr in enumerate(probs):
        assert np.all((idx[r] >= off[r]) & (idx[r] < off[r] + n[r]))
        freq = np.bincount(idx[r] - off[r], minlength=n[r]) / idx.shape[1]
        assert np.allclose(freq, pr, atol=0.005)
    assert not np.any(idx[2] == off[2] + 3)                 # a zero weight is never drawn
    vol = _volume(_two_blobs() + _blob(16, centre=(8.0, 4.0, 11.0), sigma=2.0, cut=0.02))
    prob = train._Problem(vol, (3, 2, 3), None, np.random.default_rng(0))
    tr = train._Trainer.__new__(train._Trainer)
    tr.edge_fraction, tr.edge_steep = 0.5, (0.1, 1.0)
    W1, b1 = tr._initial_units(prob.bricks, 12, np.random.default_rng(1))
    assert W1.shape == (len(prob.bricks), 12, 3) and np.all(np.isfinite(W1)) and np.all(np.isfinite(b1))
    for b, w, c in zip(prob.bricks, W1, b1):
        # each plane w.u + c = 0 passes within a voxel of one of this brick's occupied or edge voxels
        pts = np.concatenate([b["occ_u"], b["grad_u"]])
        dist = np.abs(pts @ w.T + c) / np.linalg.norm(w, axis=1)
        assert np.all(dist.min(axis=0) <= 2.0 / b["extent"].min() + 1e-12)


def test_brick_partition_covers_the_tight_bounds_exactly():
    d = np.zeros((16, 16, 16), np.float32)
    d[1:15, 2:13, 3:9] = 1.0
    prob = train._Problem(_volume(d), (3, 2, 4), 1 << 20, np.random.default_rng(0))
    assert prob.empty == 0 and len(prob.bricks) == 24
    vol_sum = sum(np.prod(b["hi"] - b["lo"]) for b in prob.bricks)
    assert vol_sum == 14 * 11 * 6
    cover = np.zeros(d.shape, int)
    for b in prob.bricks:
        sl = tuple(slice(int(a + 0.5), int(c + 0.5)) for a, c in zip(b["lo"], b["hi"]))
        cover[sl] += 1
    assert np.array_equal(cover, (d != 0).astype(int))


# ------------------------------------------------------------ normalisation
def test_proxy_is_in_original_units_scaling_by_7():
    d = _blob(12, centre=(5.0, 6.0, 5.5), sigma=2.0)
    idx, y = _tight_voxels(_volume(d))
    p1 = fit(_volume(d), neurons=24, seconds=20, max_iter=30, seed=2)
    p7 = fit(_volume(7 * d), neurons=24, seconds=20, max_iter=30, seed=2)
    a, b = p1.density_index(idx), p7.density_index(idx)
    r1 = np.sqrt(np.mean((a - y) ** 2))
    r7 = np.sqrt(np.mean((b - 7 * y) ** 2))
    # each proxy matches ITS grid in that grid's units (not a [-1, 1] rescaling)
    assert r1 < 0.04 * d.max() and r7 < 0.04 * 7 * d.max()
    assert 0.5 < r7 / (7 * r1) < 2.0
    assert p7.nets[0].y_scale == pytest.approx(7 * p1.nets[0].y_scale)
    assert p7.meta["training"]["rmse"] == pytest.approx(r7, rel=1e-6)
    assert abs(b.mean() - 7 * y.mean()) < 0.01 * 7 * d.max()
    assert abs(a.mean() - y.mean()) < 0.01 * d.max()


def test_scaling_by_a_power_of_two_scales_the_proxy_exactly():
    # x8 is exact in floating point, so the normalised problem is bit-identical:
    # the same nets come out and only y_scale carries the factor
    d = _blob(12, centre=(5.0, 6.0, 5.5), sigma=2.0)
    p1 = fit(_volume(d), neurons=10, seconds=20, max_iter=10, seed=2)
    p8 = fit(_volume(8 * d), neurons=10, seconds=20, max_iter=10, seed=2)
    n1, n8 = p1.nets[0], p8.nets[0]
    assert np.array_equal(n1.W1, n8.W1) and np.array_equal(n1.w2, n8.w2) and n1.b2 == n8.b2
    assert n8.y_scale == 8 * n1.y_scale and n8.y_shift == n1.y_shift == 0.0
    idx, _ = _tight_voxels(_volume(d))
    np.testing.assert_allclose(p8.density_index(idx), 8 * p1.density_index(idx), rtol=1e-12, atol=1e-15)


# ------------------------------------------------------ progress and cancel
def test_progress_reports_documented_keys():
    events = []
    fit(_volume(_blob(12, centre=(5.0, 6.0, 5.5))), neurons=6, seconds=20, max_iter=8, progress=events.append)
    assert len(events) >= 3
    keys = {"iteration", "loss", "rmse", "elapsed", "eta", "stage"}
    assert all(set(e) == keys for e in events)
    assert [e["elapsed"] for e in events] == sorted(e["elapsed"] for e in events)
    assert {"training", "done"} <= {e["stage"] for e in events}
    assert max(e["iteration"] for e in events) >= 1


@pytest.mark.parametrize("kind", ["event", "callable"])
def test_cancel_stops_and_raises(kind):
    ev = threading.Event()
    seen = []

    def progress(d):
        seen.append(d)
        if d["stage"] == "training" and d["iteration"] >= 2:
            ev.set()

    cancel = ev if kind == "event" else ev.is_set
    with pytest.raises(FitCancelled):
        fit(_volume(_blob()), neurons=16, seconds=300, progress=progress, cancel=cancel)
    at = next(i for i, d in enumerate(seen) if d["stage"] == "training" and d["iteration"] >= 2)
    # nothing is reported after the cancel was noticed
    assert len(seen) == at + 1
    assert issubclass(FitCancelled, QNetError)


def test_cancel_during_lbfgs_line_search():
    calls = {"n": 0}

    def cancel():
        calls["n"] += 1
        return calls["n"] > 40

    with pytest.raises(FitCancelled):
        fit(_volume(_blob()), neurons=16, seconds=300, method="vp-lbfgs", cancel=cancel)
    assert calls["n"] == 41


# ------------------------------------------------------------- determinism
def test_same_seed_gives_identical_parameters():
    vol = _volume(_two_blobs())
    a = fit(vol, neurons=6, bricks=2, seconds=30, max_iter=6, seed=5)
    b = fit(vol, neurons=6, bricks=2, seconds=30, max_iter=6, seed=5)
    c = fit(vol, neurons=6, bricks=2, seconds=30, max_iter=6, seed=6)
    for na, nb in zip(a.nets, b.nets):
        for k in ("W1", "b1", "w2"):
            assert np.array_equal(getattr(na, k), getattr(nb, k))
        assert na.b2 == nb.b2
    assert not np.array_equal(a.nets[0].W1, c.nets[0].W1)


def test_fitted_proxy_survives_save_and_load(tmp_path):
    from qnet_addon.proxy import load_proxy
    vol = _volume(_two_blobs())
    p = fit(vol, neurons=6, bricks=2, seconds=30, max_iter=4)
    p.save(tmp_path / "p.npz")
    q = load_proxy(tmp_path / "p.npz")
    idx, _ = _tight_voxels(vol)
    np.testing.assert_array_equal(q.density_index(idx), p.density_index(idx))
    assert q.meta["training"] == p.meta["training"] and q.meta["method"] == p.meta["method"]


# ---------------------------------------------------------------- auto mode
def test_auto_mode_meets_target_and_uses_fewer_neurons_for_easier_volume():
    # one wide blob vs two narrow ones, one net each: the unit ladder climbs further for the hard one
    easy = _volume(_blob(12, centre=(5.5, 5.5, 5.5), sigma=2.5, amp=1.0, cut=1e-2))
    hard = _volume(_blob(12, centre=(3.0, 3.5, 3.0), sigma=1.3, amp=1.0, cut=1e-2)
                   + _blob(12, centre=(8.5, 8.0, 8.5), sigma=1.3, amp=1.0, cut=1e-2))
    target = 0.03
    pe = fit(easy, neurons="auto", bricks=1, seconds=30, target_rmse=target, seed=0, max_floats=10_000)
    ph = fit(hard, neurons="auto", bricks=1, seconds=30, target_rmse=target, seed=0, max_floats=10_000)
    assert pe.meta["target_met"] is True
    assert _rmse(pe, easy) <= target
    assert pe.meta["neurons"] < ph.meta["neurons"]
    s = pe.meta["auto_search"]
    assert s["target_rmse"] == target and s["reached_rmse"] == pytest.approx(_rmse(pe, easy), rel=1e-6)
    assert s["rounds"][-1]["rmse"] == pytest.approx(s["reached_rmse"])


def _detail_and_smooth(n=24):
    """A gentle ramp filling whole 8-voxel bricks on one side (x < 16, z < 8), a
    cluster of sharp blobs in the far corner brick, empty bricks between."""
    d = np.zeros((n, n, n), np.float32)
    d[:16, :, :8] = 0.3 + 0.01 * np.arange(16)[:, None, None]
    rng = np.random.default_rng(3)
    for c in rng.uniform(17.5, 21.5, (6, 3)):
        d = d + _blob(n, centre=tuple(c), sigma=0.9, amp=0.8, cut=2e-2)
    return d


def test_auto_mode_is_adaptive_per_brick_and_within_the_float_cap():
    vol = _volume(_detail_and_smooth())
    peak = float(vol.density.max())
    # (at 1.5 % two units a brick are enough everywhere since vp-lm's Kaufman step; at 3 % they were
    # before it)
    target = 0.01 * peak
    p = fit(vol, neurons="auto", bricks="auto", seconds=60, target_rmse=target, seed=0)
    assert p.meta["target_met"] is True and _rmse(p, vol) <= target
    # never more floats than voxels / 10
    assert p.n_floats() == p.meta["floats"] <= vol.density.size // train.AUTO_FLOAT_RATIO
    units = p.meta["units_per_brick"]
    assert units == p.hidden and len(set(units)) > 1      # the unit count differs per brick
    assert p.meta["bricks_empty"] > 0                       # the empty middle gets no net
    # the most units sit in the sharp corner, more than in any brick inside the
    # ramp (away from the ramp's own edges, where it drops to zero: detail too)
    centre = [0.5 * (n.lo + n.hi) for n in p.nets]
    sharp = [n.hidden for n, c in zip(p.nets, centre) if c.min() > 16]
    ramp = [n.hidden for n, c in zip(p.nets, centre) if c[0] < 12 and c[2] < 4 and 4 < c[1] < 20]
    assert sharp and ramp and max(sharp) > max(ramp)
    assert p.meta["render_cost"] > 0


def test_auto_mode_says_when_the_target_was_missed():
    vol = _volume(_detail_and_smooth())
    target = 1e-4 * float(vol.density.max())
    p = fit(vol, neurons="auto", bricks="auto", seconds=3, target_rmse=target, seed=0)
    s = p.meta["auto_search"]
    assert p.meta["target_met"] is False and s["target_met"] is False
    assert s["reached_rmse"] > s["target_rmse"] == target
    assert p.n_floats() <= vol.density.size // train.AUTO_FLOAT_RATIO


def test_auto_mode_stops_early_at_the_float_cap_when_the_target_is_out_of_reach():
    # a target far below what 400 floats can reach: once the model is at its cap and the
    # error falls too slowly to get there, the search says so and returns, budget unspent
    rng = np.random.default_rng(1)
    d = sum(_blob(24, centre=tuple(c), sigma=1.0, amp=0.5, cut=2e-2) for c in rng.uniform(3, 21, (40, 3)))
    vol = _volume(d)
    target = 1e-3 * float(vol.density.max())
    # (the pace test holds the best recent pace for the time left: 30 s, against 120 s before
    # the LM steps reused their projection, whose faster rounds kept a 120 s search going until
    # a round stood still, "no progress")
    p = fit(vol, neurons="auto", bricks="auto", seconds=30, target_rmse=target, seed=0, max_floats=400)
    s = p.meta["auto_search"]
    assert p.meta["target_met"] is False and s["stopped"] == "float cap"
    assert p.n_floats() <= 400 and len(s["rounds"]) >= 3
    assert p.meta["seconds"] < p.meta["seconds_budget"]
    cause, remedy = train.shortfall(p.meta)
    assert "float cap (400 floats)" in cause and "more floats" in remedy
    from qnet_addon import tasks            # what the Fit button's closing report says
    assert tasks.model_summary(p)["shortfall"] == f"{cause}; {remedy}"
    # asked for the whole budget, it trains on at the cap instead
    w = fit(vol, neurons="auto", bricks="auto", seconds=8, target_rmse=target, seed=0, max_floats=400,
            whole_budget=True)
    assert w.meta["target_met"] is False and w.meta["auto_search"]["stopped"] in ("budget", "no progress")
    assert len(w.meta["auto_search"]["rounds"]) > len(s["rounds"]) or w.meta["auto_search"]["stopped"] == "budget"
    # a reachable target does not stop there
    vol = _volume(_detail_and_smooth())
    q = fit(vol, neurons="auto", bricks="auto", seconds=60, target_rmse=0.03 * float(vol.density.max()), seed=0)
    assert q.meta["target_met"] is True and q.meta["auto_search"]["stopped"] == "target met"
    assert train.shortfall(q.meta) is None


def test_restarts_alternate_fresh_draws_and_the_weakest_unit_redrawn(monkeypatch):
    """A brick that stays at its unit count continues from its best units in even rounds; in odd
    rounds from round 3 on it restarts: in rounds 3, 7, 11 ... from a fresh draw, in rounds 5, 9 ...
    from its best units less the one of least |w2| (largest first), which a fresh draw replaces
    (AUTO_RESTART_PARTIAL).  Whatever a round ends at, each brick keeps the lower error."""
    train._import_torch()
    monkeypatch.setattr(train, "AUTO_MIN_GAIN", -1.0)       # no "no progress" stop: rounds until the budget
    calls = []
    real = train._train_tasks

    def spy(torch, prob, bricks, neurons, seconds, dev, seed, dt, method, max_iter, init, n):
        tasks, join = real(torch, prob, bricks, neurons, seconds, dev, seed, dt, method, max_iter, init, n)
        rec = dict(rnd=int(seed), H=int(neurons), keys=[id(b) for b in bricks], init=init)

        def joined(res):
            out = join(res)
            rec["params"], rec["sse"] = out[0].brick_params(), np.asarray(out[1])
            return out
        calls.append(rec)
        return tasks, joined

    monkeypatch.setattr(train, "_train_tasks", spy)
    vol = _volume(_detail_and_smooth())
    p = fit(vol, neurons=4, bricks="auto", seconds=5, target_rmse=1e-6, seed=0, whole_budget=True)
    # (a given unit count on auto bricks: every net has it; before, level 0 stood for it and nothing trained)
    assert p.nets and {n.hidden for n in p.nets} == {4}
    best = {}                       # brick -> (sse, params): what the search holds
    kinds = set()
    for rec in sorted(calls, key=lambda r: r["rnd"]):
        rnd, H = rec["rnd"], rec["H"]
        for j, key in enumerate(rec["keys"]):
            if rnd > 1:
                init = rec["init"][j]
                W1, b1, w2, _ = best[key][1]
                if rnd % 2 == 0:
                    kind, want = "continue", train._shrink(best[key][1], H)     # its units, largest |w2| first
                elif (rnd // 2) % 2 == 1:
                    kind, want = "fresh", (np.zeros((0, 3)), np.zeros(0))
                else:
                    kind = "weakest redrawn"
                    keep = np.argsort(-np.abs(w2))[:H - 1]
                    want = (W1[keep], b1[keep])
                    assert len(keep) == H - 1 and not np.any(np.all(W1[keep] == W1[np.argmin(np.abs(w2))], axis=1))
                kinds.add(kind)
                assert np.array_equal(init[0], want[0]) and np.array_equal(init[1], want[1]), (rnd, kind)
            s_new = float(rec["sse"][j])
            if key not in best or s_new < best[key][0]:
                best[key] = (s_new, rec["params"][j])
    assert kinds == {"continue", "fresh", "weakest redrawn"}
    # no round, fresh or redrawn, ever loses what a brick had reached
    r = [x["rmse"] for x in p.meta["auto_search"]["rounds"]]
    assert len(r) >= 5 and all(b <= a * (1 + 1e-12) for a, b in zip(r, r[1:]))


def test_reachable_rmse_is_the_best_recent_pace_held_to_the_end():
    r = [dict(rmse=1.0, seconds=1.0), dict(rmse=0.8, seconds=2.0), dict(rmse=0.75, seconds=4.0),
         dict(rmse=0.74, seconds=5.0)]
    assert train._reachable_rmse(r[:2], 100.0) == 0.0            # too early to tell
    # paces of the last two rounds: 0.025 / s and 0.01 / s; the best, for 10 s
    assert train._reachable_rmse(r, 10.0) == pytest.approx(0.74 - 0.25)
    assert train._reachable_rmse(r, 0.0) == pytest.approx(0.74)
    flat = r + [dict(rmse=0.76, seconds=6.0), dict(rmse=0.77, seconds=7.0)]
    assert train._reachable_rmse(flat, 50.0) == pytest.approx(0.77)   # rising: no progress to count on


def test_auto_mode_default_target_is_three_percent_of_peak():
    vol = _volume(_two_blobs())
    p = fit(vol, neurons="auto", bricks="auto", seconds=20, seed=0)
    assert p.meta["auto_search"]["target_rmse"] == pytest.approx(0.03 * float(vol.density.max()))


def test_render_cost_counts_units_along_axis_rays():
    # 2x1x1 bricks, 4 and 0 units: x rays cross 4 units; y and z rays hit half the columns, 4 each
    edges = [[0, 2, 4], [0, 3], [0, 5]]
    assert train.render_cost((2, 1, 1), edges, [[[4]], [[0]]]) == 4.0
    # 4 and 8 units: x rays cross both (12); y/z rays cross one, the two halves equally wide (6)
    assert train.render_cost((2, 1, 1), edges, [[[4]], [[8]]]) == pytest.approx((12 + 6 + 6) / 3)


def _widths(prob):
    return {int(w) for e in prob.edges for w in np.diff(e)}


def _smallest_nets_floats(prob):
    return len(prob.bricks) * train._net_floats(1) + train._lattice_floats(prob.grid)


def test_the_auto_grid_coarsens_while_even_the_smallest_nets_miss_the_float_cap():
    d = np.random.default_rng(3).uniform(0.5, 1.0, (32, 32, 32)).astype(np.float32)
    vol = Volume(d, np.eye(4))
    fl = train._net_floats(1)
    roomy = train._auto_problem(vol, "auto", 0.03, 10 ** 6, fl, True, None, 0)
    assert max(_widths(roomy)) == train.AUTO_BRICK_EDGE
    cap = d.size // 12          # 2,730: the 512 bricks of 4^3 need 3,173 with one unit each
    assert _smallest_nets_floats(roomy) > cap
    coarse = train._auto_problem(vol, "auto", 0.03, cap, fl, True, None, 0)
    assert max(_widths(coarse)) > train.AUTO_BRICK_EDGE and _smallest_nets_floats(coarse) <= cap
    # an explicit grid is never coarsened
    assert train._auto_problem(vol, (8, 8, 8), 0.03, cap, fl, True, None, 0).grid == (8, 8, 8)


def test_the_auto_grid_does_not_count_the_bricks_the_drop_rule_leaves_without_a_net():
    # half the grid holds smoke, the other half a trace worth less than a net: dropped at the start
    d = np.full((32, 32, 32), 1e-7, dtype=np.float32)
    d[:16] = np.random.default_rng(4).uniform(0.5, 1.0, (16, 32, 32))
    vol = Volume(d, np.eye(4))
    cap, fl = d.size // 12, train._net_floats(1)      # 2,730 floats: 512 nets of one unit need 3,173, 256 need 1,605
    counted = train._auto_problem(vol, "auto", 0.03, cap, fl, False, None, 0)
    assert max(_widths(counted)) > train.AUTO_BRICK_EDGE        # every brick counted: 512 nets miss the cap
    kept = train._auto_problem(vol, "auto", 0.03, cap, fl, True, None, 0)
    assert max(_widths(kept)) == train.AUTO_BRICK_EDGE          # 256 nets and the drops fit it


# ------------------------------------------------------------------ budget
@pytest.mark.parametrize("kw", [dict(neurons=64, bricks=None, method="vp-lm"),
                                dict(neurons=256, bricks=None),
                                dict(neurons=24, bricks=3, method="adam"),
                                dict(neurons="auto", bricks="auto", target_rmse=1e-6)])
def test_the_budget_is_a_promise(kw):
    # A fit asked for far more than its budget allows returns within
    # 1.1 x seconds + SETUP_S, counted from the call.
    train._import_torch()
    vol = _volume(_detail_and_smooth(32))
    seconds = 2.0
    events = []
    import time
    t0 = time.perf_counter()
    p = fit(vol, seconds=seconds, seed=0, progress=events.append, **kw)
    elapsed = time.perf_counter() - t0
    assert elapsed <= 1.1 * seconds + train.SETUP_S
    assert events[-1]["stage"] == "done" and p.meta["seconds"] <= elapsed
    assert len(p.nets) >= 1


def test_target_rmse_stops_early():
    vol = _volume(_blob())
    p = fit(vol, neurons=32, seconds=60, target_rmse=0.015)
    assert p.meta["target_met"] is True
    assert _rmse(p, vol) <= 0.015
    assert p.meta["iterations"] < 60


# --------------------------------------------------------------- bad input
def test_bad_inputs_give_clear_errors():
    d = _blob()
    d[3, 4, 5] = np.nan
    with pytest.raises(QNetError, match="NaN"):
        fit(_volume(d), neurons=4, seconds=5)
    with pytest.raises(QNetError, match="all zero"):
        fit(_volume(np.zeros((8, 8, 8), np.float32)), neurons=4, seconds=5)
    with pytest.raises(QNetError, match="empty"):
        fit(_volume(np.zeros((0, 4, 4), np.float32)), neurons=4, seconds=5)
    with pytest.raises(QNetError, match="method"):
        fit(_volume(_blob()), neurons=4, seconds=5, method="sgd")
    with pytest.raises(QNetError, match="neurons"):
        fit(_volume(_blob()), neurons=0, seconds=5)


def test_missing_torch_gives_install_sentence(monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)
    with pytest.raises(QNetError, match=r"pip install torch==2\.13\.0"):
        fit(_volume(_blob()), neurons=4, seconds=5)


# ------------------------------------------------------------------ no hang
_HANG_SCRIPT = r"""
import math
import sys
import numpy as np
import torch
torch.set_num_threads(2)
sys.path.insert(0, sys.argv[1])
from qnet_addon import Volume
from qnet_addon.fitting import train

x = np.stack(np.meshgrid(*[np.arange(24.0)] * 3, indexing="ij"), axis=-1)
d = sum(np.exp(-((x - c) ** 2).sum(-1) / 18.0) for c in ((6, 7, 6), (17, 16, 17), (7, 17, 12)))
vol = Volume(d.astype(np.float32), np.eye(4))
# The solves that deadlocked with two threads: 27 batched 257x257 output-layer
# systems (3x3x3 bricks x 256 neurons, variable projection) and 8 batched
# 512x512 LM systems (2x2x2 bricks x 128 neurons).
p = train.fit(vol, neurons=256, bricks=3, method="vp-lbfgs", seconds=300, max_iter=2, seed=0)
q = train.fit(vol, neurons=128, bricks=2, method="vp-lm", seconds=300, max_iter=2, seed=0)
A = torch.randn(27, 1028, 257, dtype=torch.float64)
A = A.transpose(1, 2) @ A
x, ok = train._spd_solve(torch, A, torch.ones(27, 257, 1, dtype=torch.float64))
assert bool(ok.all()) and torch.get_num_threads() == 2
print("OK", len(p.nets), len(q.nets), p.meta["torch_threads"], q.meta["torch_threads"])
"""


def test_batched_solves_with_two_threads_do_not_hang():
    # pytorch#141358 / #142815: a batched torch.linalg.solve with more than one
    # CPU thread deadlocked (MKL getrf inside torch's parallel_for).  Run the
    # configurations that hung in a child process so a regression fails here
    # instead of hanging the suite; the limit is generous (they take ~10 s).
    import os
    import subprocess
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        r = subprocess.run([sys.executable, "-c", _HANG_SCRIPT, root], capture_output=True, text=True, timeout=240)
    except subprocess.TimeoutExpired:
        pytest.fail("a bricked fit with two torch threads did not finish in 240 s (the batched-solve deadlock)")
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["OK", "27", "8", "2", "2"]
    assert "DLASWP" not in r.stderr


def test_spd_solve_recovers_from_an_indefinite_matrix():
    A = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    A[1] = torch.diag(torch.tensor([1.0, 1.0, -1e-12, 1.0], dtype=torch.float64))   # jitter makes it PD
    A[2] = -torch.eye(4, dtype=torch.float64)                                        # hopeless
    b = torch.ones(3, 4, 1, dtype=torch.float64)
    x, ok = train._spd_solve(torch, A, b)
    assert ok.tolist() == [True, True, False]
    torch.testing.assert_close(x[0], b[0])
    assert torch.isfinite(x).all() and bool((x[2] == 0).all())


# -------------------------------------------------------------- warm start
def test_warm_units_are_the_same_planes_in_the_new_brick():
    # A hidden unit's plane, re-expressed for another box of another frame's
    # index space (each frame is cropped to its smoke: a shifted, here also
    # rotated, index_to_world), has the same value at every world point.
    vol = _volume(_two_blobs())
    old = fit(vol, neurons=6, bricks=2, seconds=20, max_iter=3, seed=0)
    c, s_ = np.cos(0.3), np.sin(0.3)
    turn = np.array([[c, -s_, 0, 1.5], [s_, c, 0, -0.7], [0, 0, 1, 0.4], [0, 0, 0, 1.0]])
    m_new = vol.index_to_world @ turn
    prob = train._Problem(vol, (3, 3, 3), None, np.random.default_rng(0))
    units = train._warm_units(prob, old, m_new)
    rng = np.random.default_rng(1)
    checked = 0
    for b, u in zip(prob.bricks, units):
        if u is None:
            continue
        lo, hi = np.asarray(b["lo"]), np.asarray(b["hi"])
        W1, b1, src, live = u
        x = rng.uniform(lo, hi, (50, 3))                       # new index space
        x_old = (np.c_[x, np.ones(len(x))] @ (np.linalg.inv(vol.index_to_world) @ m_new).T)[:, :3]
        z_old = src.to_unit(x_old) @ src.W1.T + src.b1
        z_new = (2 * (x - lo) / (hi - lo) - 1) @ W1.T + b1
        np.testing.assert_allclose(z_new, z_old[:, live], rtol=1e-9, atol=1e-9)
        # the units left out are saturated over the whole brick
        assert np.all(np.abs(z_old[:, ~live]) > train.WARM_MARGIN)
        checked += 1
    assert checked >= 2


def test_warm_start_from_the_previous_frame_fits_the_next_faster():
    # frame 2 is frame 1 moved by half a voxel: warm, it is better after the same few iterations
    d1 = _blob(16, centre=(7.5, 7.0, 8.0), sigma=2.0)
    d2 = _blob(16, centre=(8.0, 7.3, 8.2), sigma=2.0)
    p1 = fit(_volume(d1), neurons=16, bricks=2, seconds=30, max_iter=40, seed=0, method="vp-lm")
    cold = fit(_volume(d2), neurons=16, bricks=2, seconds=30, max_iter=3, seed=0, method="vp-lm")
    warm = fit(_volume(d2), neurons=16, bricks=2, seconds=30, max_iter=3, seed=0, method="vp-lm", warm_start=p1)
    assert warm.meta["training"]["rmse"] < 0.7 * cold.meta["training"]["rmse"]
    auto = fit(_volume(d2), neurons="auto", bricks="auto", seconds=30, seed=0, warm_start=p1)
    assert auto.meta["target_met"] is True
    assert "warm_start_given_up" not in auto.meta["auto_search"]      # a frame like the one before keeps it


def test_a_warm_frame_that_meets_its_target_still_sheds_what_it_does_not_need():
    # the same frame again: the warm nets meet the target as they are, and the search then tries
    # fewer units where the error is small, as a cold one does (warm frames grew without it)
    vol = _volume(_three_blobs())
    target = 0.03 * float(vol.density.max())
    p1 = fit(vol, neurons="auto", bricks="auto", seconds=10, seed=0, target_rmse=target / 3, max_floats=4000)
    p2 = fit(vol, neurons="auto", bricks="auto", seconds=10, seed=0, target_rmse=target, max_floats=4000,
             warm_start=p1)
    s = p2.meta["auto_search"]
    assert s["rounds"][0]["rmse"] <= target and p2.meta["target_met"] is True
    assert len(s["rounds"]) >= 2 and s["rounds"][-1]["floats"] < s["rounds"][0]["floats"]
    assert p2.meta["render_cost"] < p1.meta["render_cost"]


def _other_frame():
    """A frame unlike _two_blobs: smoke elsewhere in the same grid."""
    return _blob(16, centre=(4.0, 11.0, 5.0), sigma=1.5) + _blob(16, centre=(11.0, 4.0, 11.0), sigma=2.5)


def test_a_warm_start_that_misses_after_its_rounds_gives_way_to_a_cold_search():
    # A target no model reaches here: the warm units miss it after 1 + WARM_ROUNDS rounds (the first
    # only measures them), and the search starts again cold in the time left, on the same samples.
    vol = _volume(_other_frame())
    p1 = fit(_volume(_two_blobs()), neurons="auto", bricks="auto", seconds=5, seed=0)
    peak = float(vol.density.max())
    t0 = time.perf_counter()
    p = fit(vol, neurons="auto", bricks="auto", seconds=6, seed=0, target_rmse=1e-4 * peak, warm_start=p1)
    elapsed = time.perf_counter() - t0
    s = p.meta["auto_search"]
    given_up = s["warm_start_given_up"]
    assert given_up["rounds"] == 1 + train.WARM_ROUNDS and given_up["kept"] is False
    assert s["stopped"] in ("budget", "float cap", "no progress") and p.meta["target_met"] is False
    # the cold search's rounds stand, and its model is at least as good as the warm one it replaced
    assert s["rounds"][0]["round"] == 1 and len(s["rounds"]) >= 2
    assert p.meta["training"]["rmse"] <= given_up["rmse"]
    assert elapsed <= 1.1 * 6 + train.SETUP_S                       # the budget covers both searches
    from qnet_addon.fitting.sequence import frame_row
    assert frame_row(2, p, vol, elapsed, 0.0, True)["warm_start_kept"] is False


def test_a_warm_start_within_the_give_up_factor_goes_on_warm(monkeypatch):
    monkeypatch.setattr(train, "WARM_GIVE_UP", 1e6)          # any miss is "close" now
    vol = _volume(_other_frame())
    p1 = fit(_volume(_two_blobs()), neurons="auto", bricks="auto", seconds=5, seed=0)
    p = fit(vol, neurons="auto", bricks="auto", seconds=3, seed=0, target_rmse=1e-4 * float(vol.density.max()),
            warm_start=p1)
    s = p.meta["auto_search"]
    assert "warm_start_given_up" not in s and len(s["rounds"]) > 1 + train.WARM_ROUNDS
    # round 1 measures the warm nets, round 2 trains them as they are: no unit added or taken yet
    assert s["rounds"][1]["floats"] == s["rounds"][0]["floats"]
    from qnet_addon.fitting.sequence import frame_row
    assert frame_row(2, p, vol, 1.0, 0.0, True)["warm_start_kept"] is True
    assert frame_row(2, p, vol, 1.0, 0.0, False)["warm_start_kept"] is None


def test_the_warm_model_stands_where_the_cold_search_ends_worse(monkeypatch):
    vol = _volume(_other_frame())
    p1 = fit(_volume(_two_blobs()), neurons="auto", bricks="auto", seconds=5, seed=0)
    real = train._auto_fit
    calls = []

    def worse_when_cold(*a, **kw):
        out = real(*a, **kw)
        calls.append(kw.get("prob") is not None)
        if kw.get("prob") is not None:            # the cold search: report it as worse than anything
            prob, params, info, search = out
            out = prob, params, dict(info, rmse=float("inf")), search
        return out

    monkeypatch.setattr(train, "_auto_fit", worse_when_cold)
    p = fit(vol, neurons="auto", bricks="auto", seconds=4, seed=0, target_rmse=1e-4 * float(vol.density.max()),
            warm_start=p1)
    s = p.meta["auto_search"]
    assert calls == [False, True]
    assert s["warm_start_given_up"]["kept"] is True and s["cold_rmse"] == float("inf")
    assert len(s["rounds"]) == 1 + train.WARM_ROUNDS                 # the warm search's rounds
    assert p.meta["training"]["rmse"] == pytest.approx(s["warm_start_given_up"]["rmse"])
    assert s["stopped"] != "warm start given up"


def test_auto_bricks_sit_on_one_world_lattice_across_frames():
    """Frames of an adaptive domain differ by whole voxels (grid offset and
    index_to_world shift together): their auto bricks must be the same boxes in
    world space, so that a warm start finds the same brick under every brick."""
    d = _detail_and_smooth(20)
    m = np.diag([0.1, 0.1, 0.1, 1.0])
    m[:3, 3] = [0.33, -0.71, 0.05]
    a = Volume(d, m)
    shifted = np.zeros((23, 21, 25), np.float32)         # the same smoke 3/1/5 voxels into a bigger grid
    shifted[3:, 1:, 5:] = d
    m2 = m.copy()
    m2[:3, 3] -= 0.1 * np.array([3, 1, 5])
    b = Volume(shifted, m2)
    # (the same float cap for both: the cap follows the grid's size, and a smaller cap may coarsen the bricks)
    pa = fit(a, neurons="auto", bricks="auto", seconds=2, seed=0, max_floats=1200)
    pb = fit(b, neurons="auto", bricks="auto", seconds=2, seed=0, max_floats=1200)

    def world_boxes(p):
        M = p.index_to_world
        return {tuple(np.round(np.concatenate([M[:3, :3] @ n.lo + M[:3, 3], M[:3, :3] @ n.hi + M[:3, 3]]), 9))
                for n in p.nets}
    lat_a, lat_b = train._lattice_anchor(a.index_to_world), train._lattice_anchor(b.index_to_world)
    assert np.array_equal(lat_b - lat_a, [3, 1, 5])
    # the same boxes in world space (all but the outer bricks, which the tight bounds cut)
    inner = world_boxes(pa) & world_boxes(pb)
    assert len(inner) >= 0.8 * min(len(pa.nets), len(pb.nets))


# ------------------------------------------------------------------ unit steepness
def _hard_ball(n=14, r=4.3, amp=0.8):
    """A ball of constant density with a hard edge: where a free fit puts steps between voxels."""
    x = _grid(n)
    return (amp * (((x - (n - 1) / 2.0) ** 2).sum(-1) < r * r)).astype(np.float32)


def _between_voxel_tau_error(p, d):
    """Mean |tau| difference, over the x-lines through every voxel centre row, between the
    proxy integrated in closed form from the first to the last centre and the trilinear
    interpolant of the proxy's own values at the centres (a trapezoid sum: exact for the
    interpolant on such a line).  Zero for a proxy that is linear between voxel centres,
    as the exact reference (the trilinear DDA) is."""
    n = d.shape[0]
    yz = np.array([(j, k) for j in range(n) for k in range(n)], dtype=np.float64)
    o = np.column_stack([np.zeros(len(yz)), yz])
    tau = p.optical_depth(o, np.array([1.0, 0.0, 0.0]), t_min=0.0, t_max=float(n - 1))
    xs = np.arange(n, dtype=np.float64)
    pts = np.stack(np.broadcast_arrays(xs[None, :], yz[:, :1], yz[:, 1:]), -1)
    v = p.density_index(pts)
    trap = v.sum(1) - 0.5 * (v[:, 0] + v[:, -1])
    return float(np.mean(np.abs(tau - trap)))


def test_lm_keeps_every_unit_within_the_slope_cap_and_tau_follows_the_voxels(monkeypatch):
    # identity matrix: world = index space, so the rays below run along voxel rows
    vol = Volume(_hard_ball(), np.eye(4))
    out = {}
    for cap in (None, train.MAX_SLOPE):
        monkeypatch.setattr(train._Trainer, "max_slope", cap)
        p = fit(vol, neurons=12, bricks=(2, 2, 2), seconds=30, max_iter=40, method="vp-lm", dtype="float64", seed=0)
        slopes = np.concatenate([np.linalg.norm(n.W1 * (2.0 / (n.hi - n.lo)), axis=1) for n in p.nets])
        out[cap] = (float(slopes.max()), _between_voxel_tau_error(p, vol.density), p.meta["training"]["rmse"])
    free, capped = out[None], out[train.MAX_SLOPE]
    assert capped[0] <= train.MAX_SLOPE * (1 + 1e-9)
    assert free[0] > 2 * train.MAX_SLOPE           # the free fit does make steps (else this tests nothing)
    # between the voxel centres the capped net follows its samples' interpolant more closely
    assert capped[1] < 0.7 * free[1]
    assert capped[2] < 1.5 * free[2]               # at a small price in density error at the hard edge


def test_slope_cap_keeps_each_units_plane():
    vol = _volume(_blob(10))
    prob = train._Problem(vol, None, 4096, np.random.default_rng(0))
    tr = train._Trainer(torch, prob, 4, torch.float64, torch.device("cpu"), 0, train._Clock(10, None, None))
    W1 = torch.tensor([[[100.0, 0.0, 0.0], [0.1, 0.2, 0.0], [0.0, -50.0, 50.0], [0.0, 0.0, 1e-3]]], dtype=torch.float64)
    b1 = torch.tensor([[10.0, 0.3, -4.0, 0.0]], dtype=torch.float64)
    W, b = tr._cap_slope(W1, b1)
    slope = (W * tr.to_voxel).norm(dim=2)
    assert float(slope.max()) <= tr.max_slope * (1 + 1e-12)
    before = (W1 * tr.to_voxel).norm(dim=2)
    keep = before <= tr.max_slope
    assert torch.equal(W[keep], W1[keep]) and torch.equal(b[keep], b1[keep])     # gentle units untouched
    # a capped unit is the same plane w.u + b = 0, scaled: W and b by one positive factor
    f = b / b1.where(b1 != 0, torch.ones_like(b1))
    for h in range(4):
        if b1[0, h] != 0:
            torch.testing.assert_close(W[0, h], W1[0, h] * f[0, h])
            assert f[0, h] > 0


def test_walk_cost_counts_units_segments_and_cells_over_every_column():
    # 2x1x1 bricks of 2 voxels along x, 3 along y, 5 along z, with 4 and 0 units
    edges = [[0, 2, 4], [0, 3], [0, 5]]
    w = train.walk_cost((2, 1, 1), edges, [[[4]], [[0]]])
    # x rays: every column crosses the 4-unit net (one segment) over 2 cells; y and z rays:
    # half the columns (by voxels) cross it, the other half nothing, over 1 cell each
    assert w == pytest.approx(dict(units=(4 + 2 + 2) / 3, segments=(1 + 0.5 + 0.5) / 3, cells=(2 + 1 + 1) / 3))
    k = train.kernel_cost((2, 1, 1), edges, [[[4]], [[0]]])
    assert k == pytest.approx(w["units"] + train.SEGMENT_UNITS * w["segments"] + train.CELL_UNITS * w["cells"])


def _smooth_blob(n=32):
    return _blob(n, centre=(15.5, 15.0, 16.0), sigma=7.0, cut=0.02)


def test_the_auto_mode_keeps_a_coarser_lattice_where_the_target_leaves_room(monkeypatch):
    # a smooth blob on a lattice of 8 fine bricks across; the trial lattice has 4 across (8 voxels)
    monkeypatch.setattr(train, "AUTO_COARSE_CELLS", 4)
    vol = _volume(_smooth_blob())
    t0 = time.perf_counter()
    p = fit(vol, neurons="auto", bricks="auto", target_rmse=0.1 * float(vol.density.max()), seconds=30, seed=0,
            max_floats=10000)       # room for 4-voxel bricks (the default cap would coarsen them to 6)
    assert time.perf_counter() - t0 <= 1.1 * 30 + train.SETUP_S
    a = p.meta["auto_search"]
    trial = a["coarse_trial"]
    assert trial["kept"] and trial["first_brick_edge"] == train.AUTO_BRICK_EDGE and a["brick_edge"] == 8
    assert a["target_met"] and p.meta["training"]["rmse"] <= a["target_rmse"]
    assert trial["kernel_cost"] < train.AUTO_COARSE_GAIN * trial["first_kernel_cost"]
    assert a["kernel_cost"] == trial["kernel_cost"]
    assert {int(w) for e in p.lattice()[0] for w in np.diff(e)} <= set(range(1, 9))
    assert max(int(w) for e in p.lattice()[0] for w in np.diff(e)) == 8
    from qnet_addon import tasks
    assert tasks.model_summary(p)["brick_edge"] == 8          # what the panel shows
    # a warm start keeps the lattice it starts from, and tries no other
    q = fit(vol, neurons="auto", bricks="auto", target_rmse=0.1 * float(vol.density.max()), seconds=30, seed=0,
            max_floats=10000, warm_start=p)
    assert q.meta["auto_search"]["brick_edge"] == 8 and "coarse_trial" not in q.meta["auto_search"]


def test_the_auto_mode_keeps_the_fine_lattice_when_the_coarse_one_renders_no_cheaper(monkeypatch):
    monkeypatch.setattr(train, "AUTO_COARSE_CELLS", 4)
    monkeypatch.setattr(train, "AUTO_COARSE_GAIN", 1e-6)       # nothing is cheap enough
    vol = _volume(_smooth_blob())
    p = fit(vol, neurons="auto", bricks="auto", target_rmse=0.1 * float(vol.density.max()), seconds=30, seed=0,
            max_floats=10000)
    a = p.meta["auto_search"]
    assert a["brick_edge"] == train.AUTO_BRICK_EDGE and not a["coarse_trial"]["kept"]
    assert a["target_met"] and a["kernel_cost"] == a["coarse_trial"]["first_kernel_cost"]


def test_the_coarse_trial_is_not_tried_on_small_lattices_missed_targets_or_explicit_bricks():
    prob = type("P", (), {"brick_edge": 4, "shape": (40, 30, 20)})()
    met = dict(target_met=True)
    assert train._coarse_trial_edge(prob, "auto", None, False, met) is None       # 10 cells across: small
    prob.shape = (130, 30, 20)
    assert train._coarse_trial_edge(prob, "auto", None, False, met) == 9           # ceil(130 / 16)
    assert train._coarse_trial_edge(prob, "auto", None, False, dict(target_met=False)) is None
    assert train._coarse_trial_edge(prob, (8, 8, 8), None, False, met) is None
    assert train._coarse_trial_edge(prob, "auto", object(), False, met) is None    # a warm start
    assert train._coarse_trial_edge(prob, "auto", None, True, met) is None         # whole_budget


def test_a_coarse_trial_out_of_reach_stops_early_and_the_first_model_stands(monkeypatch):
    # a smooth blob with a sharp one in it, every net starting at one unit: the 16-voxel trial needs
    # several rounds to meet 1 %.  Left alone it gets there and is kept; when the pace test says
    # "out of reach" it stops after its first round and the 4-voxel model stands.
    monkeypatch.setattr(train, "AUTO_COARSE_CELLS", 2)
    monkeypatch.setattr(train, "AUTO_START_UNITS", 1)
    vol = _volume(_smooth_blob() + _blob(32, centre=(9.0, 20.0, 11.0), sigma=1.0, amp=0.8, cut=0.02))

    def run():
        # (the trial may take a quarter of the budget: 15 s, where it needs about 6-7 s idle and 10-11 s
        # with the CPU twice oversubscribed; with 30 s it missed under a loaded CI run)
        return fit(vol, neurons="auto", bricks="auto", target_rmse=0.01 * float(vol.density.max()), seconds=60,
                   seed=0, max_floats=10000).meta["auto_search"]

    a = run()
    assert a["coarse_trial"]["kept"] and a["coarse_trial"]["rounds"] > 1 and a["brick_edge"] == 16
    monkeypatch.setattr(train, "_reachable_rmse", lambda rounds, seconds_left: math.inf)
    a = run()
    trial = a["coarse_trial"]
    assert trial["stopped"] == "out of reach" and trial["rounds"] == 1 and not trial["kept"]
    assert trial["seconds"] < trial["seconds_allowed"]
    assert a["brick_edge"] == train.AUTO_BRICK_EDGE and a["target_met"]


def test_the_coarse_trial_reports_its_stage_and_a_cancel_in_it_stops_the_fit(monkeypatch):
    monkeypatch.setattr(train, "AUTO_COARSE_CELLS", 4)
    vol = _volume(_smooth_blob())
    stop = threading.Event()
    stages = []

    def progress(p):
        stages.append(p["stage"])
        if p["stage"].startswith("coarser bricks"):
            stop.set()

    t0 = time.perf_counter()
    with pytest.raises(FitCancelled):
        fit(vol, neurons="auto", bricks="auto", target_rmse=0.1 * float(vol.density.max()), seconds=30, seed=0,
            max_floats=10000, progress=progress, cancel=stop)
    assert any(s.startswith("coarser bricks") for s in stages)
    assert time.perf_counter() - t0 < 30                          # it did not run the trial out
