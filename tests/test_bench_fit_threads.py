"""bench/bench_fit_threads.py end to end on a toy volume: a fit per thread count and repeat,
each with its reached error and stop rule, the speed-ups against the first count, and
torch's thread count as it was."""
import json

import pytest

from bench import bench_fit_threads

torch = pytest.importorskip("torch")


def test_one_fit_per_thread_count_and_repeat(tmp_path, toy_fit_volume):
    vol = toy_fit_volume
    out = tmp_path / "threads.json"
    before = torch.get_num_threads()
    bench_fit_threads.main([str(vol), "--threads", "1,2", "--seconds", "10", "--repeats", "2", "--out", str(out)])
    assert torch.get_num_threads() == before
    doc = json.loads(out.read_text())
    assert [(r["threads"], r["repeat"]) for r in doc["runs"]] == [(1, 0), (2, 0), (1, 1), (2, 1)]
    assert all(r["stopped"] in ("target met", "budget", "float cap", "no progress") for r in doc["runs"])
    assert all(0 < r["rmse_pct_peak"] < 100 and r["wall_s"] > 0 for r in doc["runs"])
    assert doc["speedup"]["1"] == 1.0 and doc["speedup"]["2"] > 0
    assert doc["best_wall_s"]["2"] == min(r["wall_s"] for r in doc["runs"] if r["threads"] == 2)
