"""Frame sequences on Dask (qnet_addon.distributed): a cluster run equals the serial run bit for bit,
survives a killed worker, reports a corrupt frame and completes the others, and resumes.

Every fit here has fixed units and bricks, an iteration cap and no target, so it is bit-for-bit
reproducible whatever the machine load (see fitting.train.fit's ``max_iter``); the chunking is
the same in the runs compared, so the warm starts are too."""
import contextlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import ROOT, SAMPLES

distributed = pytest.importorskip("distributed")
psutil = pytest.importorskip("psutil")

from qnet_addon.distributed import make_job, run_sequence, write_proxy_sequence  # noqa: E402
from qnet_addon.distributed.frame_task import IMAGES  # noqa: E402
from qnet_addon.distributed.plan import output_paths  # noqa: E402
from qnet_addon.io.mantaflow import domain_spec_from_cache  # noqa: E402

BLEND = os.path.join(SAMPLES, "seq32", "seq32.blend")
CACHE = os.path.join(SAMPLES, "seq32", "cache")
FRAMES = list(range(13, 19))                # a 6-frame sequence of the sample
FIT = dict(neurons=6, bricks=2, max_iter=8, seconds=120, seed=0)
RENDER = dict(resolution=[40, 30])


@pytest.fixture(scope="module")
def scene():
    from qnet_addon.io.blend import extract

    return extract(BLEND, frame=FRAMES[0])


@pytest.fixture(scope="module")
def job(scene):
    return make_job(scene["domain"], scene["camera"], FIT, RENDER)


@pytest.fixture(scope="module")
def serial(job, tmp_path_factory):
    """The reference: the same tasks and chunks, in this process."""
    out = str(tmp_path_factory.mktemp("serial"))
    doc = run_sequence(job, FRAMES, out, chunk=3, serial=True, quiet=True)
    return out, doc


@contextlib.contextmanager
def local_cluster(n):
    """A LocalCluster of ``n`` worker processes, kept as the runner keeps its own: with __main__ hidden
    for its whole life (its nannies, in this process, spawn a worker again after one died, and a bpy
    test before this one may have left a __main__ that a spawned child cannot run)."""
    from qnet_addon.pool import start_guard

    with start_guard("spawn"), distributed.LocalCluster(
            n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0", scheduler_port=0,
            silence_logs=50) as c:
        yield c


@pytest.fixture(scope="module")
def cluster():
    with local_cluster(2) as c:
        yield c


def _children():
    """This process's descendants, less Python's own resource tracker (one per process, started by the
    first spawned child and living until this process ends: not a leftover of a run)."""
    out = set()
    for p in psutil.Process().children(recursive=True):
        try:
            if "multiprocessing.resource_tracker" not in " ".join(p.cmdline()):
                out.add(p.pid)
        except psutil.Error:
            pass
    return out


def _same_frame(a_dir, b_dir, frame, render=True):
    """Two runs' files of one frame: the same EXR bytes, the same model weights (a model's metadata
    holds its fit's wall times, which differ)."""
    from qnet_addon.proxy import load_model

    pa, pb = output_paths(a_dir, frame, render), output_paths(b_dir, frame, render)
    for name in IMAGES if render else ():
        with open(pa[name], "rb") as fa, open(pb[name], "rb") as fb:
            assert fa.read() == fb.read(), f"frame {frame}: {name} differs"
    ma, mb = load_model(pa["model"]), load_model(pb["model"])
    assert len(ma.nets) == len(mb.nets)
    for x, y in zip(ma.nets, mb.nets):
        for k in ("W1", "b1", "w2", "b2", "lo", "hi"):
            assert np.array_equal(getattr(x, k), getattr(y, k)), f"frame {frame}: net {k} differs"


def test_a_local_cluster_run_equals_the_serial_run_bit_for_bit(job, serial, cluster, tmp_path):
    ref_dir, ref = serial
    out = str(tmp_path / "seq")
    with distributed.Client(cluster) as client:
        doc = run_sequence(job, FRAMES, out, chunk=3, client=client, quiet=True)
    assert [r["frame"] for r in doc["frames"]] == FRAMES
    assert all(r["status"] == "fitted" for r in doc["frames"]) and doc["complete"]
    assert doc["chunks"] == [[13, 14, 15], [16, 17, 18]] and doc["workers"] == 2
    # the chunks' first frames start cold, the others from the frame before
    assert [r["warm_started"] for r in doc["frames"]] == [False, True, True, False, True, True]
    for f in FRAMES:
        _same_frame(ref_dir, out, f)
    with open(os.path.join(out, "sequence.json"), encoding="utf-8") as fh:
        on_disk = json.load(fh)
    assert on_disk["frames"][0]["render"]["size"] == RENDER["resolution"]
    assert on_disk["frames"][0]["render"]["tau_mre_0.1"] == ref["frames"][0]["render"]["tau_mre_0.1"]
    # the frames' models as one proxy sequence, which `render --model` and Blender read
    from qnet_addon.proxy import ProxySequence, load_model

    seq = load_model(write_proxy_sequence(out, doc))
    assert isinstance(seq, ProxySequence) and seq.frames == FRAMES


