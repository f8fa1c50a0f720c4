"""Fixed-step ray marching and grid resampling (qnet_addon.integrators.raymarch): the report's baselines."""
import numpy as np
import pytest

from qnet_addon.integrators.dda import march
from qnet_addon.errors import QNetError
from qnet_addon.integrators.raymarch import downsample, march_fixed, upsample
from qnet_addon.io.volume import Volume


def _blob(n=16, sigma2=18.0, centre=(7.3, 8.1, 7.7), dtype=np.float64):
    x = np.arange(n)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    g = np.exp(-((X - centre[0]) ** 2 + (Y - centre[1]) ** 2 + (Z - centre[2]) ** 2) / sigma2)
    m = np.diag([0.1, 0.12, 0.09, 1.0])
    m[:3, 3] = [0.3, -0.2, 0.5]
    return Volume(g.astype(dtype), m)


def _rays(vol, n=150, seed=1, spread=0.4):
    rng = np.random.default_rng(seed)
    mid = (np.array(vol.shape) - 1) / 2.0
    c = (vol.index_to_world @ np.append(mid, 1.0))[:3]
    o = c + rng.normal(size=(n, 3)) * 5
    tgt = c + rng.normal(size=(n, 3)) * spread
    d = (tgt - o) * rng.uniform(0.5, 2.0, (n, 1))     # directions of any length
    return o, d


def test_midpoint_converges_like_one_over_n_squared():
    vol = _blob()
    o, d = _rays(vol)
    ref = march(vol, o, d, "trilinear")
    ns = np.array([16, 32, 64, 128, 256, 512, 1024])
    err = np.array([np.mean(np.abs(march_fixed(vol, o, d, n) - ref)) for n in ns])
    slope = np.polyfit(np.log(ns), np.log(err), 1)[0]
    assert -3.0 < slope < -1.6, (slope, err)
    assert err[-1] < 1e-6 * ref.max()
    assert err[-1] < err[0] / 1000


def test_jitter_is_unbiased_on_average_and_converges():
    vol = _blob()
    o, d = _rays(vol, n=60)
    ref = march(vol, o, d, "trilinear")
    runs = np.array([march_fixed(vol, o, d, 8, "jitter", seed=s) for s in range(200)])
    err = runs - ref
    # per-ray mean over seeds: within 4 standard errors of zero for (nearly) every ray
    se = err.std(axis=0, ddof=1) / np.sqrt(len(runs)) + 1e-15
    z = np.abs(err.mean(axis=0)) / se
    assert np.mean(z < 4.0) > 0.97, z
    # the overall mean error is far smaller than a single run's error
    assert abs(err.mean()) < 0.05 * np.abs(err).mean()
    # more samples, smaller noise
    e64 = np.mean([np.abs(march_fixed(vol, o, d, 64, "jitter", seed=s) - ref).mean() for s in range(5)])
    assert e64 < np.abs(err).mean() / 4


def test_seeds_reproducible_and_distinct():
    vol = _blob()
    o, d = _rays(vol, n=40)
    a = march_fixed(vol, o, d, 16, "jitter", seed=3)
    b = march_fixed(vol, o, d, 16, "jitter", seed=3)
    c = march_fixed(vol, o, d, 16, "jitter", seed=4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # midpoint ignores the seed; chunking does not change the midpoint result
    np.testing.assert_array_equal(march_fixed(vol, o, d, 16, seed=1), march_fixed(vol, o, d, 16, seed=2))
    np.testing.assert_allclose(march_fixed(vol, o, d, 16, chunk_samples=17), march_fixed(vol, o, d, 16),
                               rtol=1e-13, atol=0)
    # the jitter is drawn in ray order, so the chunk size does not change it either
    np.testing.assert_allclose(march_fixed(vol, o, d, 16, "jitter", seed=3, chunk_samples=40), a, rtol=1e-13, atol=0)


def test_misses_clip_multiplier_shape_and_units():
    vol = _blob()
    o, d = _rays(vol, n=12)
    o = o.reshape(3, 4, 3)
    d = d.reshape(3, 4, 3)
    tau = march_fixed(vol, o, d, 64)
    assert tau.shape == (3, 4)
    np.testing.assert_allclose(march_fixed(vol, o, d, 64, density_multiplier=2.5), 2.5 * tau, rtol=1e-14)
    # direction length does not matter (tau is per world length)
    np.testing.assert_allclose(march_fixed(vol, o, 3.0 * d, 64), tau, rtol=1e-12)
    # a ray pointing away sees nothing; t_max = 0 sees nothing
    assert march_fixed(vol, o[:1, :1], -d[:1, :1], 8)[0, 0] == 0.0
    assert np.all(march_fixed(vol, o, d, 8, t_max=np.zeros((3, 4))) == 0.0)
    # clipping matches the exact march with the same t range
    tm = np.full((3, 4), 0.9)
    ref = march(vol, o, d, "trilinear", t_max=tm)
    np.testing.assert_allclose(march_fixed(vol, o, d, 2048, t_max=tm), ref, rtol=2e-3, atol=1e-6)


def test_torch_backend_matches_numpy():
    pytest.importorskip("torch")
    vol = _blob(dtype=np.float32)
    o, d = _rays(vol, n=50)
    a = march_fixed(vol, o, d, 32)
    b = march_fixed(vol, o, d, 32, backend="torch", device="cpu")
    np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6)
    j = march_fixed(vol, o, d, 32, "jitter", seed=5, backend="torch")
    np.testing.assert_array_equal(j, march_fixed(vol, o, d, 32, "jitter", seed=5, backend="torch"))
    ref = march(vol, o, d, "trilinear")
    assert np.abs(j - ref).mean() < 0.05 * ref.mean()


