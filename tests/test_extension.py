"""The extension as users get it: built and validated by Blender's own
extension tool, installed from the .zip into a (temporary) local repository
of the bpy module, used (fit + render + turntable on the plume sample),
uninstalled, and checked to leave nothing behind."""
import ast
import glob
import json
import math
import multiprocessing
import os
import shutil
import subprocess
import sys
import threading
import zipfile

import pytest

from tests.conftest import ROOT, SAMPLES, child_processes

PKG_ID = "qnet_optical_depth"


def _ext_tool():
    import bpy
    path = os.path.join(bpy.utils.system_resource('SCRIPTS'), "addons_core", "bl_pkg", "cli", "blender_ext.py")
    assert os.path.isfile(path), "Blender's extension tool (bl_pkg/cli/blender_ext.py) is not in the bpy wheel"
    return path


def _run_tool(*args):
    # The tool runs under plain Python, as Blender's `blender --command extension ...` does.
    return subprocess.run([sys.executable, _ext_tool(), *args], capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def built_zip(tmp_path_factory):
    # This platform's zip, with its numba and llvmlite wheels (tools/build_extension.py --here).
    from tests import extension_build
    return extension_build.here_zip(tmp_path_factory)


def test_build_and_validate(built_zip):
    r = _run_tool("validate", built_zip)
    assert r.returncode == 0, r.stdout + r.stderr
    names = zipfile.ZipFile(built_zip).namelist()
    for need in ("blender_manifest.toml", "__init__.py", "operators/__init__.py", "ui/panel.py",
                 "qnet_addon/__init__.py", "qnet_addon/fitting/train.py", "qnet_addon/io/blend_child.py",
                 "qnet_addon/integrators/__init__.py", "qnet_addon/proxy/closed_form.py"):
        assert need in names
    for name in names:
        assert not name.startswith(("tests/", "samples/", "bench/", "report/", "docs/", ".git", ".venv/", "tools/"))
        # The speed-against-error report and its bench drivers are not shipped (they need samples/).
        assert "report" not in os.path.basename(name) and "bench" not in name
        assert "__pycache__" not in name and not name.endswith((".pyc", ".blend", ".bin", ".zip"))
        assert not name.startswith("wheels/") or name.endswith(".whl")
    # Nor does any shipped module import them (or the repository's samples and tests).
    for name in names:
        if name.endswith(".py"):
            tree = ast.parse(zipfile.ZipFile(built_zip).read(name).decode("utf-8"), name)
            for node in ast.walk(tree):
                mods = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                    [node.module or ""] if isinstance(node, ast.ImportFrom) else []
                for mod in mods:
                    parts = mod.split(".")
                    assert not {"bench", "report", "samples", "tests"} & set(parts), \
                        f"{name} (line {node.lineno}) imports {mod!r}, which is not shipped"
    manifest = zipfile.ZipFile(built_zip).read("blender_manifest.toml").decode()
    assert 'id = "qnet_optical_depth"' in manifest and 'blender_version_min = "4.2.0"' in manifest


def _child_pids():
    """(pid, command line) of this process's live children (conftest.child_processes, zombies left out)."""
    return [(pid, cmd) for pid, (state, cmd) in child_processes().items() if state != "Z"]


def _handler_counts(bpy):
    h = bpy.app.handlers
    return {n: len(getattr(h, n)) for n in dir(h) if not n.startswith("_") and isinstance(getattr(h, n), list)}


def _qnet_types(bpy):
    return sorted(n for n in dir(bpy.types) if n.startswith("QNET_"))


def test_install_use_uninstall_leaves_nothing(blender, built_zip, tmp_path):
    bpy = blender
    # The zip carries numba's wheels, which Blender installs into the user folder and removes on
    # uninstall. Numba loads parts of itself lazily (at its first compile); had this process first
    # imported it from the installed wheels, those parts would be gone for the tests after this one.
    # Here numba is the venv's, loaded in full before the install (tests/test_extension_wheels.py
    # checks, in child sessions without the venv's numba, that the installed wheels are what runs).
    import numba

    numba.njit(lambda x: x + 1)(1)
    repo_dir = tmp_path / "repo"
    repo_dir.mkdir()
    handlers_before = _handler_counts(bpy)
    path_before = list(sys.path)
    kids_before = set(_child_pids())
    assert _qnet_types(bpy) == [] and not hasattr(bpy.types.Scene, "qnet")

    assert bpy.ops.preferences.extension_repo_add(
        name="qnet_test", type='LOCAL', custom_directory=str(repo_dir), use_custom_directory=True) == {'FINISHED'}
    repos = bpy.context.preferences.extensions.repos
    repo_index = next(i for i, r in enumerate(repos) if r.name == "qnet_test")
    module = repos[repo_index].module
    try:
        assert bpy.ops.extensions.package_install_files(
            filepath=built_zip, repo=module, enable_on_install=True) == {'FINISHED'}
        addon = f"bl_ext.{module}.{PKG_ID}"
        assert addon in bpy.context.preferences.addons.keys()
        assert os.path.isfile(repo_dir / PKG_ID / "blender_manifest.toml")
        for op in ("fit", "render", "turntable", "cancel", "export_model", "import_model", "save_results",
                   "install_torch", "read_source"):
            assert hasattr(bpy.ops.qnet, op)
        assert "QNET_PT_main" in _qnet_types(bpy) and hasattr(bpy.types.Scene, "qnet")

        # Use it on a copy of the plume sample.
        dst = tmp_path / "plume"
        shutil.copytree(os.path.join(SAMPLES, "plume"), dst,
                        ignore=shutil.ignore_patterns("*.npy", "*.npz", "*.json", "*.exr"))
        bpy.ops.wm.open_mainfile(filepath=str(dst / "plume.blend"))
        assert addon in bpy.context.preferences.addons.keys()
        sc = bpy.context.scene
        sc.frame_set(38)
        sc.qnet.neurons = 32
        assert bpy.ops.qnet.fit(seconds=3.0) == {'FINISHED'}
        assert bpy.data.objects["Domain"].qnet.data
        assert bpy.ops.qnet.render(method='BOTH', width=32, height=24, filepath="//od_####.exr") == {'FINISHED'}
        assert (dst / "od_0038.exr").exists()
        for name in ("OD Q-Net", "OD DDA", "OD Error"):
            assert tuple(bpy.data.images[name].size) == (32, 24)
        out = tmp_path / "tt"
        assert bpy.ops.qnet.turntable(step=math.pi, axis='Y', directory=str(out), width=32, height=24) == {'FINISHED'}
        assert (out / "turntable_Y.csv").exists() and (out / "error_vs_angle_Y.png").exists()
        tt = json.loads(sc.qnet.last_turntable)
        assert tt["views"] == 2
        op_deps = sys.modules[f"{addon}.operators.op_deps"]
        jobs = sys.modules[f"{addon}.qnet_addon.jobs"]
        # Disable first: unregister must leave nothing behind while the files are still installed.
        assert bpy.ops.preferences.addon_disable(module=addon) == {'FINISHED'}
        assert _qnet_types(bpy) == [] and not hasattr(bpy.types.Scene, "qnet")
        assert not bpy.app.timers.is_registered(op_deps._poll_install) and jobs.all_jobs() == []
    finally:
        assert bpy.ops.extensions.package_uninstall(repo_index=repo_index, pkg_id=PKG_ID) == {'FINISHED'}
        bpy.ops.preferences.extension_repo_remove(index=repo_index)

    # Nothing left behind.
    assert f"bl_ext.{module}.{PKG_ID}" not in bpy.context.preferences.addons.keys()
    assert not (repo_dir / PKG_ID).exists()
    assert _qnet_types(bpy) == []
    for owner in (bpy.types.Scene, bpy.types.Object):
        assert not hasattr(owner, "qnet")
    with pytest.raises(KeyError):
        bpy.ops.qnet.fit.get_rna_type()
    assert _handler_counts(bpy) == handlers_before
    # (Blender itself may add its bundled site-packages; nothing of ours may stay.)
    assert [p for p in sys.path if p not in path_before and (str(tmp_path) in p or PKG_ID in p)] == []
    assert multiprocessing.active_children() == []
    assert set(_child_pids()) - kids_before == set()
    assert [t.name for t in threading.enumerate() if t.name.startswith("qnet-")] == []
    assert glob.glob(f"/dev/shm/qnet_{os.getpid():x}_*") == []
