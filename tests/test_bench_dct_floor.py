"""bench/bench_dct_floor.py: the block DCT is orthonormal, keeping every coefficient is exact,
a constant block needs one number, fewer numbers never lower the error, and the command writes
its figures."""
import json

import numpy as np
import pytest

from bench import bench_dct_floor as bdf


@pytest.mark.parametrize("n", [1, 4, 7])
def test_the_dct_matrix_is_orthonormal(n):
    c = bdf.dct_matrix(n)
    np.testing.assert_allclose(c @ c.T, np.eye(n), atol=1e-12)


def test_the_coefficients_keep_the_energy_and_every_one_kept_is_exact():
    d = np.random.default_rng(0).random((8, 12, 4))
    coef = bdf.block_coefficients(d, 4)
    assert coef.size == d.size and np.sum(coef ** 2) == pytest.approx(np.sum(d ** 2))
    assert bdf.kept_rmse(coef, d.size, d.size) == 0.0
    assert bdf.kept_rmse(coef, d.size, 0) == pytest.approx(np.sqrt(np.mean(d ** 2)))


def test_a_constant_block_takes_one_number_and_fewer_numbers_cost_error():
    d = np.zeros((8, 8, 8))
    d[:4, :4, :4] = 2.0          # one constant block of eight
    doc = bdf.floor(d, [4], [64.0])
    assert doc["rows"][0]["values_pct_peak"] == pytest.approx(0.0, abs=1e-9)   # 512 / 64 = 8 >= 1 coefficient
    noisy = d + np.random.default_rng(1).random(d.shape)
    rows = bdf.floor(noisy, [4, 8], [2.0, 10.0, 25.0])["rows"]
    for e in (4, 8):
        v = [r["values_pct_peak"] for r in rows if r["edge"] == e]
        w = [r["with_index_pct_peak"] for r in rows if r["edge"] == e]
        assert v == sorted(v) and w == sorted(w) and all(b >= a for a, b in zip(v, w))


def test_the_command_reads_a_volume_and_writes_its_figures(tmp_path, toy_fit_volume):
    out = tmp_path / "floor.json"
    doc = bdf.main([str(toy_fit_volume), "--edges", "4", "--ratios", "10", "--out", str(out)])
    saved = json.loads(out.read_text())
    assert saved["rows"] == doc["rows"] and saved["voxels"] > 0
    assert 0 < saved["rows"][0]["values_pct_peak"] <= saved["rows"][0]["with_index_pct_peak"] < 100
