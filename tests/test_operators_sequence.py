"""The batch operator ``qnet.sequence`` (operators/op_sequence.py) in the bpy module: the open file's
domain, camera and panel settings go to the core's Dask sequence, whose outputs land beside the file."""
import json
import os
import shutil

import pytest

from tests.conftest import SAMPLES

pytest.importorskip("distributed")

from tests.test_operators import ext  # noqa: E402,F401  (the extension registered in the bpy module)


def _seq32(bpy, tmp_path):
    dst = tmp_path / "seq32"
    shutil.copytree(os.path.join(SAMPLES, "seq32"), dst)
    path = str(dst / "seq32.blend")
    bpy.ops.wm.open_mainfile(filepath=path)
    s = bpy.context.scene.qnet
    s.neurons_auto = s.bricks_auto = False
    s.neurons, s.bricks, s.seconds = 6, 2, 20.0
    s.resolution_percentage = 5
    bpy.ops.wm.save_mainfile(filepath=path)
    return dst


def test_batch_sequence_runs_the_frame_range_on_a_local_cluster_beside_the_file(ext, tmp_path):
    bpy = ext
    dst = _seq32(bpy, tmp_path)
    assert bpy.ops.qnet.sequence(frame_start=13, frame_end=15, directory="//seq", workers=2) == {'FINISHED'}
    with open(dst / "seq" / "sequence.json", encoding="utf-8") as f:
        doc = json.load(f)
    assert [r["frame"] for r in doc["frames"]] == [13, 14, 15] and doc["complete"]
    assert doc["executor"].startswith("tcp://") and doc["workers"] == 2 and doc["chunk"] == 2
    assert doc["settings"]["fit"]["neurons"] == 6 and doc["settings"]["fit"]["bricks"] == 2
    r = bpy.context.scene.render
    w = r.resolution_x * r.resolution_percentage // 100 * 5 // 100
    assert doc["frames"][0]["render"]["size"][0] == max(1, w)
    for f in (13, 14, 15):
        assert (dst / "seq" / "tau_qnet" / f"tau_qnet_{f:04d}.exr").is_file()
    assert (dst / "seq" / "proxies.npz").is_file()
    # a second run finds every frame finished and skips it
    assert bpy.ops.qnet.sequence(frame_start=13, frame_end=15, directory="//seq", workers=2) == {'FINISHED'}
    with open(dst / "seq" / "sequence.json", encoding="utf-8") as f:
        assert json.load(f)["skipped"] == [13, 14, 15]


def test_batch_sequence_refuses_a_backwards_range_in_one_sentence(ext, tmp_path):
    bpy = ext
    _seq32(bpy, tmp_path)
    with pytest.raises(RuntimeError, match="ends before it starts"):
        bpy.ops.qnet.sequence(frame_start=20, frame_end=13, directory="//seq")