def test_a_worker_killed_mid_task_has_its_task_rerun_and_every_frame_comes_out_right(job, serial, tmp_path,
                                                                                      monkeypatch):
    """The worker fitting frame 15 is killed (SIGKILL) in the middle of that task (tests/dask_faults.py holds
    it there on its first try): Dask reruns the task on the other worker, the run completes, every frame
    equals the serial run's, and nothing is left running."""
    import threading

    import tests.dask_faults as faults
    from qnet_addon.distributed import runner

    ref_dir, _ = serial
    out = str(tmp_path / "seq")
    marker = str(tmp_path / "held_by")
    held = make_job(job["domain"], job["camera"], FIT, RENDER, meta={"hold_frame": 15, "hold_marker": marker})
    monkeypatch.setattr(runner, "fit_frame", faults.fit_frame_holding)
    killed = []

    def kill_the_holder():
        while not os.path.exists(marker):           # the event: frame 15's task has started
            threading.Event().wait(0.05)
        with open(marker) as f:
            pid = int(f.read())
        os.kill(pid, signal.SIGKILL)
        killed.append(pid)

    import types

    fake = types.ModuleType("__main__")          # as after a bpy test evaluated Mantaflow
    fake.__file__ = "<manta_namespace>"
    monkeypatch.setitem(sys.modules, "__main__", fake)
    before = _children()
    with local_cluster(2) as cluster, distributed.Client(cluster) as client:
        killer = threading.Thread(target=kill_the_holder, daemon=True)
        killer.start()
        doc = run_sequence(held, FRAMES, out, chunk=3, client=client, quiet=True)
        killer.join(timeout=60)
        client.wait_for_workers(2, timeout=60)     # the nanny has started a new worker
    assert killed and [r["status"] for r in doc["frames"]] == ["fitted"] * len(FRAMES)
    row15 = next(r for r in doc["frames"] if r["frame"] == 15)
    assert not row15["worker"].endswith(f":{killed[0]}")    # fitted again, elsewhere
    for f in FRAMES:
        _same_frame(ref_dir, out, f)
    # the cluster closed: no worker, nanny or replacement worker is left
    left = [psutil.Process(p) for p in _children() - before if psutil.pid_exists(p)]
    gone, alive = psutil.wait_procs(left, timeout=10)
    assert not alive, f"processes left behind: {[p.cmdline() for p in alive]}"


def test_no_worker_process_outlives_the_embedded_local_cluster(job, tmp_path, monkeypatch):
    # whatever __main__ is: after a bpy test evaluated Mantaflow it is a module whose __file__ is
    # '<manta_namespace>', which spawned workers would try to run (and Blender's is no script either)
    import types

    fake = types.ModuleType("__main__")
    fake.__file__ = "<manta_namespace>"
    monkeypatch.setitem(sys.modules, "__main__", fake)
    before = _children()
    doc = run_sequence(job, FRAMES[:2], str(tmp_path / "seq"), workers=2, quiet=True)
    assert doc["workers"] == 2 and doc["chunks"] == [[13], [14]] and doc["complete"]
    left = _children() - before
    gone, alive = psutil.wait_procs([psutil.Process(p) for p in left if psutil.pid_exists(p)], timeout=10)
    assert not alive, f"processes left behind: {[p.cmdline() for p in alive]}"


@pytest.fixture
def broken_cache(tmp_path):
    """The sample's cache with frame 15's VDB overwritten by junk."""
    cache = tmp_path / "cache"
    shutil.copytree(CACHE, cache)
    with open(cache / "data" / "fluid_data_0015.vdb", "r+b") as f:
        f.seek(0)
        f.write(b"\x00junk" * 200)
    return str(cache)


