"""The extension's zip for this machine, built once per test session, and a Python without numba.

``here_zip``: ``tools/build_extension.py --here`` (this platform and Python; the pinned
wheels are fetched from PyPI the first time, into the checkout's ``wheels/``).

``python_without_numba``: a virtual environment whose site-packages mirrors the venv's
(symlinks) except numba and llvmlite, like Blender's own Python (NumPy, no numba).  Worker
processes started from it (render pool, fit worker) have no numba either: whatever numba runs
there came from the installed extension's wheels.
"""
import os
import subprocess
import sys

from tests.conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, "tools"))
import build_extension  # noqa: E402
import fetch_wheels as wheels  # noqa: E402  (a module named "wheels" would clash with the wheels/ folder)

sys.path.remove(os.path.join(ROOT, "tools"))

HIDDEN = ("numba", "llvmlite")
_BUILT = {}


def here_zip(tmp_path_factory):
    """Path of the zip for this platform and Python (built and validated with Blender's tool)."""
    if "zip" not in _BUILT:
        out = tmp_path_factory.mktemp("ext_build")
        built = build_extension.build([wheels.this_platform()], [wheels.this_python()], str(out), log=lambda *_: None)
        _BUILT["zip"] = built[wheels.this_platform()]
    return _BUILT["zip"]


def _site_packages():
    import numpy

    return os.path.dirname(os.path.dirname(os.path.abspath(numpy.__file__)))


def python_without_numba(folder):
    """Path of a Python interpreter that has this venv's packages but numba and llvmlite."""
    env = os.path.join(str(folder), "env")
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", env], check=True, capture_output=True)
    ver = f"python{sys.version_info[0]}.{sys.version_info[1]}"
    site = os.path.join(env, "lib", ver, "site-packages")
    src = _site_packages()
    for name in os.listdir(src):
        if name.lower().startswith(HIDDEN):
            continue
        dst = os.path.join(site, name)
        if not os.path.exists(dst):
            os.symlink(os.path.join(src, name), dst)
    return os.path.join(env, "bin", "python")
