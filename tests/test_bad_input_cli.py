"""Bad input and faults at the CLI (issue 11): one sentence on stderr with exit status 2, never a
traceback; every command writes all of its outputs or none; files that were there before a failed
command are byte for byte what they were.

Most cases run ``cli.main`` in this process (a fraction of a second each); a few run the real
``python -m qnet_addon`` to show the same from outside.  Each case is listed in docs/bad_input.md."""
import errno
import hashlib
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT
from qnet_addon import cli


def run(capsys, *args):
    """``python -m qnet_addon ARGS`` in this process: (exit status, stdout, stderr)."""
    try:
        code = cli.main([str(a) for a in args])
    except SystemExit as exc:          # argparse's own exits (--help) only
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def assert_refused(result, pattern=None):
    code, out, err = result
    assert code == 2, (code, out, err)
    text = err.strip()
    assert text.startswith("error: ") and "\n" not in text, err
    assert "Traceback" not in err and out == ""
    if pattern:
        import re
        assert re.search(pattern, text), text
    return text


def digest(folder):
    """{name: sha256} of every file under ``folder``: what must not change when a command fails."""
    out = {}
    for base, _, files in os.walk(folder):
        for f in files:
            p = os.path.join(base, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, folder)] = hashlib.sha256(fh.read()).hexdigest()
    return out


@pytest.fixture
def scene(tmp_path):
    """A small volume .npz, a camera JSON looking at it, and old outputs that must survive."""
    x = np.stack(np.meshgrid(*[np.arange(10.0)] * 3, indexing="ij"), axis=-1)
    d = np.exp(-((x - 4.5) ** 2).sum(-1) / 6.0).astype(np.float32)
    d[d < 1e-3] = 0
    np.savez(tmp_path / "v.npz", density=d, index_to_world=np.eye(4))
    cam = {"matrix_world": [[1, 0, 0, 4.5], [0, 1, 0, 4.5], [0, 0, 1, 40], [0, 0, 0, 1]],
           "resolution_x": 16, "resolution_y": 12}
    (tmp_path / "cam.json").write_text(json.dumps(cam))
    for name in ("old.npy", "old.exr", "old.png", "old_qnet.exr", "old_dda.exr", "old_error.png"):
        (tmp_path / name).write_bytes(b"previous result " + name.encode())
    return tmp_path


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    """A small fitted model of the scene's volume (the same array), saved once."""
    from qnet_addon.fitting.train import fit
    from qnet_addon.io.volume import Volume

    x = np.stack(np.meshgrid(*[np.arange(10.0)] * 3, indexing="ij"), axis=-1)
    d = np.exp(-((x - 4.5) ** 2).sum(-1) / 6.0).astype(np.float32)
    d[d < 1e-3] = 0
    p = fit(Volume(d, np.eye(4), {"source": "v.npz"}), neurons=8, seconds=5, max_iter=5)
    path = tmp_path_factory.mktemp("model") / "m.npz"
    p.save(path)
    return path


def render(scene, *extra):
    return ["render", scene / "v.npz", "--camera-json", scene / "cam.json", *extra]


# ------------------------------------------------------------------------------ data loss

def test_outputs_that_collide_are_refused_up_front(capsys, scene):
    before = digest(scene)
    assert_refused(run(capsys, *render(scene, "-o", scene / "same.npy", "--preview", scene / "same.npy")),
                   r"same file as the")
    assert digest(scene) == before


@pytest.mark.parametrize("derived", ["p_qnet.exr", "p_dda.exr", "p_relerr.exr", "p_Terr.exr", "q_error.png"])
def test_method_both_derived_names_are_checked_up_front(capsys, scene, model, derived):
    # -o p.exr --preview q.png --method both writes p_qnet/_dda/_relerr/_Terr.exr, q.png and q_error.png:
    # each is checked before the render starts
    (scene / derived).mkdir()
    before = digest(scene)
    assert_refused(run(capsys, *render(scene, "--method", "both", "--model", model, "-o", scene / "p.exr",
                                       "--preview", scene / "q.png")), derived.replace(".", r"\.") + ".* is a directory")
    assert digest(scene) == before and not (scene / "q.png").exists()


def test_an_output_that_is_an_input_is_refused(capsys, scene):
    before = digest(scene)
    assert_refused(run(capsys, "fit", scene / "v.npz", "-o", scene / "v.npz", "--seconds", 1), r"is the input")
    assert_refused(run(capsys, "export-volume", scene / "v.npz", "-o", scene / "v.npz"), r"is the input")
    assert digest(scene) == before