def test_a_corrupt_frame_is_reported_and_the_good_frames_complete(scene, broken_cache, cluster, tmp_path, capsys):
    spec = domain_spec_from_cache(broken_cache).to_dict()
    job = make_job(spec, scene["camera"], FIT, RENDER)
    out = str(tmp_path / "seq")
    with distributed.Client(cluster) as client:
        doc = run_sequence(job, FRAMES, out, chunk=6, client=client, send_data=True)
    status = {r["frame"]: r["status"] for r in doc["frames"]}
    assert status == {13: "fitted", 14: "fitted", 15: "failed", 16: "fitted", 17: "fitted", 18: "fitted"}
    (bad,) = doc["failed"]
    assert bad["frame"] == 15 and "fluid_data_0015.vdb" in bad["error"] and "re-bake" in bad["error"]
    assert "frame 15 FAILED" in capsys.readouterr().err
    for f in (13, 14, 16, 17, 18):
        assert all(os.path.isfile(p) for p in output_paths(out, f).values())
    assert not any(os.path.exists(p) for p in output_paths(out, 15).values())
    # one chain: frame 16 starts from frame 14's model, the last one fitted
    assert [r.get("warm_started") for r in doc["frames"]] == [False, True, None, True, True, True]


def test_a_run_again_skips_the_frames_whose_outputs_match_their_inputs(job, serial, tmp_path):
    ref_dir, _ = serial
    out = str(tmp_path / "seq")
    shutil.copytree(ref_dir, out)
    runs = []
    doc = run_sequence(job, FRAMES, out, chunk=3, serial=True, quiet=True, on_result=runs.append)
    assert runs == [] and doc["skipped"] == FRAMES and doc["complete"]
    # one damaged output and one changed setting: only those frames are done again
    os.remove(output_paths(out, 14)["tau_dda"])
    with open(output_paths(out, 17)["relerr"], "r+b") as f:
        f.write(b"x")
    doc = run_sequence(job, FRAMES, out, chunk=3, serial=True, quiet=True, on_result=runs.append)
    assert sorted(r["frame"] for r in runs) == [14, 17] and doc["skipped"] == [13, 15, 16, 18]
    for f in FRAMES:                 # resumed from frame 13's and 16's models: the same as the reference
        _same_frame(ref_dir, out, f)
    other = make_job(job["domain"], job["camera"], {**FIT, "seed": 1}, RENDER)
    runs.clear()
    doc = run_sequence(other, FRAMES[:2], out, chunk=3, serial=True, quiet=True, on_result=runs.append)
    assert [r["frame"] for r in runs] == [13, 14] and doc["skipped"] == []


