"""The session's render pool (``pool.SESSION``, bpy-free), the kernels' cache folder
(``jit.set_cache_dir``) and the backend lines the panel shows."""
import multiprocessing
import os
import threading

import numpy as np
import pytest

from qnet_addon import jit, pool, tasks
from qnet_addon.io.camera import CameraSpec
from qnet_addon.io.volume import Volume


@pytest.fixture
def scene():
    d = np.zeros((8, 8, 8), np.float32)
    d[2:6, 2:6, 2:6] = 1.0
    m = [[1, 0, 0, 4], [0, 1, 0, 4], [0, 0, 1, 30], [0, 0, 0, 1]]      # looking down -z at the cube
    return Volume(d, np.eye(4)), CameraSpec(matrix_world=m, lens=50.0, resolution_x=16, resolution_y=12)


def _render(vol, cam, session_pool):
    return tasks.render_images(cam, ["dda"], volume=vol, render_pool=session_pool)


def test_session_pool_keeps_its_workers_until_closed(scene):
    vol, cam = scene
    sp = pool.SessionPool()
    with sp.use(workers=1) as rp:
        assert rp is None                      # disabled: the caller starts workers per render
    sp.enable()
    try:
        with sp.use(workers=1) as rp:
            a = _render(vol, cam, rp)
            pids = sp.pids()
        with sp.use(workers=1) as rp:
            b = _render(vol, cam, rp)
            assert sp.pids() == pids and len(pids) == 1      # the same worker rendered again
        np.testing.assert_array_equal(a[0]["dda"], b[0]["dda"])
        with sp.use(workers=2) as rp:                        # other settings: a fresh pool
            _render(vol, cam, rp)
            assert len(sp.pids()) == 2 and not set(sp.pids()) & set(pids)
        sp.close()
        assert not sp.running and multiprocessing.active_children() == []
        with sp.use(workers=1) as rp:                        # used again after a close: started again
            _render(vol, cam, rp)
            assert sp.running
    finally:
        sp.disable()
    assert not sp.running and multiprocessing.active_children() == []
    with sp.use(workers=1) as rp:
        assert rp is None


def test_close_waits_for_the_render_in_use(scene):
    vol, cam = scene
    sp = pool.SessionPool()
    sp.enable()
    inside, release, closed = threading.Event(), threading.Event(), threading.Event()

    def render():
        with sp.use(workers=1) as rp:
            _render(vol, cam, rp)
            inside.set()
            release.wait(30)

    t = threading.Thread(target=render)
    t.start()
    try:
        assert inside.wait(60)
        closer = threading.Thread(target=lambda: (sp.close(), closed.set()))
        closer.start()
        assert not closed.wait(0.3) and sp.running          # still rendering: close waits
        release.set()
        assert closed.wait(30) and not sp.running
        closer.join(10)
    finally:
        release.set()
        t.join(30)
        sp.disable()
    assert multiprocessing.active_children() == []


def test_render_results_say_which_backend_ran_and_why(scene):
    vol, cam = scene
    _, _, stats = tasks.render_images(cam, ["dda"], volume=vol, workers=1, backend="numpy")
    assert stats["backends"] == {"dda": "numpy"} and stats["renderer"] == "pool" and stats["threads"] == 1
    assert stats["fallback"] == {"dda": "the numpy backend was asked for"}
    summary = {"backends": stats["backends"], "fallback": stats["fallback"], "threads": 1, "renderer": "pool"}
    assert tasks.backend_lines(summary) == ["DDA: NumPy fallback: the numpy backend was asked for"]
    lines = tasks.backend_lines({"backends": {"dda": "numba", "qnet": "numba"}, "fallback": {}, "threads": 2,
                                 "renderer": "single-process"})
    assert lines == ["DDA: numba (2 threads)", "Q-Net: numba (2 threads)"]
    assert tasks.backend_lines({"backends": {"dda": "numpy"}, "threads": 1, "renderer": "pool",
                                "fallback": {"dda": "numba not importable: No module named 'numba'"}}) == \
        ["DDA: NumPy fallback: numba not importable: No module named 'numba'"]
    assert jit.numba_problem() is None        # (numba is in the venv)


def test_cache_dir_reaches_the_kernels_and_the_workers(tmp_path, scene, monkeypatch):
    vol, cam = scene
    monkeypatch.delenv(jit.CACHE_ENV, raising=False)
    folder = tmp_path / "kernels"
    try:
        assert jit.set_cache_dir(str(folder)) == str(folder) and os.environ[jit.CACHE_ENV] == str(folder)
        # The worker inherits it: the DDA kernels it compiles or loads are cached there.
        tasks.render_images(cam, ["dda"], volume=vol, workers=1)
        cached = [p.name for p in folder.rglob("*") if p.suffix in (".nbi", ".nbc")]
        assert any(n.startswith("dda.") for n in cached)
        import numba
        assert not numba.core.config.CACHE_DIR          # numba's own setting is left alone
    finally:
        jit.set_cache_dir(None)
    assert jit.CACHE_ENV not in os.environ and jit.cache_dir() is None
