"""The one child-process launcher (qnet_addon.procs): JSON lines both ways, the error the child
reported as its own class, cancel, timeout, a child killed by SIGKILL, and no orphans (checked with
``os.waitpid`` and ``/proc``); job folders a SIGKILLed parent left behind; and inside the bpy module,
one module name for the core after a fit and a pool render through the extension."""
import glob
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

import pytest

from qnet_addon import errors, procs
from qnet_addon.errors import (FitCancelled, JobCancelled, ProxyError, QNetError, WorkerDied, WorkerTimedOut,
                               is_cancel)
from tests.conftest import ROOT, SAMPLES

CHILD = "tests.procs_child"
WHAT, ADVICE = "The test child", "run the test again"


def run(do, **kw):
    """Run the test child on ``{"do": do, ...}``; returns (result or exception, pids it reported, progress)."""
    seen = []
    user_progress = kw.pop("progress", None)

    def progress(info):
        seen.append(info)
        if user_progress is not None:
            user_progress(info)

    request = {"do": do, **kw.pop("request", {})}
    try:
        out = procs.run(CHILD, request, WHAT, ADVICE, progress=progress, **kw)
    except BaseException as exc:  # noqa: BLE001 -- the tests look at it
        out = exc
    pids = [p["pid"] for p in seen if "pid" in p]
    return out, pids, seen


def reaped(pid):
    """The child ``pid`` has ended and been waited for: not our child any more, no /proc entry."""
    try:
        os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        return not os.path.exists(f"/proc/{pid}")
    return False


def gone(pid):
    """``pid`` (not necessarily our child) has ended: no /proc entry, or every thread a zombie (a
    killed process's main thread can be a zombie while its other threads still exit, holding its files)."""
    states = []
    for stat in glob.glob(f"/proc/{pid}/task/*/stat"):
        try:
            with open(stat) as f:
                states.append(f.read().rsplit(")", 1)[1].split()[0])
        except OSError:
            pass
    return all(s in ("Z", "X") for s in states)


def wait_until(predicate, limit=60.0):
    end = time.monotonic() + limit
    while not predicate():
        if time.monotonic() > end:
            return False
        time.sleep(0.05)
    return True


# ------------------------------------------------------------- the protocol

def test_progress_lines_in_order_then_the_result():
    out, pids, seen = run("count", request={"n": 5})
    assert out == {"sum": 10}
    assert [p["i"] for p in seen if "i" in p] == [0, 1, 2, 3, 4]
    assert len(pids) == 1 and reaped(pids[0])


def test_stray_output_of_the_child_goes_to_stderr_not_into_the_protocol():
    out, pids, _ = run("noise")
    assert out == "clean"
    assert reaped(pids[0])


def test_the_child_imports_the_core_from_its_parent_folder_and_the_extra_paths(tmp_path, monkeypatch):
    (tmp_path / "qnet_extra_probe.py").write_text("VALUE = 42\n")
    monkeypatch.setattr(procs, "EXTRA_PATHS", [str(tmp_path)])
    out, pids, _ = run("paths", request={})
    assert out == {"core": os.path.join(ROOT, "qnet_addon", "__init__.py"), "probe": 42}
    assert reaped(pids[0])


def test_a_reported_error_comes_back_as_its_class_and_sentence():
    sentence = "The proxy file is damaged; fit again."
    out, pids, _ = run("error", request={"sentence": sentence})
    assert type(out) is ProxyError and str(out) == sentence
    assert reaped(pids[0])
    out, pids, _ = run("bug")
    assert type(out) is QNetError
    assert str(out) == "The test child failed (RuntimeError: boom); please report this as a bug."
    assert reaped(pids[0])


def test_from_name_and_report_are_one_pair():
    for exc in (ProxyError("A."), FitCancelled("B."), MemoryError(), KeyboardInterrupt(), KeyError("k")):
        back = errors.from_name(*errors.report(exc, "The x", "free memory"))
        assert isinstance(back, QNetError) and "\n" not in str(back)
        assert is_cancel(back) == isinstance(exc, (FitCancelled, KeyboardInterrupt))
        if isinstance(exc, QNetError):
            assert type(back) is type(exc) and str(back) == str(exc)
    assert str(errors.from_name("MemoryError", "m")) == "m" and type(errors.from_name("os", "m")) is QNetError