def test_a_failed_preview_writes_no_tau_either(capsys, scene):
    # the issue: `-o ok.npy --preview <read-only>/p.png` left ok.npy behind; now refused before rendering
    before = digest(scene)
    (scene / "afile").write_text("x")
    assert_refused(run(capsys, *render(scene, "-o", scene / "ok.npy", "--preview", scene / "afile" / "p.png")),
                   r"is a file, not a folder")
    assert not (scene / "ok.npy").exists()
    before["afile"] = digest(scene)["afile"]
    assert digest(scene) == before


def test_a_write_that_fails_at_the_end_leaves_every_old_file(capsys, scene, model, monkeypatch):
    # all of --method both's five files are staged; the fourth replacement fails: none is changed
    from qnet_addon.io import outputs

    real = os.replace
    calls = []

    def flaky(a, b):
        calls.append(b)
        if len([c for c in calls if not os.path.basename(str(c)).startswith(".old-")]) == 4:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(a, b)

    monkeypatch.setattr(outputs.os, "replace", flaky)
    before = digest(scene)
    assert_refused(run(capsys, *render(scene, "--method", "both", "--model", model, "-o", scene / "old.exr",
                                       "--preview", scene / "old.png")), r"No space left on device")
    assert digest(scene) == before            # no temp files either: the folder is as it was


def test_a_read_only_file_system_is_refused_before_the_work(capsys, scene, monkeypatch):
    from qnet_addon.io import outputs

    def readonly(directory):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(outputs, "_probe", readonly)
    assert_refused(run(capsys, *render(scene, "-o", scene / "t.npy")), r"Read-only file system.*writable file system")
    assert_refused(run(capsys, "fit", scene / "v.npz", "-o", scene / "m.npz"), r"Read-only file system")


@pytest.mark.parametrize("target", ["dir", "file/x.npy", "/proc/x.npy"])
def test_output_under_a_file_a_directory_or_an_unwritable_folder(capsys, scene, target):
    (scene / "dir.npy").mkdir()
    (scene / "file").write_text("x")
    path = {"dir": scene / "dir.npy", "file/x.npy": scene / "file" / "x.npy"}.get(target, target)
    before = digest(scene)
    assert_refused(run(capsys, *render(scene, "-o", path)), r"directory|not a folder|cannot be written")
    assert digest(scene) == before


def test_fit_to_an_unwritable_path_is_refused_before_fitting(capsys, scene):
    (scene / "file").write_text("x")
    r = run(capsys, "fit", scene / "v.npz", "-o", scene / "file" / "m.npz", "--seconds", 30)
    assert_refused(r, r"is a file, not a folder")


def test_fit_whose_final_write_fails_keeps_the_model(capsys, scene, monkeypatch):
    # the folder disappears while the model is being fitted: the fit is saved beside it, and the
    # sentence says where
    out_dir = scene / "out"
    out_dir.mkdir()
    real = cli._fit_volume

    def fit_then_lose_the_folder(*a, **k):
        res = real(*a, **k)
        os.rmdir(out_dir)
        (scene / "out").write_text("now a file")
        return res

    monkeypatch.setattr(cli, "_fit_volume", fit_then_lose_the_folder)
    text = assert_refused(run(capsys, "fit", scene / "v.npz", "-o", out_dir / "m.npz", "--seconds", 2,
                              "--neurons", 4, "--quiet"), r"saved to .*recovered")
    saved = text.split("saved to ")[1].split("'")[1]
    from qnet_addon.proxy import load_proxy
    assert load_proxy(saved).n_floats() > 0
    os.unlink(saved)


# ------------------------------------------------------------------------------ sentences

