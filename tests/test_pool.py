"""The multiprocessing render pool: bit-exact images, schedules, start methods,
bpy-free spawn, cancel, dead workers, worker errors and no leaks."""
import math
import os
import subprocess
import sys
import threading
import multiprocessing

import numpy as np
import pytest

from qnet_addon import pool
from qnet_addon.io.camera import CameraError, CameraSpec
from qnet_addon.errors import QNetError, VolumeError
from qnet_addon.render import render_dda
from tests.conftest import child_processes
from tests.proxies import two_brick_proxy
from qnet_addon.io.volume import Volume

# Top-level (tests/ is on sys.path under pytest), so that spawned workers import the same module by name.
import pool_faults
from pool_faults import CRASH, ERROR, HOLD, NONE, ReleasingCancel, kill_one_held

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ---------------------------------------------------------------- fixtures

def _look_at(pos, target):
    pos, target = np.asarray(pos, float), np.asarray(target, float)
    back = pos - target
    back /= np.linalg.norm(back)
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, up, back, pos
    return m


@pytest.fixture(scope="module")
def volume():
    rng = np.random.default_rng(7)
    shape = (22, 18, 26)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    c = (np.array(shape) - 1) / 2
    r2 = (((idx - c) / (np.array(shape) / 2.6)) ** 2).sum(-1)
    dens = (np.exp(-2.0 * r2) * (0.6 + 0.4 * rng.random(shape))).astype(np.float32)
    dens[dens < 0.05] = 0.0
    ang = 0.4
    rot = np.array([[math.cos(ang), -math.sin(ang), 0], [math.sin(ang), math.cos(ang), 0], [0, 0, 1]])
    m = np.eye(4)
    m[:3, :3] = rot * 0.07
    m[:3, 3] = [-0.8, -0.6, -0.9]
    return Volume(dens, m)


@pytest.fixture(scope="module")
def camera():
    return CameraSpec(matrix_world=_look_at([3.2, -2.5, 1.4], [0.0, 0.0, 0.0]), lens=40.0,
                      resolution_x=37, resolution_y=23, clip_start=0.1, clip_end=100.0)


@pytest.fixture(scope="module")
def proxy(volume):
    """Two bricks of random sigmoid MLPs over the volume's index box."""
    return two_brick_proxy(volume, hidden=12, seed=3)


@pytest.fixture
def faults(tmp_path):
    """``faults(start_method)``: switches for what the workers' chunks do (see tests/pool_faults.py)."""
    made = {}

    def make(start_method="fork"):
        if start_method not in made:
            made[start_method] = pool_faults.Faults(start_method, tmp_path / f"held_{start_method}")
        return made[start_method]

    return make


def _our_segments():
    return {n for n in os.listdir("/dev/shm") if n.startswith(f"{pool.SHM_PREFIX}{os.getpid():x}_")}


@pytest.fixture(autouse=True)
def no_leaks():
    """Every test: no worker process and no shared memory segment outlives the render."""
    before, kids = _our_segments(), set(child_processes())
    yield
    assert multiprocessing.active_children() == []
    new = {pid: v for pid, v in child_processes().items() if pid not in kids}
    assert new == {}, f"processes this test started are still there: {new}"
    assert _our_segments() - before == set()


# ---------------------------------------------------------------- rays_for_pixels