# ------------------------------------------------------------- cancel, timeout, death

def test_cancel_reaches_the_child_which_stops_on_its_own():
    ev = threading.Event()
    out, pids, _ = run("wait_cancel", cancel=ev, progress=lambda info: ev.set())
    assert type(out) is FitCancelled and is_cancel(out)
    assert reaped(pids[0])


def test_a_child_that_ignores_cancel_is_killed_after_the_grace_period():
    started = threading.Event()          # cancel only once the child runs: on a loaded machine a
    out, pids, _ = run("ignore_cancel", cancel=started.is_set, progress=lambda info: started.set(),
                       grace=0.2)        # cancel before its start would leave no pid to check
    assert type(out) is JobCancelled and str(out) == "The test child was cancelled; nothing was returned."
    assert reaped(pids[0])


def test_a_child_past_its_timeout_is_killed():
    out, pids, _ = run("sleep", timeout=0.5)
    assert type(out) is WorkerTimedOut
    assert str(out) == "The test child took longer than 0.5 s and was stopped; run the test again."
    assert reaped(pids[0])


def test_a_child_killed_with_sigkill_is_worker_died():
    out, pids, _ = run("sigkill")
    assert type(out) is WorkerDied
    assert str(out) == "The test child died (exit code -9); run the test again."
    assert reaped(pids[0])


def test_a_child_that_exits_without_a_result_names_its_last_words():
    out, pids, _ = run("exit")
    assert type(out) is WorkerDied
    assert str(out) == "The test child died (exit code 3: last words); run the test again."
    assert reaped(pids[0])


def test_an_interrupted_caller_still_reaps_the_child():
    def progress(info):
        raise KeyboardInterrupt
    out, pids, _ = run("sleep", progress=progress)
    assert isinstance(out, KeyboardInterrupt)
    assert reaped(pids[0])


def test_one_cancel_rule():
    ev = threading.Event()
    test = errors.cancel_test(ev)
    assert not test()
    ev.set()
    assert test() and errors.cancel_test(lambda: 1)() and not errors.cancel_test(None)()
    with pytest.raises(QNetError, match="cancel is a int; pass a callable or a threading.Event."):
        errors.cancel_test(3)


# ------------------------------------------------------------- what a dead parent leaves

_FIT_PARENT = """
import os, sys, threading
sys.path.insert(0, {root!r})
import numpy as np
from qnet_addon import tasks
from qnet_addon.io.volume import Volume
vol = Volume(np.random.default_rng(0).random((12, 12, 12), dtype=np.float32), np.eye(4),
             {{"domain": "Test", "frame": 1}})
said = []
def progress(info):
    if not said:
        said.append(1)
        print("FITTING", flush=True)
tasks.fit_in_process(vol, {{"seconds": 120.0, "neurons": 8}}, progress, threading.Event())
"""


def _start_fit_parent():
    parent = subprocess.Popen([sys.executable, "-c", _FIT_PARENT.format(root=ROOT)], stdout=subprocess.PIPE,
                              text=True, start_new_session=True)
    assert parent.stdout.readline().strip() == "FITTING"
    dirs = glob.glob(os.path.join(tempfile.gettempdir(), f"qnet_fit_{parent.pid}_*"))
    workers = [pid for pid in _pids() if _ppid(pid) == parent.pid and b"qnet_addon.fitting.worker" in _cmd(pid)]
    assert len(dirs) == 1 and len(workers) == 1
    return parent, dirs[0], workers[0]


def _pids():
    return [int(p.split("/")[2]) for p in glob.glob("/proc/[0-9]*")]


def _ppid(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[1])
    except OSError:
        return None


def _cmd(pid):
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read()
    except OSError:
        return b""


