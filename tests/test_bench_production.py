"""bench/bench_production.py end to end in --tiny mode (smoke64, toy camera and fits): every
section present and consistent, the PNGs readable, the summary's tables and machine line."""
import json

import pytest

from bench import bench_production as bp
from images import read_rgb


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("production")
    rc = bp.main(["--tiny", "--quiet", "--out", str(out / "production.json"), "--report", str(out / "report")])
    assert rc == 0
    with open(out / "production.json", encoding="utf-8") as fh:
        return out, json.load(fh)


def test_pareto_per_core_and_all_cores(tiny):
    _, fig = tiny
    p = fig["pareto"]
    assert p["sample"] == "smoke64" and p["resolution"] == [48, 27]
    assert set(p["modes"]) == {"1core", "allcores"}
    assert p["modes"]["1core"]["threads"] == 1
    for m in p["modes"].values():
        pts = m["points"]
        ref = pts[0]
        assert ref["label"] == bp.REF_LABEL and all(v == 0.0 for v in ref["error"].values())
        assert ref["speedup_vs_exact_dda"] == pytest.approx(1.0)
        assert [q["label"] for q in pts[1:]] == ["DDA nearest"] + [
            bp.label(b, n) for b, n, _ in fig["config"]["proxies"]]
        for q in pts:
            assert q["time_s"] == min(q["times_s"]) > 0
        assert all(q["error"]["mre_0.1"] > 0 for q in pts[1:])
        assert m["front"][-1] == bp.REF_LABEL or m["front"][-1] in {q["label"] for q in pts}
    for rec in p["proxies"]:
        assert rec["floats"] > 0 and rec["voxels"] == p["voxels"]
        assert rec["units_total"] > 0 and rec["units_per_crossing_ray"] >= rec["neurons"]
    assert p["cells"]["trilinear"]["total"] > 0


def test_costs_and_bounds(tiny):
    _, fig = tiny
    k = fig["costs"]
    assert k["fma_ns_per_lane_op"] > 0 and k["div_ns_per_lane_op"] > 0 and k["unit_formula_alone_ns"] > 0
    assert k["unit_bound_ns"] > 0 and k["unit_bound_with_gather_ns"] > k["unit_bound_ns"]
    assert [q["label"] for q in k["qnet"]] == [bp.label(b, n) for b, n, _ in fig["config"]["proxies"]]
    assert {d["field"] for d in k["dda"]} == {"trilinear", "nearest"}
    assert all(d["cells"] > 0 for d in k["dda"])


def test_crossover_rows(tiny):
    _, fig = tiny
    rows = fig["crossover"]["rows"]
    assert [r["sample"] for r in rows] == fig["config"]["rungs"]
    r = rows[0]
    assert r["voxels_across"] == 64 and r["voxels"] == fig["pareto"]["voxels"]
    labels = {q["label"] for q in r["proxies"]}
    assert r["chosen"] in labels and r["fixed"] in labels
    # the auto mode is a candidate too, named by its density target
    auto = next(q for q in r["proxies"] if q["bricks"] == "auto")
    assert auto["label"] == "Q-Net auto 10 %" and auto["target_fraction"] == 0.1
    assert auto["floats"] * 10 <= auto["voxels"] and auto["units_total"] > 0 and auto["units_counted_on_every"] >= 1
    assert r["dda_trilinear_s"] > 0 and r["dda_nearest_s"] > 0


def test_spreads_of_the_min_and_round_by_round():
    # three rungs, three rounds: rung 0's first round is a lucky 30 ms, the rest is load noise
    times = [[0.030, 0.040, 0.044], [0.036, 0.042, 0.040], [0.033, 0.048, 0.040]]
    rows = [dict(chosen="p", proxies=[dict(label="p", time_s=min(t), times_s=t)]) for t in times]
    sp = bp.spreads(rows, "chosen")
    assert sp["times_s"] == [0.030, 0.036, 0.033] and sp["spread"] == pytest.approx(0.2)
    assert sp["per_round"] == pytest.approx([0.2, 0.048 / 0.040 - 1, 0.1])
    assert sp["per_round_median"] == pytest.approx(0.2)


def test_choose_fastest_at_target_else_most_accurate():
    recs = [dict(label="a", time_s=3.0, **{"mre_0.1": 0.005}), dict(label="b", time_s=1.0, **{"mre_0.1": 0.009}),
            dict(label="c", time_s=0.5, **{"mre_0.1": 0.02})]
    assert bp.choose(recs, 0.01) == (recs[1], True)
    assert bp.choose(recs, 0.001) == (recs[0], False)


def test_pngs_and_summary(tiny):
    out, fig = tiny
    rep = out / "report"
    for name in ("pareto_smoke256_1core.png", "pareto_smoke256_allcores.png", "crossover.png"):
        assert name in fig["files"]
        w, h, img = read_rgb(rep / name)
        assert h >= 300 and w >= 500
        assert img.min() < img.max()          # something is drawn
    text = (rep / "summary.md").read_text(encoding="utf-8")
    assert "Machine: " in text and fig["machine"]["cpu_model"] in text and "load average" in text
    for pt in fig["pareto"]["modes"]["1core"]["points"]:
        assert f"| {pt['label']} |" in text
    assert "| smoke64 |" in text and "## Costs per unit of work" in text and "## Findings" in text


def test_resummarise_rebuilds_the_report_from_the_figures(tiny):
    out, fig = tiny
    rep = out / "report"
    (rep / "summary.md").unlink()
    (rep / "crossover.png").unlink()
    assert bp.main(["--resummarise", "--out", str(out / "production.json"), "--report", str(rep)]) == 0
    assert (rep / "summary.md").exists() and (rep / "crossover.png").exists()
    with open(out / "production.json", encoding="utf-8") as fh:
        again = json.load(fh)
    assert again["pareto"] == fig["pareto"] and again["costs"]["qnet"] == fig["costs"]["qnet"]


def test_quick_and_tiny_never_default_to_the_committed_results():
    import os
    import subprocess
    assert bp.default_outputs("full") == (os.path.join(bp.ROOT, "bench", "results", "production.json"),
                                          os.path.join(bp.ROOT, "report", "production"))
    for mode in ("quick", "tiny"):
        for path in bp.default_outputs(mode):
            assert path.startswith(os.path.join(bp.ROOT, "out") + os.sep)
            assert subprocess.run(["git", "check-ignore", "-q", path], cwd=bp.ROOT).returncode == 0, path
