"""bench/bench_gpu.py, the prepared device shot, end to end at toy size on the CPU: what ``prepare``
writes is all ``run`` reads (the device has neither bpy nor openvdb), and every row of ``run``
yields a frame time and an error instead of an exception."""
import json
import os

import numpy as np
import pytest

from bench import bench_gpu

pytest.importorskip("torch")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_prepare_then_run_on_the_cpu(tmp_path):
    d = tmp_path / "gpu"
    bench_gpu.main(["prepare", os.path.join(ROOT, "samples", "plume", "plume.blend"), "--frame", "40",
                    "--seconds", "3", "--resolution", "48x36", "--dir", str(d)])
    assert sorted(os.listdir(d)) == ["camera.json", "prepared.json", "proxy.npz", "reference.npz", "volume.npz"]
    prep = json.loads((d / "prepared.json").read_text())
    assert prep["resolution"] == [48, 36] and prep["nets"] > 1 and prep["floats"] < prep["voxels"]
    out = tmp_path / "res" / "gpu.json"
    out.parent.mkdir()
    bench_gpu.main(["run", "--dir", str(d), "--out", str(out), "--device", "cpu", "--repeats", "1"])
    res = json.loads(out.read_text())
    assert res["device"] == "cpu" and res["resolution"] == [48, 36]
    rows = {r["method"].split(" (")[0]: r for r in res["rows"]}
    assert all("error" not in r for r in res["rows"]), [r.get("error") for r in res["rows"]]
    q64 = rows["qnet torch cpu float64"]
    # the torch twin renders the same proxy as the numba kernel did in prepare (stored as float32)
    ref_max = float(np.max(np.load(d / "reference.npz")["tau_ref"]))
    assert q64["max_abs_vs_cpu_proxy"] < 1e-6 * max(ref_max, 1.0)
    assert q64["mre_0.1"] == pytest.approx(prep["proxy_vs_exact"]["mre_0.1"], rel=1e-4, abs=1e-7)
    assert rows["qnet torch cpu float32"]["max_abs_vs_cpu_proxy"] < 1e-3 * max(ref_max, 1.0)
    assert rows["dda trilinear numba CPU"]["mre_0.1"] == 0.0      # the reference itself
    for r in res["rows"]:
        assert r["frame_s"] > 0 and np.isfinite(r["mre_0.1"])