@pytest.mark.parametrize("args,pattern", [
    (["--resolution", "100000x100000"], r"100000x100000 is larger than 16384 pixels a side"),
    (["--resolution", "20000x20000"], r"larger than 16384"),
    (["--resolution", "axb"], r"--resolution must look like 320x240"),
    (["--resolution", "-5x10"], r"resolution"),
    (["--percentage", "nan"], r"--percentage .*positive"),
    (["--percentage", "inf"], r"--percentage"),
    (["--percentage", "0"], r"--percentage"),
    (["--percentage", "-50"], r"--percentage"),
    (["--percentage", "0.01"], r"gives a 0x0 image"),
    (["--percentage", "1e9"], r"larger than 16384"),
    (["--density-multiplier", "nan"], r"density multiplier is nan"),
    (["--density-multiplier", "inf"], r"density multiplier is inf"),
    (["--slack", "nan"], r"--slack"),
    (["--preview", "p.jpg"], r"--preview .* must end in \.png"),
    (["--method", "nope"], r"invalid choice"),
    (["--frame", "x"], r"--frame"),
    (["--bogus"], r"unrecognized arguments"),
])
def test_render_arguments(capsys, scene, args, pattern):
    args = [str(scene / a) if a.endswith((".jpg", ".png")) else a for a in args]
    before = digest(scene)
    assert_refused(run(capsys, *render(scene, "-o", scene / "t.npy", *args)), pattern)
    assert digest(scene) == before


def test_memory_is_checked_before_allocating(capsys, scene, monkeypatch):
    from qnet_addon import limits
    monkeypatch.setattr(limits, "available_memory", lambda: 64 << 20)
    assert_refused(run(capsys, *render(scene, "-o", scene / "t.npy", "--resolution", "4000x3000")),
                   r"4000x3000 image needs about .* GiB of memory, more than the .* this machine can spare")


@pytest.mark.parametrize("cam", [
    {"resolution_x": 1e12},
    {"resolution_x": 100000, "resolution_y": 100000},
])
def test_camera_json_sizes(capsys, scene, cam):
    d = json.loads((scene / "cam.json").read_text())
    d.update(cam)
    (scene / "big.json").write_text(json.dumps(d))
    assert_refused(run(capsys, "render", scene / "v.npz", "--camera-json", scene / "big.json", "-o", scene / "t.npy"),
                   r"larger than 16384 pixels a side")


@pytest.mark.parametrize("which", ["missing", "directory", "binary", "empty", "list", "deep"])
def test_bad_camera_json_files(capsys, scene, which):
    path = {"missing": scene / "nope.json", "directory": scene}.get(which, scene / "c.json")
    if which == "binary":
        path.write_bytes(bytes(range(256)))
    elif which == "empty":
        path.write_text("")
    elif which == "list":
        path.write_text("[1, 2]")
    elif which == "deep":
        path.write_text("[" * 100000 + "]" * 100000)
    assert_refused(run(capsys, "render", scene / "v.npz", "--camera-json", path, "-o", scene / "t.npy"),
                   r"[Cc]amera")


@pytest.mark.parametrize("args,pattern", [
    (["--neurons", "100000000"], r"neurons=100000000 needs about .* of memory"),
    (["--neurons", "x"], r"--neurons"),
    (["--neurons", "0"], r"--neurons"),
    (["--bricks", "1000"], r"bricks=1000 splits the smoke into .* floats"),
    (["--bricks", "0"], r"--bricks"),
    (["--bricks", "2x2"], r"--bricks"),
    (["--seconds", "nan"], r"--seconds"),
    (["--seconds", "-1"], r"--seconds"),
    (["--seconds", "inf"], r"--seconds"),
    (["--seed", "x"], r"--seed"),
    (["--target-rmse", "nan"], r"--target-rmse"),
    (["--max-floats", "0"], r"--max-floats"),
    (["--frames", "3-1"], r"--frames"),
])
def test_fit_arguments(capsys, scene, args, pattern):
    before = digest(scene)
    assert_refused(run(capsys, "fit", scene / "v.npz", "-o", scene / "m.npz", "--quiet", *args), pattern)
    assert digest(scene) == before


def test_export_camera_output_must_be_json(capsys, scene):
    assert_refused(run(capsys, "export-camera", scene / "x.blend", "-o", scene / "c.npz"), r"must end in \.json")


def test_argparse_errors_are_one_sentence_too(capsys):
    assert_refused(run(capsys), r"required")
    assert_refused(run(capsys, "render"), r"required")
    assert_refused(run(capsys, "nonsense"), r"invalid choice")


# ------------------------------------------------------------------------------ wrong numbers

