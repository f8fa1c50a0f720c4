"""bench/bench_lm_step.py end to end on a toy volume: the LM steps alone and the auto fit,
each with the projection reused and not, round robin, the speed-ups, and the trainer's
switch and torch's thread count as they were."""
import json

import numpy as np
import pytest

from bench import bench_lm_step

torch = pytest.importorskip("torch")


def test_both_paths_for_both_fits_and_each_repeat(tmp_path):
    from qnet_addon import Volume
    from qnet_addon.fitting import train
    g = np.stack(np.meshgrid(*[np.arange(20.0)] * 3, indexing="ij"), -1)
    d = np.exp(-((g - 9.5) ** 2).sum(-1) / 18.0) * (1.0 + 0.3 * np.sin(g[..., 0]))
    d[d < 1e-3] = 0.0
    vol = tmp_path / "v.npz"
    Volume(density=d.astype(np.float32), index_to_world=np.diag([0.1, 0.1, 0.1, 1.0])).save(str(vol))
    out = tmp_path / "lm.json"
    before = torch.get_num_threads()
    bench_lm_step.main([str(vol), "--iters", "4", "--seconds", "10", "--repeats", "2", "--threads", "1",
                        "--out", str(out)])
    assert torch.get_num_threads() == before and train._Trainer.reuse_projection is True
    doc = json.loads(out.read_text())
    assert [(r["repeat"], r["kind"], r["reuse"]) for r in doc["runs"]] == [
        (k, kind, u) for k in (0, 1) for kind in ("steps", "auto") for u in (False, True)]
    fixed = [r for r in doc["runs"] if r["kind"] == "steps"]
    assert all(r["iterations"] == 4 for r in fixed)
    # a fixed iteration count: the same fit either way, within the steps' rounding
    assert max(r["rmse_pct_peak"] for r in fixed) < 1.1 * min(r["rmse_pct_peak"] for r in fixed)
    assert all(r["stopped"] in ("target met", "budget", "float cap", "no progress")
               for r in doc["runs"] if r["kind"] == "auto")
    assert set(doc["speedup"]) == {"steps", "auto"} and all(v > 0 for v in doc["speedup"].values())
    assert doc["best_wall_s"]["steps/on"] == min(r["wall_s"] for r in fixed if r["reuse"])
