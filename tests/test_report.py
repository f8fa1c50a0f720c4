"""The speed-against-error report (qnet_addon.report) end to end in --tiny mode."""
import json
import os
import struct
import subprocess
import zlib

import numpy as np
import pytest

from bench import report

SECTIONS = ("machine", "config", "input", "pareto", "pareto_front", "best_value", "turntable", "scaling", "memory",
            "gpu", "blender", "files", "elapsed_s", "sections_s")
FAMILIES = {"qnet", "qnet_bricked", "dda", "dda_down", "march_midpoint", "march_jitter"}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    rc = report.main(["--tiny", "--quiet", "--out", str(out)])
    assert rc == 0
    with open(out / "figures.json", encoding="utf-8") as fh:
        fig = json.load(fh)
    return out, fig


def _png_ok(path):
    """A valid PNG: signature, IHDR first, CRCs right, IDAT that inflates to H x (1 + W x channels) bytes, IEND."""
    data = open(path, "rb").read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    pos, chunks, idat = 8, [], b""
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + n]
        (crc,) = struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])
        assert zlib.crc32(kind + body) & 0xFFFFFFFF == crc, (path, kind)
        chunks.append(kind)
        if kind == b"IDAT":
            idat += body
        pos += 12 + n
    assert chunks[0] == b"IHDR" and chunks[-1] == b"IEND", (path, chunks)
    w, h, depth, ctype = struct.unpack(">IIBB", data[16:26])
    channels = {0: 1, 2: 3, 4: 2, 6: 4}[ctype]
    assert depth == 8 and w > 0 and h > 0
    assert len(zlib.decompress(idat)) == h * (1 + w * channels), path
    return w, h


def test_figures_json_has_every_section(tiny):
    out, fig = tiny
    for key in SECTIONS:
        assert key in fig, key
    assert fig["mode"] == "tiny"
    m = fig["machine"]
    assert m["cores"] >= 1 and m["cpu_model"] and m["numpy"]
    assert fig["input"]["sample"] == "plume" and fig["input"]["frame"] == 40


def test_pngs_exist_and_are_valid(tiny):
    out, fig = tiny
    pngs = fig["files"]["png"]
    for name in ("pareto.png", "pareto_T_p99.png", "turntable_time.png", "turntable_error.png",
                 "scaling_pixels.png", "scaling_voxels.png", "memory.png"):
        assert name in pngs
    for name in pngs:
        w, h = _png_ok(os.path.join(out, name))
        assert w >= 200 and h >= 150


def test_summary_has_headline_table_and_machine_line(tiny):
    out, fig = tiny
    text = (out / "summary.md").read_text(encoding="utf-8")
    assert ("| method | floats | fit s (budget) | train RMSE | units / ray | frame ms | vs exact DDA | MRE 0.1 "
            "| T err p99 |") in text
    assert "| DDA trilinear (exact) |" in text
    assert "Machine: " in text and "cores" in text and "load average" in text
    assert fig["machine"]["cpu_model"] in text
    if not fig["machine"]["cuda_available"]:
        assert "No GPU" in text
    assert "## Blender (Cycles)" in text
    # every Pareto point is a row
    for p in fig["pareto"]["points"]:
        assert f"| {p['label']} |" in text


def test_pareto_points_are_consistent(tiny):
    out, fig = tiny
    pts = fig["pareto"]["points"]
    assert {p["family"] for p in pts} == FAMILIES
    ref = [p for p in pts if p["label"] == "DDA trilinear (exact)"]
    assert len(ref) == 1
    ref = ref[0]
    for k, v in ref["error"].items():
        assert v == 0.0, k
    assert ref["speedup_vs_exact_dda"] == pytest.approx(1.0)
    for p in pts:
        assert p["time_s"] > 0 and len(p["times_s"]) == fig["pareto"]["repeats"]
        assert all(np.isfinite(v) and v >= 0 for v in p["error"].values())
        assert p["floats"] > 0
        if p["family"].startswith("qnet"):
            assert p["fit"]["rmse"] > 0 and p["fit"]["seconds_wall"] > 0
            assert p["units_per_ray"] > 0 and p["nets"] >= 1 and p["backend"]
    others = [p for p in pts if p is not ref]
    assert all(p["error"]["mre_0.1"] > 0 for p in others)
    # the front starts with the fastest point and ends with an exact one
    front = fig["pareto_front"]["mre_0.1"]
    fastest = min(pts, key=lambda p: p["time_s"])
    assert front[0] == fastest["label"]
    assert fig["best_value"]["label"] in {p["label"] for p in pts if p["family"].startswith("qnet")}
    # the auto mode (the CLI's and the Fit button's default) is on the plot, named by its target
    autos = [p for p in pts if p["params"].get("bricks") == "auto"]
    assert [p["label"] for p in autos] == [f"Q-Net auto {100 * t:g} %" for t, _ in fig["config"]["autos"]]
    for p in autos:
        assert p["fit"]["target_rmse"] > 0 and isinstance(p["fit"]["target_met"], bool) and p["fit"]["stopped"]


