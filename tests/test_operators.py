"""The extension's operators on the PyPI ``bpy`` module (the extension loaded
from this checkout as package ``qnet_optical_depth``).

Every test works on a copy of ``samples/plume`` in a temporary folder (the
.blend and its ``//plume_cache``), so nothing is written next to the samples.
One fit (3 s budget) is shared by the tests that need a model.
"""
import glob
import importlib.util
import json
import math
import multiprocessing
import os
import shutil
import signal
import sys
import threading
import time

import numpy as np
import pytest

from tests.conftest import ROOT, SAMPLES, child_processes
from tests.images import read_exr

# Top-level (tests/ is on sys.path under pytest), so that spawned render workers import it by name.
import pool_faults
from pool_faults import HOLD, ReleasingCancel, kill_one_held

PKG = "qnet_optical_depth"
BATCH_EXPR = "import bpy; bpy.ops.qnet.fit(); bpy.ops.qnet.render(method='BOTH', filepath='//od_####.exr')"
W, H = 32, 24
_SHARED = {}


def load_extension():
    """The checkout as the extension package (what Blender imports as bl_ext.<repo>.qnet_optical_depth)."""
    if PKG in sys.modules:
        return sys.modules[PKG]
    spec = importlib.util.spec_from_file_location(PKG, os.path.join(ROOT, "__init__.py"),
                                                  submodule_search_locations=[ROOT])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[PKG] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture
def ext(blender):
    mod = load_extension()
    mod.register()
    try:
        yield blender
    finally:
        mod.unregister()


def _open_sample_copy(bpy, tmp_path, name, frame, seconds):
    """Copy samples/NAME (its .blend and cache) to tmp, open it at ``frame`` with the fit budget ``seconds``;
    the caller sets the rest, then saves and reopens with :func:`_save_reopen`."""
    dst = tmp_path / name
    if not dst.exists():
        shutil.copytree(os.path.join(SAMPLES, name), dst,
                        ignore=shutil.ignore_patterns("*.npy", "*.npz", "*.json", "*.exr"))
    path = str(dst / f"{name}.blend")
    bpy.ops.wm.open_mainfile(filepath=path)
    sc = bpy.context.scene
    sc.frame_set(frame)
    sc.qnet.seconds = seconds
    return path, sc


def _save_reopen(bpy, path):
    bpy.ops.wm.save_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    return path


def plume_copy(bpy, tmp_path, frame=38, seconds=3.0):
    """Copy samples/plume to tmp, set small fit/render settings, save, and reopen it."""
    path, sc = _open_sample_copy(bpy, tmp_path, "plume", frame, seconds)
    sc.qnet.neurons = 32
    sc.qnet.resolution_percentage = 20          # 160x120 camera -> 32x24
    return _save_reopen(bpy, path)


def model_text(bpy, tmp_path):
    """A 3 s fit of the plume at frame 38 (shared between tests)."""
    if "model" not in _SHARED:
        plume_copy(bpy, tmp_path)
        assert bpy.ops.qnet.fit() == {'FINISHED'}
        _SHARED["model"] = bpy.data.objects["Domain"].qnet.data
        _SHARED["summary"] = bpy.data.objects["Domain"].qnet.summary
    return _SHARED["model"]


def with_model(bpy, tmp_path, frame=38):
    text = model_text(bpy, tmp_path)
    plume_copy(bpy, tmp_path, frame=frame)
    dom = bpy.data.objects["Domain"]
    dom.qnet.data = text
    dom.qnet.summary = _SHARED["summary"]
    return dom


_CORE_MODULES = {"jobs": "qnet_addon.jobs", "work": "qnet_addon.tasks"}


def ext_mod(name):
    """A module of the installed extension: the bpy layer's, or the core's job/task modules."""
    return sys.modules[f"{PKG}.{_CORE_MODULES.get(name, 'operators.' + name)}"]


def no_leaks():
    sys.modules[f"{PKG}.qnet_addon.pool"].SESSION.close()   # the session pool stays up by design
    assert multiprocessing.active_children() == []
    assert glob.glob(f"/dev/shm/qnet_{os.getpid():x}_*") == []
    assert ext_mod("jobs").all_jobs() == []


def core_dda(bpy, frame=38):
    """The core's own DDA image (row 0 = top) for the open file's camera at W x H."""
    state, work = ext_mod("state"), ext_mod("work")
    from qnet_addon.io.camera import CameraSpec
    from qnet_addon.render import render_dda
    vol = work.load_volume(state.domain_spec(bpy.data.objects["Domain"]), frame)
    cam = CameraSpec.from_dict(state.camera_spec(bpy.context))
    tau, _ = render_dda(vol, cam, "trilinear", 1.0, (W, H))
    return tau


def pixels(bpy, name):
    img = bpy.data.images[name]
    w, h = img.size
    a = np.empty(w * h * 4, dtype=np.float32)
    img.pixels.foreach_get(a)
    return a.reshape(h, w, 4)          # Blender order: row 0 = bottom


def run_error(op, **kw):
    """Run an operator that must fail; return its message."""
    with pytest.raises(RuntimeError) as info:
        op(**kw)
    return str(info.value)


