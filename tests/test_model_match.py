"""One rule for "does this model belong to this volume and frame": the CLI and Blender give the same verdict.

Before, the CLI had its own copy (loose tolerance, frame ignored: a model fitted at frame 38 rendered frame 39
with exit 0) and the Blender copy refused a renamed domain.  Each case of one table runs through the CLI's render
command and through the task the Blender operators call; both must agree with the table.
"""
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, SAMPLES
from qnet_addon import cli, tasks
from qnet_addon.errors import ProxyError
from qnet_addon.io import blend
from qnet_addon.proxy import Net, Proxy

PLUME = os.path.join(SAMPLES, "plume", "plume.blend")
FITTED = 38     # the frame the models of the table stand for; frames 36-39 share grid and placement, 40 does not


@pytest.fixture(scope="module")
def scene():
    """The plume's domain and camera, read once (a bpy child process)."""
    return blend.extract(PLUME, frame=FITTED)


def volume(scene, frame):
    return tasks.load_volume(scene["domain"], frame)


def model_of(vol, meta, shift_voxels=0.0):
    """A small proxy with ``vol``'s grid and placement (moved by ``shift_voxels`` along x) and ``meta``."""
    n = np.array(vol.shape, dtype=np.float64)
    net = Net(W1=[[1.0, -0.5, 0.25]], b1=[0.1], w2=[0.5], b2=0.05, lo=[-1.0] * 3, hi=n)
    m = vol.index_to_world.copy()
    m[:3, 3] += m[:3, 0] * shift_voxels
    return Proxy(m, vol.shape, [net], meta=meta)


def fitted_meta(vol, **changes):
    """The meta a fit of ``vol`` writes (domain, frame, source, grid ...), with ``changes``."""
    meta = dict(vol.meta)
    meta.update(changes)
    return {k: v for k, v in meta.items() if v is not None}


# name: (frame of the volume the model is made from, meta changes, shift in voxels, frame rendered, refusal or None)
CASES = {
    "same frame": (FITTED, {}, 0.0, FITTED, None),
    "next frame": (FITTED, {}, 0.0, 39,
                   r"^The model was fitted to frame 38 of 'Domain' \(grid 46×46×62\); this is frame 39 of 'Domain' "
                   r"— fit again for this frame, or render frame 38\.$"),
    "renamed domain keeps its model": (FITTED, {"domain": "Smoke"}, 0.0, FITTED, None),
    "renamed domain, other frame": (FITTED, {"domain": "Smoke"}, 0.0, 37,
                                    r"fitted to frame 38 of 'Smoke' .*; this is frame 37 of 'Domain' — fit again"),
    "from a .npz (no domain, no frame)": (FITTED, {"domain": None, "frame": None, "source": "/x/v.npz"}, 0.0, 39, None),
    "from a .npz, other grid": (40, {"domain": None, "frame": None, "source": "/x/v40.npz"}, 0.0, FITTED,
                                r"^The model was fitted to 'v40\.npz' \(grid 47×47×62\), but frame 38 of 'Domain' is a "
                                r"46×46×62 grid — fit again for this volume"),
    "moved by a tenth of a voxel": (FITTED, {}, 0.1, FITTED,
                                    r"^The model was fitted to frame 38 of 'Domain' \(grid 46×46×62\) placed elsewhere; "
                                    r"frame 38 of 'Domain' has been moved, rotated or scaled since — fit again"),
    "rounding-level placement difference": (FITTED, {}, 1e-12, FITTED, None),
    "nothing known about the model": (FITTED, {"domain": None, "frame": None, "source": None}, 0.5, FITTED,
                                      r"^The model was fitted to a volume with no name \(grid 46×46×62\) placed elsewhere"),
}


def blender_verdict(scene, model, frame):
    """What the operators' task says: None (renders) or the error sentence."""
    try:
        tasks.model_for_volume(tasks.model_to_text(model), volume(scene, frame), frame)
    except ProxyError as exc:
        return str(exc)
    return None


def cli_verdict(scene, model, frame, tmp_path, monkeypatch, capsys, method="qnet"):
    """What ``python -m qnet_addon render plume.blend --frame F --method qnet --model M`` says (in process;
    only the bpy child that reads the .blend is replaced by the scene read once, at the asked frame)."""
    monkeypatch.setattr(blend, "extract", lambda path, frame=None, **kw: dict(scene, frame=int(frame)))
    model.save(tmp_path / "m.npz")
    out = tmp_path / f"tau_{method}.npy"
    rc = cli.main(["render", PLUME, "--frame", str(frame), "--method", method, "--model", str(tmp_path / "m.npz"),
                   "--resolution", "8x6", "-o", str(out)])
    err = capsys.readouterr().err.strip()
    if rc == 0:
        assert out.exists() or method == "both"
        return None
    assert rc == 2 and err.startswith("error: ") and "\n" not in err, err
    assert not out.exists()
    return err[len("error: "):]


@pytest.mark.parametrize("case", list(CASES))
def test_cli_and_blender_give_the_same_verdict(scene, case, tmp_path, monkeypatch, capsys):
    made_from, changes, shift, frame, refusal = CASES[case]
    src = volume(scene, made_from)
    model = model_of(src, fitted_meta(src, **changes), shift)
    by_blender = blender_verdict(scene, model, frame)
    by_cli = cli_verdict(scene, model, frame, tmp_path, monkeypatch, capsys)
    assert by_cli == by_blender
    if refusal is None:
        assert by_cli is None
    else:
        assert by_cli is not None and re.search(refusal, by_cli), by_cli
        # --method both goes through render_both: the same rule again.
        assert cli_verdict(scene, model, frame, tmp_path, monkeypatch, capsys, method="both") == by_cli


def test_cli_refuses_a_frame_38_model_at_frame_39(scene, tmp_path):
    """The drift itself, end to end: the real CLI, a real .blend read, exit status 2 and one sentence."""
    src = volume(scene, FITTED)
    model_of(src, fitted_meta(src, source=os.path.abspath(PLUME))).save(tmp_path / "m38.npz")
    proc = subprocess.run([sys.executable, "-m", "qnet_addon", "render", PLUME, "--frame", "39", "--method", "qnet",
                           "--model", str(tmp_path / "m38.npz"), "--resolution", "8x6", "-o", str(tmp_path / "t.npy")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert proc.stderr.strip() == ("error: The model was fitted to frame 38 of 'Domain' (grid 46×46×62); this is "
                                   "frame 39 of 'Domain' — fit again for this frame, or render frame 38.")
    assert not (tmp_path / "t.npy").exists()