def _cli(*args, env=None):
    return subprocess.run([sys.executable, "-m", "qnet_addon", "sequence", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=600, env={**os.environ, **(env or {})})


def test_cli_runs_on_a_cluster_by_address_and_by_environment(cluster, serial, tmp_path):
    ref_dir, _ = serial
    common = ["--frames", "13-15", "--neurons", "6", "--bricks", "2", "--max-iter", "8", "--seconds", "120",
              "--resolution", "40x30", "--chunk", "3"]
    out = str(tmp_path / "a")
    r = _cli(BLEND, *common, "-o", out, "--scheduler", cluster.scheduler_address, "--send-data", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["executor"] == cluster.scheduler_address and doc["send_data"] and doc["complete"]
    assert "3/3 frames" in r.stderr
    for f in (13, 14, 15):
        _same_frame(ref_dir, out, f)
    out2 = str(tmp_path / "b")
    r = _cli(BLEND, *common, "-o", out2, env={"DASK_SCHEDULER_ADDRESS": cluster.scheduler_address})
    assert r.returncode == 0, r.stderr
    with open(os.path.join(out2, "sequence.json"), encoding="utf-8") as fh:
        assert json.load(fh)["executor"] == cluster.scheduler_address


@pytest.mark.parametrize("args, says", [
    (["--frames", "20-10"], "--frames takes FIRST-LAST"),
    (["--frames", "13-14", "--scheduler", "tcp://127.0.0.1:9"], "No Dask scheduler answers at 'tcp://127.0.0.1:9'"),
    (["--frames", "13-14", "--chunk", "0"], "--chunk must be a positive number"),
    (["--frames", "13-14", "--target-rmse", "0.1", "--target-fraction", "0.1"], "not both"),
    (["--frames", "13-14", "--scheduler", " "], "--scheduler is empty"),
])
def test_cli_refuses_bad_settings_in_one_sentence(args, says, tmp_path):
    r = _cli(BLEND, *args, "-o", str(tmp_path / "o"))
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and says in lines[0], r.stderr
    assert not os.path.exists(tmp_path / "o" / "sequence.json")


def test_cli_cache_folder_needs_a_camera_to_render(tmp_path):
    r = _cli(CACHE, "--frames", "13-14", "-o", str(tmp_path / "o"))
    assert r.returncode == 2 and "No camera" in r.stderr


def test_cli_exit_status_says_a_frame_failed(scene, broken_cache, tmp_path):
    cam = tmp_path / "camera.json"
    cam.write_text(json.dumps(scene["camera"]))
    r = _cli(broken_cache, "--frames", "14-16", "--camera-json", str(cam), "--neurons", "6", "--bricks", "2",
             "--max-iter", "8", "--resolution", "40x30", "--serial", "-o", str(tmp_path / "o"))
    assert r.returncode == 1
    assert "error: 1 of 3 frames failed (frame 15:" in r.stderr and "finished frames are skipped" in r.stderr


def _interrupt_after_the_first_frame(args, out):
    """Run the CLI, send it SIGINT when its first frame's files appear; (return code, stderr, its children)."""
    # A test runner started in the background (nohup, `cmd &` in a script, some CI runners) hands its
    # children SIGINT ignored, and Python keeps an inherited SIG_IGN: Ctrl-C would do nothing and the
    # run would end whole.  The CLI gets the disposition of a terminal's foreground job.
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    kids = []
    try:
        marker = output_paths(str(out), 13)["frame"]
        while not os.path.exists(marker):              # the event: a first frame is finished
            assert proc.poll() is None, proc.stderr.read()
            psutil.wait_procs([psutil.Process(proc.pid)], timeout=0.05)
        kids = psutil.Process(proc.pid).children(recursive=True)
        proc.send_signal(signal.SIGINT)
        err = proc.communicate(timeout=120)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, err, kids


def test_ctrl_c_keeps_the_finished_frames_leaves_no_process_and_the_next_run_goes_on(serial, tmp_path):
    ref_dir, _ = serial
    # One worker and all 12 frames of the sample: the eleven after the first are in one line, so the
    # interrupt lands mid-run unless the machine is so busy that all of them finish before the CLI sees
    # it (with the five of 13-18, a fresh-clone CI run on a busy 2-core machine did, three times in a
    # row).  Then (the run was whole; nothing to go on from) the same case again, at most three times.
    # Chunks of 3 from frame 13 are the reference's, so 13-18 must come out as the serial run's.
    for attempt in range(3):
        out = tmp_path / f"o{attempt}"
        args = [sys.executable, "-m", "qnet_addon", "sequence", BLEND, "--frames", "13-24", "--neurons", "6",
                "--bricks", "2", "--max-iter", "8", "--seconds", "120", "--resolution", "40x30", "--chunk", "3",
                "--workers", "1", "-o", str(out)]
        rc, err, kids = _interrupt_after_the_first_frame(args, out)
        gone, alive = psutil.wait_procs(kids, timeout=30)
        assert not alive, f"left behind: {[p.pid for p in alive]}"
        with open(out / "sequence.json", encoding="utf-8") as fh:
            done = [r["frame"] for r in json.load(fh)["frames"] if r["status"] == "fitted"]
        if len(done) < 12:
            break
    else:
        pytest.fail("every frame was finished before the CLI saw SIGINT, three times in a row")
    assert rc == 130, err
    assert "interrupted; the frames finished so far are in" in err
    assert 13 in done
    r = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    with open(out / "sequence.json", encoding="utf-8") as fh:
        doc = json.load(fh)
    assert doc["complete"] and set(done) <= set(doc["skipped"])
    for f in FRAMES:
        _same_frame(ref_dir, str(out), f)


def test_a_scheduler_with_no_workers_is_said_in_one_sentence(job, tmp_path, monkeypatch):
    from qnet_addon.distributed import SequenceError, runner

    monkeypatch.setattr(runner, "WAIT_FOR_WORKERS_S", 1.0)
    with local_cluster(0) as empty:
        with pytest.raises(SequenceError, match="has no workers; start some"):
            run_sequence(job, FRAMES[:1], str(tmp_path / "o"), scheduler=empty.scheduler_address, quiet=True)
    assert not os.path.exists(output_paths(str(tmp_path / "o"), FRAMES[0])["frame"])


def test_a_cluster_that_cannot_import_the_tasks_stops_the_run_in_one_sentence(job, cluster, tmp_path, monkeypatch):
    """The workers started before this module existed on the client's path, as a farm's nodes without
    the core installed would: every task fails to load, which is said once, not per frame."""
    from qnet_addon.distributed import SequenceError, runner

    folder = tmp_path / "only_here"
    folder.mkdir()
    (folder / "qnet_tasks_only_here.py").write_text("def fit_frame(*args):\n    raise AssertionError\n")
    monkeypatch.syspath_prepend(str(folder))
    import qnet_tasks_only_here

    monkeypatch.setattr(runner, "fit_frame", qnet_tasks_only_here.fit_frame)
    with distributed.Client(cluster) as client:
        with pytest.raises(SequenceError, match="cannot load the sequence's tasks .*need this core importable"):
            run_sequence(job, FRAMES[:2], str(tmp_path / "o"), client=client, quiet=True)