def test_bad_arguments():
    vol = _blob()
    o, d = _rays(vol, n=2)
    for bad in (0, -3, 2.5, True):
        with pytest.raises(QNetError):
            march_fixed(vol, o, d, bad)
    with pytest.raises(QNetError):
        march_fixed(vol, o, d, 8, method="simpson")
    with pytest.raises(QNetError):
        march_fixed(vol, o, d, 8, backend="cuda")
    with pytest.raises(QNetError):
        downsample(vol, 0)


@pytest.mark.parametrize("f", [2, 4])
def test_downsample_preserves_mass_and_placement(f):
    vol = _blob(n=16)
    dv = downsample(vol, f)
    assert dv.shape == (16 // f,) * 3
    det = abs(np.linalg.det(vol.index_to_world[:3, :3]))
    det_c = abs(np.linalg.det(dv.index_to_world[:3, :3]))
    np.testing.assert_allclose(det_c, det * f ** 3, rtol=1e-12)
    np.testing.assert_allclose(dv.density.sum(dtype=np.float64) * det_c, vol.density.sum() * det, rtol=1e-6)
    np.testing.assert_allclose(dv.world_corners("nearest"), vol.world_corners("nearest"), atol=1e-12)
    np.testing.assert_allclose(dv.voxel_size, vol.voxel_size * f, rtol=1e-12)
    # the coarse voxel centre is the centroid of the fine voxels it averages
    fine_centroid = vol.index_to_world @ np.array([(f - 1) / 2.0] * 3 + [1.0])
    np.testing.assert_allclose(dv.index_to_world[:, 3], fine_centroid, atol=1e-12)


def test_downsample_constant_stays_constant_and_pads_with_background():
    vol = Volume(np.full((8, 12, 4), 0.7, np.float32), np.diag([0.5, 0.5, 0.5, 1.0]))
    for f in (2, 4):
        np.testing.assert_allclose(downsample(vol, f).density, 0.7, rtol=1e-6)
    odd = Volume(np.ones((5, 4, 4), np.float32), np.eye(4))
    dv = downsample(odd, 2)
    assert dv.shape == (3, 2, 2)
    np.testing.assert_allclose(dv.density[:2], 1.0)
    np.testing.assert_allclose(dv.density[2], 0.5)          # half of it was background
    assert dv.density.sum() * 8 == pytest.approx(odd.density.sum())


def test_downsample_changes_long_rays_through_a_smooth_field_little():
    vol = _blob(n=32, sigma2=2 * 6.0 ** 2, centre=(15.2, 16.1, 15.6))
    o, d = _rays(vol, n=100, spread=0.3)
    ref = march(vol, o, d, "trilinear")
    big = ref > 0.3 * ref.max()
    assert big.sum() > 50
    tau2 = march(downsample(vol, 2), o, d, "trilinear")
    assert np.max(np.abs(tau2 - ref)[big] / ref[big]) < 0.03


@pytest.mark.parametrize("f", [2, 4])
def test_upsample_keeps_box_and_field(f):
    vol = _blob(n=16)
    uv = upsample(vol, f)
    assert uv.shape == (16 * f,) * 3
    np.testing.assert_allclose(uv.world_corners("nearest"), vol.world_corners("nearest"), atol=1e-12)
    # a linear field is reproduced exactly at every fine centre inside the coarse centres' hull
    n = 6
    I, J, K = np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing="ij")
    lin = Volume((1.0 + 0.5 * I - 0.25 * J + 0.125 * K).astype(np.float64), np.eye(4))
    ul = upsample(lin, f)
    x = (np.arange(n * f) + 0.5) / f - 0.5
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    inside = (X >= 0) & (X <= n - 1) & (Y >= 0) & (Y <= n - 1) & (Z >= 0) & (Z <= n - 1)
    np.testing.assert_allclose(ul.density[inside], (1.0 + 0.5 * X - 0.25 * Y + 0.125 * Z)[inside], rtol=1e-6)
    # fine centre positions in the world are where the coarse grid's index map puts them
    p = ul.index_to_world @ np.array([0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(p, lin.index_to_world @ np.array([x[0]] * 3 + [1.0]), atol=1e-12)
    o, d = _rays(vol, n=60, spread=0.3)
    ref = march(vol, o, d, "trilinear")
    big = ref > 0.3 * ref.max()
    np.testing.assert_allclose(march(uv, o, d, "trilinear")[big], ref[big], rtol=0.03)
