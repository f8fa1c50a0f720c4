"""Shared test set-up.

* The repository root goes on ``sys.path`` so ``qnet_addon``, ``operators``
  and ``tests.reference`` import as in the CLI.
* ``blender`` resets the bpy module to an empty factory file before a test
  (MolecularNodes-style), so no test sees another's objects.
* A bpy-module process that evaluated a fluid modifier aborts in a C++
  destructor at interpreter exit ("can't clean grid cache").  After pytest has
  printed its summary and decided its exit status, ``pytest_unconfigure`` ends
  the process with exactly that status via ``os._exit``: a pass stays a pass,
  a failure stays a failure, and the abort never runs.
* Every test module is followed by a look at this process's children: a
  zombie a module left is reaped, and a child still alive some seconds after
  its module ended is named (pid, state, command line, module) in the
  summary.  The modules that start workers check their own leaks strictly
  (tests/test_pool.py, tests/test_distributed.py, tests/test_extension.py);
  this names what leaked from elsewhere instead of failing an innocent module.
"""
import glob
import os
import sys
import time

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

SAMPLES = os.path.join(ROOT, "samples")

_exit_status = {}
_outlived = []


def child_processes():
    """{pid: (state, command line)} of this process's children, less multiprocessing's resource tracker
    (one per process, started by the first spawned child, living until this process ends)."""
    me, out = os.getpid(), {}
    for stat in glob.glob("/proc/[0-9]*/stat"):
        try:
            with open(stat) as f:
                fields = f.read().rsplit(")", 1)[1].split()
            pid = int(stat.split("/")[2])
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
        except (OSError, ValueError, IndexError):
            continue
        if int(fields[1]) == me and "multiprocessing.resource_tracker" not in cmd:
            out[pid] = (fields[0], cmd)
    return out


@pytest.fixture(scope="module", autouse=True)
def _children_outliving_their_module(request):
    before = set(child_processes())
    yield
    import multiprocessing
    multiprocessing.active_children()           # reaps (through their owners) the ones multiprocessing started
    deadline = time.monotonic() + 10.0
    while True:
        left = {p: v for p, v in child_processes().items() if p not in before}
        for pid, (state, _) in left.items():
            if state == "Z":
                try:
                    os.waitpid(pid, os.WNOHANG)       # a zombie this module left: reap it
                except ChildProcessError:
                    pass
        left = {p: v for p, v in child_processes().items() if p not in before}
        if not left or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    for pid, (state, cmd) in left.items():
        _outlived.append(f"{request.node.nodeid}: pid {pid} ({state}) {cmd[:300]}")


def pytest_terminal_summary(terminalreporter):
    if _outlived:
        terminalreporter.section("child processes that outlived their test module")
        for line in _outlived:
            terminalreporter.write_line(line)


def pytest_sessionfinish(session, exitstatus):
    _exit_status["code"] = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    if "bpy" in sys.modules and "code" in _exit_status:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_exit_status["code"])


@pytest.fixture
def blender():
    """The bpy module with an empty scene, reset before each test."""
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy


@pytest.fixture
def samples_dir():
    return SAMPLES


@pytest.fixture
def toy_fit_volume(tmp_path):
    """A small smooth volume .npz (a 20^3 Gaussian with ripples) that an auto fit meets a
    3 % target on in well under a second: for the fit benchmarks' end-to-end tests."""
    import numpy as np

    from qnet_addon import Volume
    g = np.stack(np.meshgrid(*[np.arange(20.0)] * 3, indexing="ij"), -1)
    d = np.exp(-((g - 9.5) ** 2).sum(-1) / 18.0) * (1.0 + 0.3 * np.sin(g[..., 0]))
    d[d < 1e-3] = 0.0
    path = tmp_path / "v.npz"
    Volume(density=d.astype(np.float32), index_to_world=np.diag([0.1, 0.1, 0.1, 1.0])).save(str(path))
    return path