def test_a_fit_worker_whose_parent_was_sigkilled_removes_its_job_folder():
    parent, job, worker = _start_fit_parent()
    try:
        assert os.path.isfile(os.path.join(job, "volume.npz"))
        os.kill(parent.pid, signal.SIGKILL)
        assert parent.wait() == -signal.SIGKILL
        assert wait_until(lambda: gone(worker)), "the orphaned fit worker did not stop"
        assert not os.path.exists(job)
    finally:
        parent.stdout.close()
        if not gone(worker):                            # (only when the test failed)
            os.kill(worker, signal.SIGKILL)


def test_the_next_fit_removes_what_a_sigkilled_parent_and_worker_left():
    parent, job, worker = _start_fit_parent()
    os.killpg(parent.pid, signal.SIGKILL)               # the parent and its worker together
    assert parent.wait() == -signal.SIGKILL
    parent.stdout.close()
    assert wait_until(lambda: gone(worker))
    assert os.path.isdir(job)                           # nobody was left to clean up
    with procs.job_dir("qnet_fit_") as mine:
        assert not os.path.exists(job)
        with procs.job_dir("qnet_fit_") as other:       # a live job's folder is never swept
            assert os.path.isdir(mine) and other != mine
    assert not os.path.exists(mine) and not os.path.exists(other)


# ------------------------------------------------------------- one module name inside Blender

_BLENDER_SESSION = """
import importlib.util, json, os, sys
root, blend = sys.argv[1], sys.argv[2]
import bpy
spec = importlib.util.spec_from_file_location("qnet_optical_depth", os.path.join(root, "__init__.py"),
                                              submodule_search_locations=[root])
ext = importlib.util.module_from_spec(spec)
sys.modules["qnet_optical_depth"] = ext
spec.loader.exec_module(ext)
ext.register()
bpy.ops.wm.open_mainfile(filepath=blend)
sc = bpy.context.scene
sc.frame_set(38)
sc.qnet.neurons = 8
ok = [bpy.ops.qnet.fit(seconds=1.0), bpy.ops.qnet.render(method='BOTH', width=16, height=12)]
sub = "qnet_optical_depth.qnet_addon.pool" in sys.modules
renderer = json.loads(sc.qnet.last_render)["renderer"]
top = sorted(n for n in sys.modules if n == "qnet_addon" or n.startswith("qnet_addon."))
ext.unregister()
print("RESULT", json.dumps({"ok": [sorted(r) for r in ok], "top": top, "renderer": renderer, "sub": sub,
                            "path": [p for p in sys.path if p == root]}), flush=True)
os._exit(0)
"""


def test_inside_blender_the_core_has_one_module_name(tmp_path):
    """After a fit and a pool render through the extension, the bpy process holds the core only as the
    extension's subpackage: the workers alone import top-level ``qnet_addon``."""
    dst = tmp_path / "plume"
    shutil.copytree(os.path.join(SAMPLES, "plume"), dst,
                    ignore=shutil.ignore_patterns("*.npy", "*.npz", "*.json", "*.exr"))
    script = tmp_path / "session.py"
    script.write_text(_BLENDER_SESSION)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([sys.executable, str(script), ROOT, str(dst / "plume.blend")], cwd=str(tmp_path),
                          env=env, capture_output=True, text=True, timeout=300)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stderr[-3000:]
    result = json.loads(lines[0][len("RESULT "):])
    assert result["ok"] == [["FINISHED"], ["FINISHED"]]
    assert result["renderer"] == "pool" and result["sub"]
    assert result["top"] == []
    assert result["path"] == []


def test_numba_kernels_are_cached_apart_per_module_name():
    """numba's cache names the module it imports on load; a kernel cached by the workers (top-level
    ``qnet_addon``) must not be loaded by Blender's process, which knows the core by another name."""
    from qnet_addon import jit

    blender_name = "bl_ext.user_default.qnet_optical_depth.qnet_addon.integrators.dda"
    assert jit.name_tag("qnet_addon.integrators.dda") == "" and jit.name_tag("qnet_addon") == ""
    assert jit.name_tag(blender_name).startswith("_n") and jit.name_tag(blender_name) != jit.name_tag("a.b")

    def kernel(x):
        return x + 1

    tagged = jit.cached_njit(blender_name)(cache=False)(kernel)
    assert tagged.py_func.__qualname__.endswith(jit.name_tag(blender_name)) and tagged(1) == 2
