"""The compiled kernels inside Blender: numba and llvmlite shipped as wheels in the extension's zip.

Two Blender sessions (the bpy module, tests/extension_session.py) run in a Python without
numba, their user folders in a temporary folder: the first installs this platform's zip
(built with Blender's tool, tools/build_extension.py), fits and renders; the second starts
from the saved preferences and renders again.  The split build of every platform is checked
with stand-in wheels (no download).
"""
import json
import os
import shutil
import subprocess
import sys
import zipfile

import pytest

from tests import extension_build
from tests.conftest import ROOT, SAMPLES
from tests.extension_build import build_extension, wheels

SESSION = os.path.join(ROOT, "tests", "extension_session.py")
FRAME = 38


def _session(python, request, tmp, name):
    req_path, res_path = str(tmp / f"{name}_request.json"), str(tmp / f"{name}_result.json")
    with open(req_path, "w") as f:
        json.dump(request, f)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "BLENDER_", "QNET_", "NUMBA_"))}
    env["BLENDER_USER_RESOURCES"] = str(tmp / "user")
    r = subprocess.run([python, SESSION, req_path, res_path], cwd=str(tmp), env=env, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0 and os.path.isfile(res_path), r.stdout[-3000:] + r.stderr[-3000:]
    with open(res_path) as f:
        return json.load(f)


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    if wheels.this_platform() is None or sys.platform != "linux":
        pytest.skip("the sessions read /proc; wheels are shipped for linux-x64, windows-x64 and macos-arm64")
    zip_path = extension_build.here_zip(tmp_path_factory)
    tmp = tmp_path_factory.mktemp("ext_sessions")
    python = extension_build.python_without_numba(tmp)
    shutil.copytree(os.path.join(SAMPLES, "plume"), tmp / "plume",
                    ignore=shutil.ignore_patterns("*.npy", "*.npz", "*.json", "*.exr"))
    (tmp / "repo").mkdir()
    request = {"zip": zip_path, "repo_dir": str(tmp / "repo"), "blend": str(tmp / "plume" / "plume.blend"),
               "frame": FRAME, "renders": 2, "size": [64, 48], "methods": ["BOTH"], "fit_seconds": 2.0}
    first = _session(python, dict(request, step="install"), tmp, "install")
    second = _session(python, dict(request, step="reuse"), tmp, "reuse")
    return first, second, python, tmp


def _under(path, folder):
    return os.path.commonpath([os.path.realpath(path), os.path.realpath(folder)]) == os.path.realpath(folder)


def test_installed_zip_renders_with_its_own_numba_offline(sessions):
    first, second, _, _ = sessions
    for res in (first, second):
        assert res["numba_before"] is False          # the session's Python has no numba of its own
        assert res["online_access"] is False          # nothing is downloaded: the wheels are in the zip
        assert res["enabled"]
        local = os.path.join(res["user_extensions"], ".local")
        assert res["numba_file"] and _under(res["numba_file"], local)
        # The render workers run the same wheels' llvmlite (mapped into their processes).
        assert res["worker_llvmlite"] and all(_under(p, local) for p in res["worker_llvmlite"])
        for r in res["renders"]:
            assert r["status"] == ["FINISHED"] and r["renderer"] == "pool"
            assert r["backends"] == {"dda": "numba", "qnet": "numba"} and r["fallback"] == {}
        n = res["renders"][0]["threads"]
        assert res["panel_lines"] == [f"DDA: numba ({n} worker process{'es' if n != 1 else ''})",
                                      f"Q-Net: numba ({n} worker process{'es' if n != 1 else ''})"]
    assert first["install"] == ["FINISHED"] and first["fit"] == ["FINISHED"]


def test_second_session_loads_the_kernels_from_the_user_folder(sessions):
    first, second, _, _ = sessions
    cache = first["cache_dir"]
    assert _under(cache, os.path.join(first["user_extensions"], ".user"))
    assert any(p.endswith(".nbi") for p in first["cache_files"]) and any(p.endswith(".nbc") for p in first["cache_files"])
    # Both kernels (the DDA's and Q-Net's) were compiled into it by the first render ...
    assert {p.split(os.sep)[0].split("_")[0] for p in first["cache_after_first"]} >= {"integrators", "proxy"}
    # ... and not into the installed extension's folder.
    assert first["cache_files_in_extension"] == [] and second["cache_files_in_extension"] == []
    # The second session compiled nothing: numba writes a cache file for every compilation.
    assert second["cache_dir"] == cache
    assert second["cache_after_first"] == first["cache_files"] and second["cache_files"] == first["cache_files"]


def test_one_render_pool_per_session_stopped_on_new_file_and_unregister(sessions):
    first, second, _, _ = sessions
    for res in (first, second):
        a, b = res["renders"]
        assert a["pids"] and a["pids"] == b["pids"]         # the second render reused the workers
        assert res["workers_alive_after_new_file"] == []
        assert res["children_at_end"] == []
    assert first["pids_before_disable"] and first["workers_alive_after_disable"] == []


def test_without_numba_the_render_says_numpy_fallback_and_why(sessions):
    """The core alone (no extension, so no wheels) in the Python without numba."""
    _, _, python, tmp = sessions
    code = ("import json, sys\n"
            "from qnet_addon import tasks\n"
            "from qnet_addon.io.camera import CameraSpec\n"
            "from qnet_addon.io.volume import Volume\n"
            "import numpy as np\n"
            "d = np.zeros((8, 8, 8), np.float32); d[2:6, 2:6, 2:6] = 1.0\n"
            "m = [[1, 0, 0, 4], [0, 1, 0, 4], [0, 0, 1, 30], [0, 0, 0, 1]]   # looking down -z at the cube\n"
            "cam = CameraSpec(matrix_world=m, lens=50.0, resolution_x=16, resolution_y=12)\n"
            "img, t, stats = tasks.render_images(cam, ['dda'], volume=Volume(d, np.eye(4)), workers=1)\n"
            "print(json.dumps(tasks.backend_lines({'backends': stats['backends'], 'fallback': stats['fallback'],\n"
            "                                      'threads': stats['threads'], 'renderer': stats['renderer']})))\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "QNET_", "NUMBA_"))}
    env["PYTHONPATH"] = ROOT
    r = subprocess.run([python, "-c", code], cwd=str(tmp), env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    lines = json.loads(r.stdout.strip().splitlines()[-1])
    assert lines == ["DDA: NumPy fallback: numba not importable: No module named 'numba'"]


def test_split_build_of_every_platform_with_blenders_tool(tmp_path):
    """`blender_ext.py build --split-platforms` + `validate` from the manifest's wheel list, with
    stand-in wheel files (no download): each zip holds exactly its own platform's wheels."""
    stand_in = tmp_path / "wheels"
    stand_in.mkdir()
    listed = wheels.manifest_wheels()
    assert {wheels.wheel_platform(w) for w in listed} == set(wheels.PLATFORMS)
    assert {(wheels.wheel_platform(w), wheels.wheel_python(w)) for w in listed} == \
        {(p, v) for p in wheels.PLATFORMS for v in wheels.PYTHONS}
    for w in listed:
        with zipfile.ZipFile(stand_in / os.path.basename(w), "w") as z:
            z.writestr("stand_in.txt", "not a real wheel")
    built = build_extension.build(out=str(tmp_path / "dist"), download=False, log=lambda *_: None,
                                  wheel_dir=str(stand_in))
    assert sorted(built) == sorted(wheels.PLATFORMS)
    for plat, path in built.items():
        assert os.path.basename(path) == f"qnet_optical_depth-{_version()}-{plat.replace('-', '_')}.zip"
        names = zipfile.ZipFile(path).namelist()
        held = [n for n in names if n.startswith("wheels/")]
        assert len(held) == len(wheels.PACKAGES) * len(wheels.PYTHONS)
        assert all(wheels.wheel_platform(n) == plat for n in held)
        manifest = zipfile.ZipFile(path).read("blender_manifest.toml").decode()
        assert f'platforms = ["{plat}"]' in manifest.split("[build.generated]")[1]


def _version():
    import tomllib
    with open(os.path.join(ROOT, "blender_manifest.toml"), "rb") as f:
        return tomllib.load(f)["version"]