def test_other_sections(tiny):
    out, fig = tiny
    tt = fig["turntable"]
    assert set(tt["axes"]) == set(fig["config"]["tt_axes"])
    for a in tt["axes"].values():
        assert len(a["views"]) >= 1
        assert os.path.exists(os.path.join(out, a["csv"]))
    sc = fig["scaling"]
    assert [p["pixels"] for p in sc["pixels"]] == sorted(p["pixels"] for p in sc["pixels"])
    assert sc["voxels"][1]["voxels"] == 8 * sc["voxels"][0]["voxels"]
    assert sc["pool"]["available"] and sc["pool"]["rows"]
    mem = fig["memory"]
    assert mem["dissertation_500_neurons"]["floats"] == 2509
    for r in mem["rows"]:
        assert r["ratio_vs_cropped_grid"] == pytest.approx(mem["cropped_grid_voxels"] / r["floats"])
    if fig["machine"]["cuda_available"]:
        assert fig["gpu"]["available"]
    else:
        assert not fig["gpu"]["available"] and "No GPU" in fig["gpu"]["note"]
    b = fig["blender"]
    if fig["machine"]["blender"]:
        assert b["available"] and b["rows"]
        row = b["rows"][0]
        assert row["wall_s"] > 0 and np.isfinite(row["mre_0.1"])
    else:
        assert not b["available"] and "blender" in b["note"].lower()


def test_pool_rows_with_more_workers_than_cores_point_at_the_wall_time(tiny, tmp_path):
    """render_s starts when every worker is ready, so with more workers than cores it misses most of the render."""
    out, fig = tiny
    fig = json.loads(json.dumps(fig))
    cores = fig["machine"]["cores"]
    rows = fig["scaling"]["pool"]["rows"]
    rows.append(dict(rows[-1], workers=cores + 1))
    text = report.write_summary(fig, str(tmp_path))
    flagged = [ln for ln in text.splitlines() if "more workers than cores" in ln]
    assert len(flagged) == sum(1 for r in rows if r["workers"] > cores) == 1
    assert f"| {cores + 1} |" in flagged[0]


def test_front_and_best_value_rules():
    def pt(label, fam, t, e):
        return {"label": label, "family": fam, "time_s": t, "error": {"mre_0.1": e}}
    pts = [pt("a", "qnet", 1.0, 0.5), pt("b", "qnet", 2.0, 0.1), pt("c", "dda", 3.0, 0.0), pt("d", "dda", 4.0, 0.2)]
    assert report.front(pts, "mre_0.1") == ["a", "b", "c"]
    assert report.best_value(pts)["label"] == "b"
    # bricked and auto proxies compete too; the baselines never do
    pts.append(pt("e", "qnet_bricked", 1.5, 0.05))
    assert report.best_value(pts)["label"] == "e"


def test_front_staircase_stops_at_the_exact_method():
    """The drawn front never passes through points that an exact method (error 0) dominates."""
    def pt(label, fam, t, e):
        return {"label": label, "family": fam, "time_s": t, "error": {"mre_0.1": e}}
    pts = [pt("a", "qnet", 0.001, 0.5), pt("b", "qnet", 0.002, 0.1), pt("e", "qnet", 0.0025, 0.3),
           pt("c", "dda", 0.003, 0.0), pt("d", "qnet_bricked", 0.004, 0.01)]
    xs, ys, t_exact = report.front_staircase(pts, "mre_0.1")
    assert t_exact == pytest.approx(3.0)
    assert xs == pytest.approx([1.0, 2.0, 2.0, 3.0]) and ys == pytest.approx([0.5, 0.5, 0.1, 0.1])
    assert max(xs) <= t_exact             # d (slower than the exact DDA) is off the front


def test_quick_and_tiny_never_default_to_the_committed_report():
    """Only the full run replaces report/ (committed); --quick and --tiny go to git-ignored out/."""
    assert report.default_out("full") == os.path.join(report.ROOT, "report")
    for mode in ("quick", "tiny"):
        path = report.default_out(mode)
        assert os.path.dirname(path) == os.path.join(report.ROOT, "out")
        ignored = subprocess.run(["git", "check-ignore", "-q", os.path.join(path, "summary.md")], cwd=report.ROOT)
        assert ignored.returncode == 0, path