def test_model_of_another_volume_is_refused(capsys, scene):
    # a model fitted to one frame's .npz rendered against another frame's .npz: no frame to compare,
    # but the model knows the densities it was fitted to
    code, _, err = run(capsys, "fit", scene / "v.npz", "-o", scene / "m.npz", "--neurons", 4, "--seconds", 2,
                       "--quiet")
    assert code == 0, err
    with np.load(scene / "v.npz") as z:
        d, m = z["density"] * 1.5, z["index_to_world"]
    np.savez(scene / "v2.npz", density=d, index_to_world=m)
    assert_refused(run(capsys, "render", scene / "v2.npz", "--camera-json", scene / "cam.json", "--method", "qnet",
                       "--model", scene / "m.npz", "-o", scene / "t.npy"), r"fitted to 'v\.npz'.*fit again")
    # and a --frame given with a .npz is compared with the model's frame
    from qnet_addon.proxy import load_proxy
    p = load_proxy(scene / "m.npz")
    p.meta["frame"] = 38
    p.save(scene / "m38.npz")
    assert_refused(run(capsys, "render", scene / "v.npz", "--camera-json", scene / "cam.json", "--method", "qnet",
                       "--model", scene / "m38.npz", "--frame", 39, "-o", scene / "t.npy"),
                   r"fitted to frame 38 .* fit again for this frame, or render frame 38")


def test_the_real_command_prints_no_traceback(scene):
    proc = subprocess.run([sys.executable, "-m", "qnet_addon", *map(str, render(scene, "-o", scene / "t.npy",
                                                                                "--percentage", "nan"))],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("error: ")


# ------------------------------------------------------------------------------ .blend inputs

_MAKE_BLEND = """
import sys, bpy
out, n = sys.argv[1], int(sys.argv[2])
bpy.ops.wm.read_factory_settings(use_empty=True)
for i in range(n):
    bpy.ops.mesh.primitive_cube_add(location=(3 * i, 0, 0))
    o = bpy.context.active_object
    o.name = f"Domain{i}"
    m = o.modifiers.new("Fluid", 'FLUID')
    m.fluid_type = 'DOMAIN'
    m.domain_settings.cache_directory = "//cache"
bpy.ops.object.camera_add(location=(0, -10, 0))
bpy.context.scene.camera = bpy.context.active_object
bpy.context.view_layer.objects.active = bpy.context.scene.camera
bpy.ops.wm.save_as_mainfile(filepath=out)
sys.stdout.flush()
import os
os._exit(0)
"""


@pytest.fixture(scope="module")
def two_domains(tmp_path_factory):
    path = tmp_path_factory.mktemp("blend") / "two.blend"
    subprocess.run([sys.executable, "-c", _MAKE_BLEND, str(path), "2"], check=True, capture_output=True, timeout=120)
    return path


def test_two_smoke_domains_none_active_is_one_rule_naming_them(capsys, two_domains, tmp_path):
    # the operator refuses (state.resolve_domain); the CLI took the first one silently: now both refuse
    text = assert_refused(run(capsys, "export-volume", two_domains, "-o", tmp_path / "v.npz"),
                          r"2 smoke domains \('Domain0', 'Domain1'\) and none is the active object; pick one with "
                          r"--domain NAME")
    assert "Domain0" in text
    # with --domain the named one is read (here: its cache is not baked, which is said)
    assert_refused(run(capsys, "export-volume", two_domains, "--domain", "Domain1", "-o", tmp_path / "v.npz"),
                   r"cache directory .* (does not exist|has no baked)")


def test_a_missing_cache_is_blamed_not_the_bpy_install(capsys, tmp_path):
    # the plume without its cache, at another frame: Mantaflow aborted the reader on frame_set and the
    # sentence blamed `pip install bpy`; the cache is now checked before the frame is set
    import shutil
    from conftest import SAMPLES
    shutil.copy(os.path.join(SAMPLES, "plume", "plume.blend"), tmp_path / "plume.blend")
    assert_refused(run(capsys, "render", tmp_path / "plume.blend", "--frame", 39, "-o", tmp_path / "t.npy"),
                   r"The cache directory .*plume_cache' of 'Domain' does not exist")
    assert sorted(os.listdir(tmp_path)) == ["plume.blend"]


def test_a_refused_fit_prints_no_progress_line_first(capsys, scene):
    # fit() checks its arguments before it imports torch or reports progress
    for args in (["--bricks", "1000"], ["--neurons", "100000000"]):
        assert_refused(run(capsys, "fit", scene / "v.npz", "-o", scene / "m.npz", *args), r"bricks=1000|neurons=")
