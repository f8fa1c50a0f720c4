"""bench/bench_lm_step.py end to end on a toy volume: the LM steps alone and the auto fit,
each with the projection reused and not, round robin, the speed-ups, and the trainer's
switch and torch's thread count as they were."""
import json

import pytest

from bench import bench_lm_step
from qnet_addon.fitting import train

torch = pytest.importorskip("torch")


def test_both_paths_for_both_fits_and_each_repeat(tmp_path, toy_fit_volume):
    vol = toy_fit_volume
    out = tmp_path / "lm.json"
    before = torch.get_num_threads()
    bench_lm_step.main([str(vol), "--iters", "4", "--seconds", "10", "--repeats", "2", "--threads", "1",
                        "--out", str(out)])
    assert torch.get_num_threads() == before and train._Trainer.reuse_projection is True
    doc = json.loads(out.read_text())
    assert [(r["repeat"], r["kind"], r["reuse"]) for r in doc["runs"]] == [
        (k, kind, u) for k in (0, 1) for kind in ("steps", "auto") for u in (False, True)]
    steps = [r for r in doc["runs"] if r["kind"] == "steps"]
    assert all(r["iterations"] == 4 for r in steps)
    # a fixed iteration count: the same fit either way, within the steps' rounding
    assert max(r["rmse_pct_peak"] for r in steps) < 1.1 * min(r["rmse_pct_peak"] for r in steps)
    assert all(r["stopped"] in ("target met", "budget", "float cap", "no progress")
               for r in doc["runs"] if r["kind"] == "auto")
    assert set(doc["speedup"]) == {"steps", "auto"} and all(v > 0 for v in doc["speedup"].values())
    assert doc["best_wall_s"]["steps/on"] == min(r["wall_s"] for r in steps if r["reuse"])


def test_the_tiles_switch_runs_one_tile_against_the_default_and_restores_it(tmp_path, toy_fit_volume, monkeypatch):
    out = tmp_path / "tiles.json"
    monkeypatch.setattr(train, "BLOCK_ELEMS", 4096)         # tiles of a few bricks on the toy volume
    seen = {True: [], False: []}
    real = train._Trainer._blocks

    def spy(self, width, bricks=None, elems=None, **kw):
        tiles, chunk = real(self, width, bricks, elems, **kw)
        if kw.get("samples") is None:         # the training products' tiles (not full_error's, sized apart)
            seen[train.BLOCK_ELEMS == 4096].append(len(tiles) == 1 and chunk >= self.U.shape[1])
        return tiles, chunk

    monkeypatch.setattr(train._Trainer, "_blocks", spy)
    bench_lm_step.main([str(toy_fit_volume), "--iters", "3", "--seconds", "10", "--repeats", "1", "--threads", "1",
                        "--kinds", "steps", "--switch", "tiles", "--out", str(out)])
    assert train.BLOCK_ELEMS == 4096 and train._Trainer.reuse_projection is True
    doc = json.loads(out.read_text())
    assert doc["switch"] == "tiles" and [r["reuse"] for r in doc["runs"]] == [False, True]
    assert all(r["user_s"] >= 0 and r["sys_s"] >= 0 and r["iterations"] == 3 for r in doc["runs"])
    assert seen[False] and all(seen[False])       # off: one tile over every sample of the batch
    assert seen[True] and not any(seen[True])     # on: the module's tiles, several here