# --------------------------------------------------------------------------
def test_batch_expression_after_open_mainfile(ext, tmp_path):
    bpy = ext
    path = plume_copy(bpy, tmp_path)
    bpy.ops.wm.open_mainfile(filepath=path)
    exec(BATCH_EXPR, {})
    dom = bpy.data.objects["Domain"]
    _SHARED["model"], _SHARED["summary"] = dom.qnet.data, dom.qnet.summary
    assert dom.qnet.data and "rmse" in dom.qnet.summary
    exr = read_exr(tmp_path / "plume" / "od_0038.exr")
    assert set(exr) == {"QNet", "DDA", "RelError", "Error.R", "Error.G", "Error.B"}
    assert all(a.shape == (H, W) for a in exr.values())
    # Image datablocks: names, float, Non-Color, flipped rows (Blender's row 0 is the bottom).
    for name in ("OD Q-Net", "OD DDA", "OD Error"):
        img = bpy.data.images[name]
        assert img.is_float and img.colorspace_settings.name == "Non-Color"
        assert tuple(img.size) == (W, H)
    tau = core_dda(bpy)
    assert not np.allclose(tau, tau[::-1])                 # the flip check means something
    px = pixels(bpy, "OD DDA")
    np.testing.assert_allclose(px[::-1, :, 0], tau.astype(np.float32), rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(exr["DDA"], px[::-1, :, 0])        # the file holds what the image shows
    r, c = np.unravel_index(np.argmax(tau), tau.shape)
    assert px[H - 1 - r, c, 0] == pytest.approx(tau[r, c], rel=1e-6)
    last = ext_mod("state").load_json(bpy.context.scene.qnet.last_render)
    assert set(last["timings"]) == {"qnet", "dda"} and "mre_0.1" in last["metrics"]
    no_leaks()


def test_transmittance_option(ext, tmp_path):
    bpy = ext
    plume_copy(bpy, tmp_path)
    bpy.context.scene.qnet.output = 'TRANSMITTANCE'
    assert bpy.ops.qnet.render(method='DDA') == {'FINISHED'}
    np.testing.assert_allclose(pixels(bpy, "OD DDA")[::-1, :, 0], np.exp(-core_dda(bpy)), rtol=1e-6)


def test_model_survives_save_and_reload(ext, tmp_path):
    bpy = ext
    dom = with_model(bpy, tmp_path)
    text = dom.qnet.data
    path = str(tmp_path / "saved.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=path)
    dom = bpy.data.objects["Domain"]
    assert dom.qnet.data == text
    proxy = ext_mod("work").model_from_text(dom.qnet.data)
    assert proxy.meta["domain"] == "Domain" and proxy.meta["frame"] == 38
    assert bpy.ops.qnet.render(method='QNET') == {'FINISHED'}
    assert "OD Q-Net" in bpy.data.images


def test_export_import_round_trip(ext, tmp_path):
    bpy = ext
    dom = with_model(bpy, tmp_path)
    before = ext_mod("work").model_from_text(dom.qnet.data)
    npz = str(tmp_path / "model.npz")
    assert bpy.ops.qnet.export_model(filepath=npz) == {'FINISHED'}
    dom.qnet.data = ""
    assert bpy.ops.qnet.import_model(filepath=npz) == {'FINISHED'}
    after = ext_mod("work").model_from_text(dom.qnet.data)
    assert after.n_floats() == before.n_floats()
    for a, b in zip(after.nets, before.nets):
        np.testing.assert_array_equal(a.W1, b.W1)
        np.testing.assert_array_equal(a.w2, b.w2)
    np.testing.assert_array_equal(after.index_to_world, before.index_to_world)
    # A file that is not a model: one sentence, the stored model intact.
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    msg = run_error(bpy.ops.qnet.import_model, filepath=str(bad))
    assert "not a readable Q-Net proxy file" in msg
    assert dom.qnet.data == ext_mod("work").model_to_text(after)


def test_save_results_exr(ext, tmp_path):
    bpy = ext
    with_model(bpy, tmp_path)
    assert bpy.ops.qnet.render(method='BOTH') == {'FINISHED'}
    dda, qnet, err = (pixels(bpy, n)[::-1] for n in ("OD DDA", "OD Q-Net", "OD Error"))   # row 0 = top
    for which, want in (('ALL', {"QNet": qnet[..., 0], "DDA": dda[..., 0], "Error.R": err[..., 0],
                                 "Error.G": err[..., 1], "Error.B": err[..., 2]}),
                        ('DDA', {"Y": dda[..., 0]}),
                        ('ERROR', {"R": err[..., 0], "G": err[..., 1], "B": err[..., 2]})):
        out = tmp_path / f"res_{which}.exr"
        assert bpy.ops.qnet.save_results(filepath=str(out), which=which) == {'FINISHED'}
        got = read_exr(out)
        assert set(got) == set(want), which
        for name, a in want.items():
            np.testing.assert_array_equal(got[name], a, err_msg=f"{which} {name}")


def _images_snapshot(bpy):
    return {n: pixels(bpy, n).copy() for n in ("OD Q-Net", "OD DDA", "OD Error") if n in bpy.data.images}


def _assert_same(bpy, snap):
    now = _images_snapshot(bpy)
    assert set(now) == set(snap)
    for k in snap:
        np.testing.assert_array_equal(now[k], snap[k])


def test_bad_inputs_report_one_sentence_and_keep_results(ext, tmp_path):
    bpy = ext
    dom = with_model(bpy, tmp_path)
    sc = bpy.context.scene
    assert bpy.ops.qnet.render(method='BOTH') == {'FINISHED'}
    snap, model, last = _images_snapshot(bpy), dom.qnet.data, sc.qnet.last_render

    def intact():
        _assert_same(bpy, snap)
        assert bpy.data.objects["Domain"].qnet.data == model and sc.qnet.last_render == last
        no_leaks()

    # A missing frame (the panel's own frame, so Blender's fluid modifier is not asked for it).
    sc.qnet.use_scene_frame = False
    sc.qnet.frame = 20
    msg = run_error(bpy.ops.qnet.render, method='DDA')
    assert "Frame 20 is not in the cache of 'Domain' (cached frames: 36-40)" in msg
    intact()
    # A model fitted to another frame (same domain).
    sc.qnet.frame = 40
    msg = run_error(bpy.ops.qnet.render, method='QNET')
    assert "The model was fitted to frame 38 of 'Domain' (grid " in msg and "this is frame 40 of 'Domain'" in msg
    intact()
    sc.qnet.use_scene_frame = True
    # A wrong cache format (UNI files where OpenVDB ones should be; the domain's settings stay as they are,
    # since changing them makes Blender reset the cache).
    data = tmp_path / "plume" / "plume_cache" / "data"
    vdbs = sorted(data.glob("*.vdb"))
    bpy.context.view_layer.update()       # evaluate the domain now, while its cache is readable
    for f in vdbs:
        f.rename(f.with_suffix(".uni"))
    work = ext_mod("work")
    work.clear_cache()
    try:
        msg = run_error(bpy.ops.qnet.render, method='DDA')
    finally:
        for f in vdbs:
            f.with_suffix(".uni").rename(f)
    assert "holds UNI files, not OpenVDB" in msg
    intact()
    # No model yet.
    dom.qnet.data = ""
    msg = run_error(bpy.ops.qnet.render, method='QNET')
    assert "'Domain' has no Q-Net model yet" in msg
    dom.qnet.data = model
    intact()
    # No camera: the button says why (poll message) and nothing runs.
    cam = sc.camera
    sc.camera = None
    assert not bpy.ops.qnet.render.poll()
    msg = run_error(bpy.ops.qnet.render)
    assert "The scene has no active camera" in msg
    sc.camera = cam
    intact()
    # A renamed domain keeps its model: the rule compares grid, placement and frame, not names.
    dom.name = "Other"
    assert bpy.ops.qnet.render(method='QNET') == {'FINISHED'}
    assert sc.qnet.last_render != last and bpy.data.objects["Other"].qnet.data == model
    dom.name = "Domain"


def test_no_domain(ext):
    """The empty factory file: no domain, so nothing can run, and each button says why."""
    bpy = ext
    assert not bpy.ops.qnet.fit.poll() and not bpy.ops.qnet.render.poll() and not bpy.ops.qnet.turntable.poll()
    assert "No smoke domain" in run_error(bpy.ops.qnet.render)
    assert "No smoke domain" in run_error(bpy.ops.qnet.fit)
    assert "No smoke domain" in run_error(bpy.ops.qnet.export_model, filepath="/nonexistent/x.npz")
    assert not any(n in bpy.data.images for n in ("OD Q-Net", "OD DDA", "OD Error"))
    no_leaks()


def test_killed_worker_is_reported(ext, tmp_path):
    bpy = ext
    with_model(bpy, tmp_path)
    assert bpy.ops.qnet.render(method='DDA') == {'FINISHED'}
    snap = _images_snapshot(bpy)
    work = ext_mod("work")
    faults = pool_faults.Faults("spawn", tmp_path / "held")
    faults.arm(HOLD)                      # the workers wait mid-chunk; one is killed there
    killed = []
    work.POOL_OPTIONS.update(faults.pool_options())
    killer = kill_one_held(faults, killed)
    try:
        msg = run_error(bpy.ops.qnet.render, method='DDA')
    finally:
        work.POOL_OPTIONS.clear()
        killer.join(60)
    assert killed and faults.expired.value == 0
    assert "A render worker died (exit code -9); no image was produced" in msg
    _assert_same(bpy, snap)
    no_leaks()


def test_cancel_fit_and_render_jobs(ext, tmp_path):
    bpy = ext
    dom = with_model(bpy, tmp_path)
    state, work, jobs = ext_mod("state"), ext_mod("work"), ext_mod("jobs")
    spec = state.domain_spec(dom)
    # Fit: cancelled at its first progress report; nothing is returned, the stored model is untouched.
    holder = {}

    def fit_target(progress, cancel):
        def p(info):
            progress(info)
            if info.get("stage") not in (None, "reading"):
                cancel.set()
        return work.fit_task(spec, 38, {"seconds": 600.0, "neurons": 32}, p, cancel)

    # A 10-minute budget: a cancel that waited for the end of the fit would blow the (hang-guard) wait.
    job = jobs.BackgroundJob("fit", fit_target).start()
    assert job.wait(timeout=60) == jobs.CANCELLED
    assert job.result is None and dom.qnet.data == _SHARED["model"]
    # Render through the pool: cancelled while its workers are held mid-chunk, so before it could finish.
    cam = state.camera_spec(bpy.context)
    settings = state.render_settings(bpy.context, ("qnet", "dda"), W, H)
    text = dom.qnet.data
    faults = pool_faults.Faults("spawn", tmp_path / "held")
    faults.arm(HOLD)
    work.POOL_OPTIONS.update(faults.pool_options())
    try:
        job = jobs.BackgroundJob("render", lambda p, c: work.render_task(spec, 38, cam, text, settings, p,
                                                                         ReleasingCancel(c, faults))).start()
        faults.wait_held()
        job.cancel()
        assert job.wait(timeout=60) == jobs.CANCELLED
    finally:
        work.POOL_OPTIONS.clear()
    assert faults.released.value and faults.expired.value == 0
    no_leaks()
    # Opening another file cancels a job started for this one (nobody would collect its result).
    job = jobs.BackgroundJob("fit", lambda p, c: work.fit_task(spec, 38, {"seconds": 600.0, "neurons": 32}, p, c))
    job.start()
    end = time.monotonic() + 60
    while job.poll() == jobs.RUNNING and not job.progress:      # the job is at work
        assert time.monotonic() < end
        time.sleep(0.01)
    bpy.ops.wm.read_homefile(use_empty=True)
    assert job.wait(timeout=60) == jobs.CANCELLED and jobs.active() is None
    no_leaks()


def test_main_thread_not_blocked_while_fitting(ext, tmp_path):
    """Poll the fit job from the main thread as the modal timer does: the fit's progress reaches the
    main thread report by report while the fit runs, and the main thread keeps running in between."""
    bpy = ext
    dom = with_model(bpy, tmp_path)
    state, work, jobs = ext_mod("state"), ext_mod("work"), ext_mod("jobs")
    spec = state.domain_spec(dom)
    work.load_volume(spec, 38)            # what the operator's job reads first, cached
    job = jobs.BackgroundJob("fit", lambda p, c: work.fit_task(spec, 38, {"seconds": 4.0, "neurons": 32}, p, c))
    job.start()
    seen, fractions = [], []
    end = time.monotonic() + 120          # only guards against a hang
    while job.poll() == jobs.RUNNING:
        fractions.append(job.fraction())  # what the status bar's progress shows
        snap = (job.progress.get("stage"), job.progress.get("iteration"), job.progress.get("elapsed"))
        if not seen or snap != seen[-1]:
            seen.append(snap)             # each new report seen at its own poll: the main thread ran between
        assert time.monotonic() < end
        time.sleep(0.01)                  # a 10 ms timer
    assert job.state == jobs.DONE, job.error
    training = [s for s in seen if s[1] is not None]
    assert len(training) >= 3, seen       # progress arrived during the fit, not all at its end
    assert job.progress.get("iteration", 0) >= 1
    assert 0.0 < max(fractions) <= 1.0     # the bar moves with the fit (a "fraction" of 0 once stuck it at 0)
    proxy = work.model_from_text(job.result["model"])
    assert proxy.meta["frame"] == 38


def test_turntable_renders_on_the_session_pool_the_panel_renders_started(ext, tmp_path, monkeypatch):
    bpy = ext
    with_model(bpy, tmp_path)
    assert bpy.ops.qnet.render(method='BOTH', width=W, height=H) == {'FINISHED'}
    pool_mod = sys.modules[f"{PKG}.qnet_addon.pool"]
    pids = pool_mod.SESSION.pids()
    assert pids
    started = []
    init = pool_mod.RenderPool.__init__
    monkeypatch.setattr(pool_mod.RenderPool, "__init__", lambda self, *a, **k: (started.append(1), init(self, *a, **k)))
    assert bpy.ops.qnet.turntable(step=math.pi, directory=str(tmp_path / "tt"), width=W, height=H) == {'FINISHED'}
    assert started == [] and pool_mod.SESSION.pids() == pids    # the same workers: no start-up per orbit
    no_leaks()


def test_turntable_writes_outputs_restores_camera_and_keeps_views_on_cancel(ext, tmp_path):
    bpy = ext
    with_model(bpy, tmp_path)
    cam = bpy.context.scene.camera
    before = [list(r) for r in cam.matrix_world]
    out = tmp_path / "tt"
    assert bpy.ops.qnet.turntable(step=math.radians(120), directory=str(out), axis='Z', width=W, height=H) == {'FINISHED'}
    assert [list(r) for r in cam.matrix_world] == before
    assert (out / "turntable_Z.csv").exists()
    for name in ("error_vs_angle_Z.png", "time_vs_angle_Z.png"):
        assert (out / name).exists() and name in bpy.data.images
    tt = ext_mod("state").load_json(bpy.context.scene.qnet.last_turntable)
    assert tt["views"] == 3 and not tt["cancelled"]
    from qnet_addon.turntable import read_csv
    rows = read_csv(str(out / "turntable_Z.csv"))
    assert [r["angle_deg"] for r in rows] == [0.0, 120.0, 240.0]
    assert all(r["qnet_s"] > 0 and r["dda_s"] > 0 and "mre_std_0.1" in r for r in rows)
    # Cancelled after the first view: the finished view is kept (CSV and plots).
    state, work, jobs = ext_mod("state"), ext_mod("work"), ext_mod("jobs")
    tt_mod = ext_mod("op_turntable")
    dom = bpy.data.objects["Domain"]
    settings = state.render_settings(bpy.context, ("qnet", "dda"), W, H)
    out2 = str(tmp_path / "tt2")

    def target(progress, cancel):
        def p(info):
            progress(info)
            if info.get("view") == 0:
                cancel.set()
        return tt_mod.turntable_task(state.domain_spec(dom), 38, state.camera_spec(bpy.context), dom.qnet.data,
                                     settings, "X", 0.0, 90.0, out2, p, cancel)

    res = jobs.run_sync("turntable", target)
    assert res["cancelled"] and len(res["records"]) == 1 and res["total"] == 4
    assert os.path.exists(os.path.join(out2, "turntable_X.csv")) and res["plots"]
    # An error midway: reported, camera back where it was.
    calls = []
    real = work.render_images

    def failing(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise ValueError("Boom in view two.")
        return real(*a, **k)

    work.render_images = failing
    try:
        msg = run_error(bpy.ops.qnet.turntable, step=math.radians(120), directory=str(tmp_path / "tt3"), width=W, height=H)
    finally:
        work.render_images = real
    assert "Boom in view two." in msg
    assert [list(r) for r in cam.matrix_world] == before
    no_leaks()


class _Layout:
    """Stands in for bpy's UILayout: records labels and checks every prop() names a real property."""

    def __init__(self, log):
        self.__dict__["log"] = log

    def __setattr__(self, name, value):
        pass

    def __getattr__(self, name):
        def call(*args, **kw):
            if "icon" in kw:
                import bpy
                icons = bpy.types.UILayout.bl_rna.functions["label"].parameters["icon"].enum_items.keys()
                assert kw["icon"] in icons, f"unknown icon {kw['icon']!r}"
            if name == "prop":
                data, prop = args[0], args[1]
                assert hasattr(data, prop), f"layout.prop of a missing property {prop!r}"
            if name == "operator":
                assert args[0].startswith("qnet.")
            if name == "operator":
                self.log.append((name, args[0]))
            else:
                self.log.append((name, kw.get("text", args[0] if args and isinstance(args[0], str) else "")))
            return self
        return call


def _draw_all(bpy):
    panel = sys.modules[f"{PKG}.ui.panel"]
    log = []
    for cls in panel.CLASSES:
        fake = type("P", (), {"layout": _Layout(log), "draw_settings": getattr(cls, "draw_settings", None)})()
        cls.draw(fake, bpy.context)
    return [t for kind, t in log if kind == "label"], log


def test_panels_draw_in_every_state(ext, tmp_path):
    bpy = ext
    labels, _ = _draw_all(bpy)                             # empty file: says why nothing can run
    assert any("No smoke domain" in t for t in labels)
    dom = with_model(bpy, tmp_path)
    assert bpy.ops.qnet.read_source() == {'FINISHED'}
    assert bpy.ops.qnet.render(method='BOTH') == {'FINISHED'}
    labels, log = _draw_all(bpy)
    text = "\n".join(labels)
    for want in ("Active voxels", "Tight bounds", "Memory", "Fit error: density RMSE", "floats vs",
                 "Q-Net:", "DDA:", "MRE (slack 0.1)", "Transmittance error", "legend"):
        assert want in text, want
    assert ("operator", "qnet.fit") in [(k, t) for k, t in log]
    # A model that missed its target says so, and why, in the panel; one that met it does not
    # (the shared 3 s fit may miss on a loaded machine, so both are set here)
    summary = json.loads(dom.qnet.summary)
    dom.qnet.summary = json.dumps({**summary, "target_met": True, "target_rmse": 0.0125, "stopped": "target met"})
    labels, _ = _draw_all(bpy)
    assert not any("missed" in t for t in labels)
    dom.qnet.summary = json.dumps({**summary, "target_met": False, "target_rmse": 0.0125, "stopped": "float cap"})
    labels, _ = _draw_all(bpy)
    assert "Target 0.0125 missed: the model is at its float cap" in labels
    dom.qnet.summary = json.dumps(summary)
    # While a job runs the main panel shows its progress and a cancel button.
    jobs = ext_mod("jobs")
    def target(p, c):
        p({"stage": "training", "elapsed": 1.0, "eta": 3.0, "iteration": 7, "rmse": 0.01})
        if c.wait(30):
            raise jobs.JobCancelled("cancelled")

    job = jobs.BackgroundJob("fit", target).start()
    end = time.monotonic() + 60
    while job.poll() == jobs.RUNNING and not job.progress:      # its progress report has arrived
        assert time.monotonic() < end
        time.sleep(0.01)
    labels, log = _draw_all(bpy)
    assert any("A fit is running" in t for t in labels)
    assert any(k == "progress" for k, _ in log) and ("operator", "qnet.cancel") in log
    assert not bpy.ops.qnet.render.poll()
    assert bpy.ops.qnet.cancel() == {'FINISHED'}
    assert job.wait(10) == jobs.CANCELLED
    assert dom.qnet.data


class _WM:
    """The window-manager calls the modal flow makes, recorded."""

    def __init__(self):
        self.calls, self.windows = [], []

    def __getattr__(self, name):
        def call(*args, **kw):
            self.calls.append((name, args))
            return ("timer", len(self.calls)) if name == "event_timer_add" else None
        return call


class _Context:
    """bpy.context with a fake window manager, window and workspace (the bpy module has no event loop)."""

    def __init__(self, bpy):
        self._bpy, self.window_manager, self.window = bpy, _WM(), object()
        self.workspace = type("WS", (), {"status": [], "status_text_set": lambda s, t: s.status.append(t)})()

    def __getattr__(self, name):
        return getattr(self._bpy.context, name)


class _Event:
    def __init__(self, type_, value='NOTHING'):
        self.type, self.value = type_, value


def _modal_operator(cls_name, bpy, module="op_jobs", **props):
    """An instance of the operator's Python logic outside Blender's operator machinery."""
    common = ext_mod("common")
    real = getattr(ext_mod(module), cls_name)
    reports = []
    attrs = {k: v for k, v in vars(real).items() if callable(v) and not k.startswith("__")}
    attrs.update(props, report=lambda self, kind, msg: reports.append((set(kind), msg)), job_kind=real.job_kind)
    Fake = type("Fake" + cls_name, (common.JobOperatorMixin,), attrs)
    return Fake(), reports


def _drive(op, ctx, escape_after=None, timeout=60):
    t0 = time.perf_counter()
    ticks = 0
    while time.perf_counter() - t0 < timeout:
        if escape_after is not None and ticks == escape_after:
            assert op.modal(ctx, _Event('ESC', 'PRESS')) == {'RUNNING_MODAL'}
        r = op.modal(ctx, _Event('TIMER'))
        ticks += 1
        if r != {'PASS_THROUGH'}:
            return r
        assert op.modal(ctx, _Event('MOUSEMOVE')) == {'PASS_THROUGH'}
        time.sleep(0.05)
    raise AssertionError("the modal operator did not finish")


def test_modal_flow_progress_finish_and_escape(ext, tmp_path, monkeypatch):
    """invoke -> timer ticks -> finish, and Esc -> cancelled with the previous model intact."""
    bpy = ext
    dom = with_model(bpy, tmp_path)
    monkeypatch.setattr(ext_mod("common"), "is_batch", lambda context: False)
    before = dom.qnet.data
    # Esc during a long fit: cancelled, warning, model untouched, timer removed, progress ended.
    op, reports = _modal_operator("QNET_OT_fit", bpy, seconds=60.0, frames='SETTINGS')
    ctx = _Context(bpy)
    assert op.invoke(ctx, _Event('LEFTMOUSE')) == {'RUNNING_MODAL'}
    names = [c[0] for c in ctx.window_manager.calls]
    assert names[:2] == ["event_timer_add", "modal_handler_add"]
    assert _drive(op, ctx, escape_after=20) == {'CANCELLED'}
    assert reports and reports[-1][0] == {'WARNING'} and "cancelled" in reports[-1][1]
    names = [c[0] for c in ctx.window_manager.calls]
    assert names[-1] == "event_timer_remove"
    assert not [n for n in names if n.startswith("progress_")]     # no cursor taken over for the whole job
    assert any(t and "Q-Net fit of 'Domain'" in t for t in ctx.workspace.status) and ctx.workspace.status[-1] is None
    assert dom.qnet.data == before
    # A render to completion: images written on the main thread by finish().
    op, reports = _modal_operator("QNET_OT_render", bpy, method='DDA', filepath="", width=W, height=H)
    ctx = _Context(bpy)
    assert op.invoke(ctx, _Event('LEFTMOUSE')) == {'RUNNING_MODAL'}
    assert _drive(op, ctx) == {'FINISHED'}
    assert reports[-1][0] == {'INFO'} and "Rendered 'Domain' frame 38 at 32x24" in reports[-1][1]
    np.testing.assert_allclose(pixels(bpy, "OD DDA")[::-1, :, 0], core_dda(bpy), rtol=1e-6)
    # A turntable: the camera follows the finished views, Esc keeps them, and the camera is put back exactly.
    # 36 views, so Esc after the second one always lands mid-run, however fast the machine is.
    cam = bpy.context.scene.camera
    pose = (tuple(cam.location), tuple(cam.rotation_euler), tuple(cam.scale))
    seen = []
    op, reports = _modal_operator("QNET_OT_turntable", bpy, module="op_turntable", axis='Z', distance=0.0,
                                  step=math.radians(10), directory=str(tmp_path / "tt_modal"), width=W, height=H)
    real_describe = op.describe
    op.describe = lambda job: (real_describe(job), seen.append(tuple(cam.location)))[0]
    ctx = _Context(bpy)
    assert op.invoke(ctx, _Event('LEFTMOUSE')) == {'RUNNING_MODAL'}
    t0 = time.perf_counter()
    while not os.path.exists(tmp_path / "tt_modal" / "views_Z") or \
            len(os.listdir(tmp_path / "tt_modal" / "views_Z")) < 6:       # two views written
        assert op.modal(ctx, _Event('TIMER')) == {'PASS_THROUGH'} and time.perf_counter() - t0 < 60
        time.sleep(0.05)
    assert _drive(op, ctx, escape_after=0) == {'FINISHED'}
    assert reports[-1][0] == {'WARNING'} and "Turntable cancelled after" in reports[-1][1]
    assert any(loc != pose[0] for loc in seen)                         # it did move along
    assert (tuple(cam.location), tuple(cam.rotation_euler), tuple(cam.scale)) == pose
    tt = ext_mod("state").load_json(bpy.context.scene.qnet.last_turntable)
    assert tt["cancelled"] and 2 <= tt["views"] < 36 and tt["total"] == 36
    no_leaks()


def test_missing_torch_and_offline(ext, tmp_path, monkeypatch):
    bpy = ext
    with_model(bpy, tmp_path)
    state = ext_mod("state")
    monkeypatch.setitem(state._TORCH, "ok", False)
    assert not bpy.ops.qnet.fit.poll()
    assert "Fitting needs PyTorch" in run_error(bpy.ops.qnet.fit)
    assert not bpy.app.online_access                      # the bpy module runs offline
    assert "Online access is off" in run_error(bpy.ops.qnet.install_torch)
    labels, log = _draw_all(bpy)
    assert any("Fitting needs PyTorch" in t for t in labels) and ("operator", "qnet.install_torch") in log
    assert any("Online access is off" in t for t in labels)


def _children_running(needle):
    return [pid for pid, (state, cmd) in child_processes().items() if state != "Z" and needle in cmd]


def test_killed_fit_worker_is_reported(ext, tmp_path):
    bpy = ext
    dom = with_model(bpy, tmp_path)
    before = dom.qnet.data
    killed = []

    def killer():
        end = time.monotonic() + 60
        while time.monotonic() < end and not killed:
            for pid in _children_running("qnet_addon.fitting.worker"):
                time.sleep(0.5)
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                break
            time.sleep(0.05)

    t = threading.Thread(target=killer, daemon=True)
    t.start()
    msg = run_error(bpy.ops.qnet.fit, seconds=30.0)
    t.join(5)
    assert killed
    assert "The fit worker died (exit code -9)" in msg
    assert bpy.data.objects["Domain"].qnet.data == before
    assert _children_running("qnet_addon.fitting.worker") == []
    no_leaks()


@pytest.mark.parametrize("name", ["cloud", "adaptive"])
def test_other_samples_read_and_render(ext, tmp_path, name):
    """The cloud (parented-free, larger grid) and adaptive + noise samples through the same operators."""
    bpy = ext
    dst = tmp_path / name
    shutil.copytree(os.path.join(SAMPLES, name), dst,
                    ignore=shutil.ignore_patterns("*.npy", "*.npz", "*.json", "*.exr"))
    bpy.ops.wm.open_mainfile(filepath=str(dst / f"{name}.blend"))
    bpy.context.scene.frame_set(38)
    assert bpy.ops.qnet.read_source() == {'FINISHED'}
    info = ext_mod("state").load_json(bpy.data.objects["Domain"].qnet.source)
    assert info["frame"] == 38 and info["active_voxels"] > 0
    assert info["grid"] == ("density_noise" if name == "adaptive" else "density")
    assert bpy.ops.qnet.render(method='DDA', width=W, height=H) == {'FINISHED'}
    np.testing.assert_allclose(pixels(bpy, "OD DDA")[::-1, :, 0], core_dda(bpy), rtol=1e-6)
    assert core_dda(bpy).max() > 0


def test_render_with_a_proxy_sequence_picks_the_frame_or_says_it_was_not_fitted(ext, tmp_path):
    bpy = ext
    dom = with_model(bpy, tmp_path)
    state, work = ext_mod("state"), ext_mod("work")
    proxy = work.model_from_text(dom.qnet.data)                  # fitted to frame 38
    ProxySequence = sys.modules[f"{PKG}.qnet_addon.proxy"].ProxySequence
    QNetError = sys.modules[f"{PKG}.qnet_addon.errors"].QNetError
    dom.qnet.data = work.model_to_text(ProxySequence({38: proxy}))
    spec = state.domain_spec(dom)
    cam = state.camera_spec(bpy.context)
    settings = state.render_settings(bpy.context, ("qnet",), W, H)
    out = work.render_task(spec, 38, cam, dom.qnet.data, settings, lambda p: None, threading.Event())
    single = work.render_task(spec, 38, cam, work.model_to_text(proxy), settings, lambda p: None, threading.Event())
    np.testing.assert_array_equal(out["images"]["qnet"], single["images"]["qnet"])
    with pytest.raises(QNetError, match=r"Frame 40 was not fitted; this proxy sequence holds frames 38"):
        work.render_task(spec, 40, cam, dom.qnet.data, settings, lambda p: None, threading.Event())
    assert work.model_summary(ProxySequence({38: proxy}))["frames"] == [38]
    no_leaks()


# ---------------------------------------------------------------- frame ranges
def cloud_copy(bpy, tmp_path, first=38, last=40, seconds=1.0):
    """Copy samples/cloud (the smallest sample with several cached frames, 36-40) to tmp, set a custom
    fit range with a small per-frame budget and the 32x24 render size, save, and reopen it."""
    path, sc = _open_sample_copy(bpy, tmp_path, "cloud", first, seconds)
    sc.qnet.fit_range = 'CUSTOM'
    sc.qnet.fit_frame_start, sc.qnet.fit_frame_end = first, last
    sc.qnet.resolution_percentage = 20          # 160x120 camera -> 32x24
    return _save_reopen(bpy, path)


def _core(name):
    """A core module of the installed extension (imported if nothing has yet)."""
    return importlib.import_module(f"{PKG}.qnet_addon.{name}")


def test_range_fit_stores_a_sequence_and_renders_each_frame_with_its_own_proxy(ext, tmp_path):
    bpy = ext
    cloud_copy(bpy, tmp_path)
    sc, dom = bpy.context.scene, bpy.data.objects["Domain"]
    state, work = ext_mod("state"), ext_mod("work")
    assert bpy.ops.qnet.fit() == {'FINISHED'}
    model = work.model_from_text(dom.qnet.data)
    assert isinstance(model, _core("proxy").ProxySequence) and model.frames == [38, 39, 40]
    for f in (38, 39, 40):
        assert model.proxy_for(f).meta["frame"] == f and model.proxy_for(f).meta["warm_started"] is (f > 38)
    summary = state.load_json(dom.qnet.summary)
    assert summary["frames"] == [38, 39, 40] and summary["frame_range"] == "38-40"
    labels, _ = _draw_all(bpy)
    assert any("Model of 'Domain' frames 38-40 (3 frames)" in t for t in labels)
    # A render at a fitted frame uses that frame's proxy: the image is the one that proxy renders.
    cam = _core("io.camera").CameraSpec.from_dict(state.camera_spec(bpy.context))
    render_method = _core("render").render_method

    def direct(frame):
        return render_method("qnet", model.proxy_for(frame), cam, None, 1.0, (W, H))[0]

    sc.frame_set(39)
    assert bpy.ops.qnet.render(method='QNET') == {'FINISHED'}
    shown = pixels(bpy, "OD Q-Net")[::-1, :, 0]
    np.testing.assert_allclose(shown, direct(39).astype(np.float32), rtol=1e-5, atol=1e-6)
    assert not np.allclose(shown, direct(38).astype(np.float32), rtol=1e-5, atol=1e-6)   # the frame matters
    assert state.load_json(sc.qnet.last_render)["frame"] == 39
    # A frame outside the range (but in the cache): refused with the fitted frames and how to fit it.
    sc.frame_set(37)
    snap, last = _images_snapshot(bpy), sc.qnet.last_render
    msg = run_error(bpy.ops.qnet.render, method='QNET')
    assert ("Frame 37 was not fitted; this proxy sequence holds frames 38-40 — fit a frame range that includes "
            "frame 37 (Fit > Frames: Scene Range or Custom Range), or render one of those frames.") in msg
    _assert_same(bpy, snap)
    assert sc.qnet.last_render == last
    labels, _ = _draw_all(bpy)
    assert any("Frame 37 is not fitted" in t for t in labels)
    # The turntable likewise: refused at frame 37, that frame's proxy at frame 40.
    msg = run_error(bpy.ops.qnet.turntable, step=math.pi, directory=str(tmp_path / "tt37"), width=W, height=H)
    assert "Frame 37 was not fitted; this proxy sequence holds frames 38-40" in msg
    assert not (tmp_path / "tt37").exists()
    sc.frame_set(40)
    assert bpy.ops.qnet.turntable(step=math.pi, directory=str(tmp_path / "tt40"), width=W, height=H) == {'FINISHED'}
    from qnet_addon.turntable import read_csv
    assert len(read_csv(str(tmp_path / "tt40" / "turntable_Z.csv"))) == 2
    # The scene's range, with its step; a range that ends before it starts: one sentence, the model kept.
    sc.frame_start, sc.frame_end, sc.frame_step = 36, 40, 2
    assert state.fit_frame_list(bpy.context, 'SCENE') == [36, 38, 40]
    assert state.fit_frame_list(bpy.context, 'CURRENT') is None
    text = dom.qnet.data
    sc.qnet.fit_frame_start, sc.qnet.fit_frame_end = 40, 38
    msg = run_error(bpy.ops.qnet.fit)
    assert "The fit's custom frame range 40-38 ends before it starts; set its last frame to 40 or later." in msg
    assert dom.qnet.data == text
    no_leaks()


def test_range_fit_in_the_background_shows_frame_k_of_n_and_escape_keeps_the_previous_model(ext, tmp_path,
                                                                                            monkeypatch):
    bpy = ext
    cloud_copy(bpy, tmp_path, seconds=2.0)
    sc, dom = bpy.context.scene, bpy.data.objects["Domain"]
    sc.qnet.target_error = 0.001          # out of reach: each frame takes its whole 2 s, so Esc lands mid-range
    dom.qnet.data, dom.qnet.summary = "PREVIOUS", '{"frame": 1}'
    monkeypatch.setattr(ext_mod("common"), "is_batch", lambda context: False)
    op, reports = _modal_operator("QNET_OT_fit", bpy, seconds=0.0, frames='SETTINGS')
    ctx = _Context(bpy)
    assert op.invoke(ctx, _Event('LEFTMOUSE')) == {'RUNNING_MODAL'}
    end = time.monotonic() + 120          # only guards against a hang
    while not (op._job.progress.get("done", 0) >= 1 and op._job.progress.get("frame_index") == 2):
        assert op.modal(ctx, _Event('TIMER')) == {'PASS_THROUGH'} and time.monotonic() < end
        time.sleep(0.05)
    # frame 1 fitted, frame 2 under way: the status bar and the panel say so
    assert op.modal(ctx, _Event('TIMER')) == {'PASS_THROUGH'}
    status = [t for t in ctx.workspace.status if t]
    assert any("Q-Net fit of 'Domain', frame 38 (1 of 3)" in t for t in status), status
    assert "Q-Net fit of 'Domain', frame 39 (2 of 3)" in status[-1]
    labels, _ = _draw_all(bpy)
    assert any(t.startswith("Frame 39 (2 of 3), 1 done") for t in labels), labels
    assert 1 / 3 <= op._job.fraction() < 1.0
    assert op.modal(ctx, _Event('ESC', 'PRESS')) == {'RUNNING_MODAL'}
    assert _drive(op, ctx) == {'CANCELLED'}
    assert reports[-1][0] == {'WARNING'} and "cancelled" in reports[-1][1]
    assert dom.qnet.data == "PREVIOUS" and dom.qnet.summary == '{"frame": 1}'
    assert _children_running("qnet_addon.fitting.worker") == []
    no_leaks()