@pytest.mark.parametrize("kind", ["persp", "ortho_shift", "vertical_aspect"])
def test_rays_for_pixels_equal_rays_slices_bit_for_bit(camera, kind):
    d = camera.to_dict()
    if kind == "ortho_shift":
        d.update(type="ORTHO", ortho_scale=2.5, shift_x=0.21, clip_start=0.3)
    elif kind == "vertical_aspect":
        d.update(sensor_fit="VERTICAL", shift_y=-0.17, lens=17.3, pixel_aspect_y=1.3)
    cam = CameraSpec.from_dict(d)
    rng = np.random.default_rng(0)
    for size in [None, (1, 1), (7, 5), (333, 97)]:
        full = [a.reshape(-1, *a.shape[2:]) for a in cam.rays(*(size or ()))]
        n = full[2].size
        ranges = [(0, n), (0, 1), (n - 1, n), (n // 2, n // 2)] + \
            [tuple(sorted(rng.integers(0, n + 1, 2).tolist())) for _ in range(5)]
        for s, e in ranges:
            part = cam.rays_for_pixels(s, e, *(size or ()))
            for a, b in zip(part, full):
                assert a.shape == b[s:e].shape
                assert np.array_equal(a, b[s:e])


def test_rays_for_pixels_rejects_bad_ranges(camera):
    n = 37 * 23
    for s, e in [(-1, 3), (5, 4), (0, n + 1), (0.5, 3)]:
        with pytest.raises(CameraError):
            camera.rays_for_pixels(s, e)


# ---------------------------------------------------------------- images

@pytest.mark.parametrize("interpolation", ["nearest", "trilinear"])
def test_dda_equals_render_dda_for_every_schedule_and_chunk(volume, camera, interpolation):
    ref, info = render_dda(volume, camera, interpolation, 1.7)
    assert info["rays_hit"] > 50 and (ref == 0).any()  # the volume covers part of the frame
    for schedule, chunk, workers in [("static", 4096, 2), ("dynamic", 97, 2), ("static", 50, 3),
                                     ("dynamic", 1, 2)]:
        r = pool.render(camera, "dda", volume=volume, interpolation=interpolation, density_multiplier=1.7,
                        workers=workers, schedule=schedule, chunk=chunk, start_method="fork")
        assert r.images["dda"].shape == (23, 37) and r.images["dda"].dtype == np.float64
        assert np.array_equal(r.images["dda"], ref), (schedule, chunk)
        assert r.stats["rays"] == 37 * 23
        assert r.stats["rays_hit"] == info["rays_hit"]
        assert r.stats["voxel_steps"] == info["voxel_steps"]
        assert sum(r.stats["pixels_per_worker"]) == 37 * 23
        assert sum(r.stats["chunks_per_worker"]) == r.stats["chunks"]


def test_static_blocks_are_equal_and_contiguous(volume, camera):
    r = pool.render(camera, "dda", volume=volume, workers=3, schedule="static", chunk=100, start_method="fork")
    n = 37 * 23
    assert r.stats["pixels_per_worker"] == [(w + 1) * n // 3 - w * n // 3 for w in range(3)]
    assert r.workers == 3


def test_qnet_identical_across_schedules_chunks_and_workers(volume, camera, proxy):
    ref = pool.qnet_reference(proxy, camera, density_multiplier=0.8)
    # ... and the same numbers as one whole-image call up to rounding (see pool's docstring).
    o, d, _, _ = camera.rays()
    whole = proxy.optical_depth(o, d, 0.8)
    np.testing.assert_allclose(ref, whole, rtol=1e-12, atol=1e-12)
    assert np.count_nonzero(ref) > 50
    for schedule, chunk, workers in [("static", 4096, 2), ("dynamic", 100, 2), ("static", 333, 3),
                                     ("dynamic", 1000, 3), ("dynamic", 7, 2)]:
        r = pool.render(camera, "qnet", proxy=proxy, density_multiplier=0.8, workers=workers,
                        schedule=schedule, chunk=chunk, start_method="fork")
        assert np.array_equal(r.images["qnet"], ref), (schedule, chunk, workers)
        assert r.stats["rays_hit"] is None


def test_both_methods_in_one_pass(volume, camera, proxy):
    r = pool.render(camera, "both", volume=volume, proxy=proxy, interpolation="nearest",
                    resolution=(41, 19), workers=2, chunk=64, start_method="fork")
    assert set(r.images) == {"dda", "qnet"} and r.methods == ("dda", "qnet")
    assert np.array_equal(r.images["dda"], render_dda(volume, camera, "nearest", resolution=(41, 19))[0])
    assert np.array_equal(r.images["qnet"], pool.qnet_reference(proxy, camera, resolution=(41, 19)))
    assert set(r.timings["method_s"]) == {"dda", "qnet"}
    for key in ("wall_s", "setup_s", "render_s", "rays_s"):
        assert r.timings[key] >= 0.0
    assert len(r.timings["worker_busy_s"]) == 2


@pytest.mark.parametrize("size", [(1, 1), (1, 7), (7, 1), (5, 3)])
def test_tiny_and_odd_images_with_chunk_larger_than_the_image(size):
    vol = Volume(np.ones((3, 3, 3), np.float32), np.eye(4))
    cam = CameraSpec(matrix_world=_look_at([1.0, -6.0, 1.0], [1.0, 1.0, 1.0]), lens=200.0)
    ref = render_dda(vol, cam, "trilinear", resolution=size)[0]
    assert ref.min() > 0  # every pixel sees the cube
    r = pool.render(cam, "dda", volume=vol, resolution=size, workers=4, chunk=10_000, start_method="fork")
    assert r.workers == 1 and r.stats["chunks"] == 1  # never more workers than chunks
    assert np.array_equal(r.images["dda"], ref)
    r = pool.render(cam, "dda", volume=vol, resolution=size, workers=4, chunk=2, start_method="fork",
                    schedule="static")
    assert r.workers == min(4, -(-size[0] * size[1] // 2))
    assert np.array_equal(r.images["dda"], ref)


def test_spawn_start_method(volume, camera, proxy):
    r = pool.render(camera, "both", volume=volume, proxy=proxy, workers=2, chunk=128, start_method="spawn")
    assert r.start_method == "spawn"
    assert np.array_equal(r.images["dda"], render_dda(volume, camera, "trilinear")[0])
    assert np.array_equal(r.images["qnet"], pool.qnet_reference(proxy, camera))


def test_progress_reports_pixels_up_to_the_total(volume, camera):
    calls = []
    r = pool.render(camera, "dda", volume=volume, workers=2, chunk=50, start_method="fork",
                    progress=lambda done, total: calls.append((done, total)))
    n = 37 * 23
    assert calls and calls[-1] == (n, n)
    assert all(t == n for _, t in calls)
    dones = [d for d, _ in calls]
    assert dones == sorted(dones) and 0 <= dones[0]
    assert r.images["dda"].shape == (23, 37)


def test_progress_is_called_while_workers_are_busy(volume, camera, faults):
    """Progress keeps coming while the workers are mid-chunk, not only when they are done."""
    f = faults()
    f.arm(HOLD)
    calls = []

    def progress(done, total):
        calls.append((done, bool(f.released.value), bool(f.held())))
        if sum(1 for _, released, held in calls if held and not released) >= 5:
            f.release()

    r = pool.render(camera, "dda", volume=volume, workers=2, chunk=64, progress=progress, **f.pool_options())
    n = 37 * 23
    assert r.workers == 2 and np.array_equal(r.images["dda"], render_dda(volume, camera, "trilinear")[0])
    busy = [done for done, released, held in calls if held and not released]
    assert len(busy) >= 5 and max(busy) < n          # five reports while a worker was held mid-render
    assert calls[-1][0] == n                          # and the final one
    assert f.expired.value == 0


# ---------------------------------------------------------------- bpy-free spawn

_FAKE_INIT = '''
import sys
# Stands in for the Blender extension's __init__, which imports bpy: importing it
# anywhere but in the "Blender" parent process is a failure.
if "fake_blender_marker" not in sys.modules:
    raise ImportError("bpy")
'''

_MAIN_SCRIPT = '''
import os, sys, types
if __name__ != "__main__":
    raise RuntimeError("the user's script was re-imported in a worker")
sys.modules["fake_blender_marker"] = types.ModuleType("fake_blender_marker")
sys.path.insert(0, {tmp!r})
import numpy as np
from fakeext.qnet_addon import pool
from fakeext.qnet_addon.io.volume import Volume
from fakeext.qnet_addon.io.camera import CameraSpec
from fakeext.qnet_addon.render import render_dda
assert "qnet_addon" not in sys.modules
vol = Volume(np.ones((3, 3, 3), np.float32), np.eye(4))
m = np.eye(4); m[:3, 3] = (1.0, 1.0, 8.0)
cam = CameraSpec(matrix_world=m, lens=120.0, resolution_x=9, resolution_y=7)
r = pool.render(cam, "dda", volume=vol, workers=2, chunk=16, start_method="spawn")
assert pool.render.__module__ == "fakeext.qnet_addon.pool"
assert np.array_equal(r.images["dda"], render_dda(vol, cam, "trilinear")[0])
assert r.images["dda"].max() > 0
assert r.workers == 2
# Only the workers import the top-level name; this process knows the core as fakeext.qnet_addon alone.
assert [n for n in sys.modules if n == "qnet_addon" or n.startswith("qnet_addon.")] == []
print("POOL-OK", pool.__file__)
'''


def test_spawn_workers_never_import_the_extension_package_or_main(tmp_path):
    pkg = tmp_path / "fakeext"
    pkg.mkdir()
    (pkg / "__init__.py").write_text(_FAKE_INIT)
    os.symlink(os.path.join(ROOT, "qnet_addon"), pkg / "qnet_addon")
    script = tmp_path / "user_script.py"
    script.write_text(_MAIN_SCRIPT.format(tmp=str(tmp_path)))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([sys.executable, str(script)], cwd=str(tmp_path), env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "POOL-OK" in proc.stdout
    assert os.path.join("fakeext", "qnet_addon", "pool.py") in proc.stdout
    assert "Traceback" not in proc.stderr


# ---------------------------------------------------------------- cancel, death, errors

def test_cancel_from_an_event_stops_the_workers(volume, camera, faults):
    """The workers are held mid-render until the pool sees the cancel: it took effect before
    the work could finish, and the workers stopped (no process or segment outlives the call)."""
    f = faults()
    f.arm(HOLD)
    ev = ReleasingCancel(threading.Event(), f)
    with pytest.raises(pool.RenderCancelled, match="cancelled"):
        pool.render(camera, "dda", volume=volume, workers=2, chunk=64, cancel=ev,
                    progress=lambda d, t: f.held() and ev.set(), **f.pool_options())
    assert f.held() and f.released.value and f.expired.value == 0


def test_cancel_callable_before_start_and_mid_render(volume, camera, faults):
    with pytest.raises(pool.RenderCancelled):
        pool.render(camera, "dda", volume=volume, start_method="fork", cancel=lambda: True)
    f = faults()
    f.arm(HOLD)
    state = {"n": 0}

    def cancel():
        state["n"] += 1
        if state["n"] > 3 and f.held():            # polled several times, and a worker is mid-chunk
            f.release()
            return True
        return False

    with pytest.raises(pool.RenderCancelled):
        pool.render(camera, "dda", volume=volume, workers=2, chunk=5, cancel=cancel, **f.pool_options())
    assert state["n"] > 3 and f.expired.value == 0


@pytest.mark.parametrize("start_method", ["fork", "spawn"])
def test_killed_worker_is_detected_and_the_others_stopped(volume, camera, faults, start_method):
    """One worker is killed mid-chunk while the other is held: the death is reported while the
    other is still held (its hold never runs out), and the other is stopped."""
    f = faults(start_method)
    f.arm(HOLD)
    sent = []
    killer = kill_one_held(f, sent)
    with pytest.raises(pool.WorkerDied) as err:
        pool.render(camera, "dda", volume=volume, workers=2, chunk=64, **f.pool_options())
    killer.join(60)
    assert str(err.value) == ("A render worker died (exit code -9); no image was produced — try again, "
                              "or use fewer workers.")
    assert isinstance(err.value, QNetError)
    assert sent and f.expired.value == 0


def test_worker_errors_come_back_as_one_sentence(volume, camera, faults):
    f = faults()
    f.arm(ERROR)
    with pytest.raises(QNetError) as err:
        pool.render(camera, "dda", volume=volume, workers=2, chunk=64, **f.pool_options())
    assert str(err.value) == pool_faults.ERROR_TEXT
    f.arm(CRASH)
    with pytest.raises(QNetError) as err:
        pool.render(camera, "dda", volume=volume, workers=2, chunk=64, **f.pool_options())
    text = str(err.value)
    assert text.startswith("A render worker failed (RuntimeError: boom)") and "\n" not in text
    assert "Traceback" not in text


def test_worker_init_runs_in_every_worker_and_its_failure_is_one_sentence(volume, camera, tmp_path):
    ref = render_dda(volume, camera, "trilinear")[0]
    for start_method in ("fork", "spawn"):
        with pool.RenderPool(workers=2, start_method=start_method, worker_init="pool_faults:touch_pid",
                             worker_init_args=(str(tmp_path / start_method),)) as rp:
            assert np.array_equal(rp.render(camera, "dda", volume=volume, chunk=64).images["dda"], ref)
            assert sorted(int(n) for n in os.listdir(tmp_path / start_method)) == sorted(rp.pids())
        with pool.RenderPool(workers=2, start_method=start_method, worker_init=pool_faults.fail_init,
                             worker_init_args=("no plug-in",)) as rp:
            for _ in range(2):                     # every render on that pool says so, and the pool stays up
                with pytest.raises(QNetError) as err:
                    rp.render(camera, "dda", volume=volume, chunk=64)
                assert str(err.value) == ("The render pool's worker_init pool_faults.fail_init failed in a "
                                          "worker (ValueError: no plug-in); fix it or start the pool without it.")
    for bad, match in ((42, "a int"), ("no_colon", "'module:function'"), (lambda: None, "module-level")):
        with pytest.raises(QNetError, match=match) as err:
            pool.RenderPool(workers=1, start_method="spawn", worker_init=bad)
        assert "\n" not in str(err.value) and str(err.value).endswith(".")
    with pytest.raises(QNetError, match="tuple"):
        pool.render(camera, "dda", volume=volume, worker_init=pool_faults.fail_init, worker_init_args="x")


def test_bad_inputs_are_one_sentence_errors(volume, camera, proxy):
    bad = volume.density.copy()
    bad[3, 3, 3] = np.nan
    with pytest.raises(VolumeError, match="NaN"):
        pool.render(camera, "dda", volume=Volume(bad, volume.index_to_world), start_method="fork")
    cases = [
        dict(methods="voxels", volume=volume),
        dict(methods="dda"),
        dict(methods="qnet", volume=volume),
        dict(methods="dda", volume=volume, schedule="guided"),
        dict(methods="dda", volume=volume, chunk=0),
        dict(methods="dda", volume=volume, workers=0),
        dict(methods="dda", volume=volume, start_method="threads"),
        dict(methods="dda", volume=volume, interpolation="cubic"),
        dict(methods="dda", volume=volume, resolution=(0, 5)),
        dict(methods="dda", volume=volume, density_multiplier=float("nan")),
    ]
    for kw in cases:
        with pytest.raises(QNetError) as err:
            pool.render(camera, **kw)
        assert "\n" not in str(err.value) and str(err.value).endswith(".")


# ---------------------------------------------------------------- persistent pool

def test_render_pool_reuses_its_workers_through_cancel_errors_and_death(volume, camera, proxy, faults):
    ref = render_dda(volume, camera, "trilinear")[0]
    qref = pool.qnet_reference(proxy, camera)
    f = faults()
    with pool.RenderPool(workers=2, **f.pool_options()) as rp:
        assert not rp.running
        a = rp.render(camera, "dda", volume=volume, chunk=64)
        pids = rp.pids()
        assert rp.running and len(pids) == 2 and a.meta["pool_pids"] == pids
        assert np.array_equal(a.images["dda"], ref)
        b = rp.render(camera, "both", volume=volume, proxy=proxy, chunk=100, schedule="static")
        assert np.array_equal(b.images["dda"], ref) and np.array_equal(b.images["qnet"], qref)
        c = rp.render(camera, "dda", volume=volume, resolution=(1, 1))  # one worker used, one idle
        assert c.workers == 1 and np.array_equal(c.images["dda"], render_dda(volume, camera, "trilinear",
                                                                              resolution=(1, 1))[0])
        with pytest.raises(pool.RenderCancelled):
            rp.render(camera, "dda", volume=volume, chunk=64, cancel=lambda: True)
        f.arm(HOLD)                   # cancelled while the workers are held mid-chunk
        ev = ReleasingCancel(threading.Event(), f)
        with pytest.raises(pool.RenderCancelled):
            rp.render(camera, "dda", volume=volume, chunk=64, cancel=ev, progress=lambda d, t: f.held() and ev.set())
        f.arm(ERROR)
        with pytest.raises(QNetError, match="broken"):
            rp.render(camera, "dda", volume=volume, chunk=64)
        assert rp.pids() == pids  # cancel and a reported error keep the workers
        f.arm(NONE)
        assert np.array_equal(rp.render(camera, "dda", volume=volume, chunk=64).images["dda"], ref)
        f.arm(HOLD)
        sent = []
        killer = kill_one_held(f, sent)
        with pytest.raises(pool.WorkerDied):
            rp.render(camera, "dda", volume=volume, chunk=64)
        killer.join(60)
        assert sent and sent[0] in pids and f.expired.value == 0
        assert not rp.running  # a death closes the pool ...
        f.arm(NONE)
        d = rp.render(camera, "dda", volume=volume, chunk=64)  # ... and the next render starts afresh
        assert np.array_equal(d.images["dda"], ref) and set(rp.pids()).isdisjoint(pids)
    assert not rp.running
