"""Blender conventions of the extension (issue 12, section 2), on the PyPI ``bpy`` module.

* Result images are packed into the .blend, updated in place, and only shown while they exist.
* Long jobs never run on the main thread when a window exists: execute() goes modal, and the
  job operators carry no REGISTER, so neither the redo panel nor Repeat Last re-runs them.
* Modal hygiene: cancel(), a failure while watching the job, unregister: no timer, status text or
  moved camera left behind; no progress cursor.
* The stored model: found by what it stands for, not by name; poll and draw read only its key.
* Preferences hold the machine's settings; the fit worker runs with the preference's Python.
* Small things: property subtypes, units, limits and descriptions; ``//`` paths in an unsaved file;
  turntable plots without ``.001`` copies; a legend that is not editable.
"""
import math
import os
import shutil
import stat
import sys
import threading
import time

import numpy as np
import pytest

from tests.conftest import SAMPLES
from tests.images import read_exr
from tests.test_operators import (PKG, W, H, _Context, _draw_all, _drive, _Event, _modal_operator,  # noqa: F401
                                  core_dda, ext, ext_mod, no_leaks, pixels, plume_copy, run_error, with_model)

NAMES = ("OD Q-Net", "OD DDA", "OD Error")


def _reopen(bpy, path):
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=path)


def _material_showing(bpy, image):
    """A material (kept by a fake user) whose Image Texture node shows ``image``: a user's node."""
    mat = bpy.data.materials.new("Uses OD")
    mat.use_fake_user = True
    if mat.node_tree is None:
        mat.use_nodes = True
    node = mat.node_tree.nodes.new("ShaderNodeTexImage")
    node.name = "OD"
    node.image = image
    return mat


# ------------------------------------------------------------ result images
def test_rendered_images_survive_save_and_reopen_and_update_in_place(ext, tmp_path):
    bpy = ext
    with_model(bpy, tmp_path)
    assert bpy.ops.qnet.render(method='BOTH') == {'FINISHED'}
    before = {n: pixels(bpy, n).copy() for n in NAMES}
    for n in NAMES:
        img = bpy.data.images[n]
        assert img.packed_file is not None and img.use_fake_user and img.is_float
    assert np.ptp(before["OD DDA"][..., 0]) > 0                    # a real image, not a flat one
    _material_showing(bpy, bpy.data.images["OD DDA"])
    path = str(tmp_path / "saved.blend")
    _reopen(bpy, path)
    for n in NAMES:                                                 # the pixels, exactly
        np.testing.assert_array_equal(pixels(bpy, n), before[n], err_msg=n)
        assert bpy.data.images[n].colorspace_settings.name == "Non-Color"
    labels, _ = _draw_all(bpy)
    assert any(t.startswith(f"Render of frame 38 at {W}x{H}") for t in labels)
    # Save Results writes what was rendered, not black.
    out = tmp_path / "after_reopen.exr"
    assert bpy.ops.qnet.save_results(filepath=str(out), which='DDA') == {'FINISHED'}
    np.testing.assert_array_equal(read_exr(out)["Y"], before["OD DDA"][::-1, :, 0])
    # A new render (another size) updates the same packed image: the user's node still shows it.
    node = bpy.data.materials["Uses OD"].node_tree.nodes["OD"]
    assert node.image == bpy.data.images["OD DDA"]
    assert bpy.ops.qnet.render(method='DDA', width=W // 2) == {'FINISHED'}
    assert node.image == bpy.data.images["OD DDA"] and tuple(node.image.size) == (W // 2, H // 2)
    assert [i.name for i in bpy.data.images if i.name.startswith("OD DDA")] == ["OD DDA"]
    np.testing.assert_allclose(pixels(bpy, "OD DDA")[::-1, :, 0], _dda_at(bpy, W // 2, H // 2), rtol=1e-6)
    shown = pixels(bpy, "OD DDA").copy()
    _reopen(bpy, path)
    np.testing.assert_array_equal(pixels(bpy, "OD DDA"), shown)
    assert bpy.data.materials["Uses OD"].node_tree.nodes["OD"].image == bpy.data.images["OD DDA"]


def _dda_at(bpy, w, h):
    state, work = ext_mod("state"), ext_mod("work")
    from qnet_addon.io.camera import CameraSpec
    from qnet_addon.render import render_dda
    vol = work.load_volume(state.domain_spec(bpy.data.objects["Domain"]), 38)
    return render_dda(vol, CameraSpec.from_dict(state.camera_spec(bpy.context)), "trilinear", 1.0, (w, h))[0]


def test_results_that_are_gone_are_not_shown_or_saved(ext, tmp_path):
    """A file from before results were packed: its generated OD images reopen black, so the panel
    does not claim a last render and Save Results refuses instead of writing black."""
    bpy = ext
    with_model(bpy, tmp_path)
    assert bpy.ops.qnet.render(method='DDA') == {'FINISHED'}
    last = bpy.context.scene.qnet.last_render
    # what the old code left: an unpacked generated float image with a user
    bpy.data.images.remove(bpy.data.images["OD DDA"])
    old = bpy.data.images.new("OD DDA", W, H, alpha=False, float_buffer=True, is_data=True)
    old.pixels.foreach_set(np.full(W * H * 4, 0.5, dtype=np.float32))
    _material_showing(bpy, old)
    _reopen(bpy, str(tmp_path / "old.blend"))
    assert bpy.context.scene.qnet.last_render == last
    assert pixels(bpy, "OD DDA")[..., :3].max() == 0.0            # what Blender reloads: black
    labels, _ = _draw_all(bpy)
    assert any("The last render's OD images are gone; render again" in t for t in labels)
    assert not any(t.startswith("Render of frame") for t in labels)
    assert not bpy.ops.qnet.save_results.poll()
    assert "No results yet; render first" in run_error(bpy.ops.qnet.save_results, filepath=str(tmp_path / "x.exr"))
    assert not (tmp_path / "x.exr").exists()
    # Rendering again fills the very image the user's node shows.
    assert bpy.ops.qnet.render(method='DDA') == {'FINISHED'}
    assert bpy.data.materials["Uses OD"].node_tree.nodes["OD"].image == bpy.data.images["OD DDA"]
    assert bpy.data.images["OD DDA"].packed_file is not None
    labels, _ = _draw_all(bpy)
    assert any(t.startswith("Render of frame 38") for t in labels)
    # Removed images: nothing claimed either.
    bpy.data.images.remove(bpy.data.images["OD DDA"])
    labels, _ = _draw_all(bpy)
    assert any("images are gone" in t for t in labels)


# --------------------------------------------------------- never blocking
def _gated_render(monkeypatch):
    """Replace the render task with one that waits for the test: it records the thread it runs on."""
    work = ext_mod("work")
    real = work.render_task
    gate, ran_on = threading.Event(), []

    def gated(*a, **k):
        ran_on.append(threading.current_thread())
        if not gate.wait(60):
            raise AssertionError("the test never opened the gate")
        return real(*a, **k)

    monkeypatch.setattr(work, "render_task", gated)
    return gate, ran_on


def test_with_a_window_execute_runs_the_job_in_the_background(ext, tmp_path, monkeypatch):
    """Repeat Last, the redo panel and a script with a window all call execute(): it starts the
    background job and returns at once (the job waits for the test, so a synchronous execute would
    hang here), and the job operators are not REGISTER, so Blender keeps no redo entry for them."""
    bpy = ext
    with_model(bpy, tmp_path)
    for module, name in (("op_jobs", "QNET_OT_fit"), ("op_jobs", "QNET_OT_render"),
                         ("op_turntable", "QNET_OT_turntable")):
        cls = getattr(ext_mod(module), name)
        assert 'REGISTER' not in cls.bl_options, name          # no redo panel, no Repeat Last
        assert cls.invoke is ext_mod("common").JobOperatorMixin.invoke
    monkeypatch.setattr(ext_mod("common"), "is_batch", lambda context: False)     # a UI session
    gate, ran_on = _gated_render(monkeypatch)
    op, reports = _modal_operator("QNET_OT_render", bpy, method='DDA', filepath="", width=W, height=H)
    ctx = _Context(bpy)
    assert op.execute(ctx) == {'RUNNING_MODAL'}                 # returned while the job is held
    assert not gate.is_set()
    end = time.monotonic() + 60
    while not ran_on:
        assert time.monotonic() < end
        time.sleep(0.01)
    assert ran_on[0] is not threading.main_thread()
    assert ext_mod("common").running_job() is op._job
    assert [c[0] for c in ctx.window_manager.calls] == ["event_timer_add", "modal_handler_add"]
    gate.set()
    assert _drive(op, ctx) == {'FINISHED'}
    assert "Rendered 'Domain' frame 38" in reports[-1][1]
    # Foreground Blender without a window (a timer callback): refused, never run on the main thread.
    op, reports = _modal_operator("QNET_OT_render", bpy, method='DDA', filepath="", width=W, height=H)
    ctx = _Context(bpy)
    ctx.window = None
    assert op.execute(ctx) == {'CANCELLED'}
    assert "runs in the background of a Blender window" in reports[-1][1]
    assert ext_mod("jobs").all_jobs() == [] and ctx.window_manager.calls == []
    no_leaks()


# ---------------------------------------------------------- modal hygiene
def _pose(cam):
    return tuple(cam.location), tuple(cam.rotation_euler), tuple(cam.scale)


def _turntable(bpy, tmp_path, sub, monkeypatch, describe_fails_at=None):
    monkeypatch.setattr(ext_mod("common"), "is_batch", lambda context: False)
    op, reports = _modal_operator("QNET_OT_turntable", bpy, module="op_turntable", axis='Z', distance=0.0,
                                  step=math.radians(10), directory=str(tmp_path / sub), width=W, height=H)
    real = op.describe
    moved = []

    def describe(job):
        text = real(job)
        if op._shown >= 0:
            moved.append(op._shown)
            if describe_fails_at is not None and len(moved) >= describe_fails_at:
                raise RuntimeError("describe broke")
        return text

    op.describe = describe
    return op, reports, moved


def _tick_until_moved(op, ctx, moved, cam, pose):
    end = time.monotonic() + 120
    while not moved:
        r = op.modal(ctx, _Event('TIMER'))
        if r != {'PASS_THROUGH'}:
            return r
        assert time.monotonic() < end
        time.sleep(0.02)
    assert _pose(cam) != pose                        # the camera follows the views meanwhile
    return None


def _assert_tidy(bpy, ctx, cam, pose):
    common = ext_mod("common")
    names = [c[0] for c in ctx.window_manager.calls]
    assert names.count("event_timer_add") == names.count("event_timer_remove") == 1
    assert not [n for n in names if n.startswith("progress_")]
    assert ctx.workspace.status[-1] is None
    assert _pose(cam) == pose
    assert common._MODAL == []
    for job in list(common._ORPHANS):                # the cancelled job winds down; a timer collects it
        assert job.cancel_event.is_set()
        assert job.wait(60) != ext_mod("jobs").RUNNING
    common._collect_orphans()
    no_leaks()


def test_a_failure_in_describe_leaves_no_timer_status_or_moved_camera(ext, tmp_path, monkeypatch):
    bpy = ext
    with_model(bpy, tmp_path)
    cam = bpy.context.scene.camera
    pose = _pose(cam)
    op, reports, moved = _turntable(bpy, tmp_path, "tt_fail", monkeypatch, describe_fails_at=1)
    ctx = _Context(bpy)
    assert op.invoke(ctx, _Event('LEFTMOUSE')) == {'RUNNING_MODAL'}
    end = time.monotonic() + 120
    while True:
        r = op.modal(ctx, _Event('TIMER'))
        if r != {'PASS_THROUGH'}:
            break
        assert time.monotonic() < end
        time.sleep(0.02)
    assert r == {'CANCELLED'} and moved                     # describe had moved the camera, then raised
    assert reports[-1][0] == {'ERROR'} and "describe broke" in reports[-1][1]
    _assert_tidy(bpy, ctx, cam, pose)
    assert op.modal(ctx, _Event('TIMER')) == {'CANCELLED'}  # a stray event after the end does nothing


def test_cancel_and_unregister_mid_run_tidy_up(ext, tmp_path, monkeypatch):
    bpy = ext
    with_model(bpy, tmp_path)
    cam = bpy.context.scene.camera
    pose = _pose(cam)
    # Blender cancels the operator (its window closes, another file opens).
    op, reports, moved = _turntable(bpy, tmp_path, "tt_cancel", monkeypatch)
    ctx = _Context(bpy)
    assert op.invoke(ctx, _Event('LEFTMOUSE')) == {'RUNNING_MODAL'}
    assert _tick_until_moved(op, ctx, moved, cam, pose) is None
    job = op._job
    op.cancel(ctx)
    assert job.cancel_event.is_set()
    _assert_tidy(bpy, ctx, cam, pose)
    # The extension is disabled mid-run: unregister's end_all_modal takes the timer and status text
    # back and puts the camera back, though the operator itself is never called again.
    op, reports, moved = _turntable(bpy, tmp_path, "tt_unreg", monkeypatch)
    ctx = _Context(bpy)
    assert op.invoke(ctx, _Event('LEFTMOUSE')) == {'RUNNING_MODAL'}
    assert _tick_until_moved(op, ctx, moved, cam, pose) is None
    job = op._job
    common = ext_mod("common")
    common.end_all_modal()
    ext_mod("jobs").cancel_all()
    assert job.state != ext_mod("jobs").RUNNING
    _assert_tidy(bpy, ctx, cam, pose)


def test_poll_and_draw_never_collect_or_join_a_job(ext, tmp_path, monkeypatch):
    bpy = ext
    with_model(bpy, tmp_path)
    jobs = ext_mod("jobs")
    release = threading.Event()

    def target(progress, cancel):
        progress({"stage": "training", "elapsed": 1.0, "eta": 1.0})
        release.wait(60)
        return 1

    job = jobs.BackgroundJob("fit", target).start()
    end = time.monotonic() + 60
    while not job.progress:              # what the modal timer does
        job.poll()
        assert time.monotonic() < end
    calls = []
    monkeypatch.setattr(jobs.BackgroundJob, "poll", lambda self: calls.append("poll"))
    monkeypatch.setattr(jobs.BackgroundJob, "wait", lambda self, *a, **k: calls.append("wait"))
    labels, _ = _draw_all(bpy)
    assert any("A fit is running" in t for t in labels)
    assert not bpy.ops.qnet.render.poll() and bpy.ops.qnet.cancel.poll()
    assert calls == []
    release.set()
    job._thread.join(60)                 # ended, not yet collected: no longer busy for poll and draw
    assert ext_mod("common").running_job() is None and bpy.ops.qnet.render.poll()
    monkeypatch.undo()
    assert job.wait(10) == jobs.DONE
    no_leaks()


# -------------------------------------------------------- the stored model
def test_a_renamed_or_duplicated_domain_keeps_its_model(ext, tmp_path):
    bpy = ext
    dom = with_model(bpy, tmp_path)
    sc = bpy.context.scene
    text = dom.qnet.data
    assert dom.qnet.key == ext_mod("state").model_key(text) != ""
    dup = dom.copy()
    sc.collection.objects.link(dup)
    dup.name = "Smoke Copy"
    dom.name = "Renamed"
    for obj in (dup, dom):
        sc.qnet.domain = obj
        assert bpy.ops.qnet.render(method='QNET') == {'FINISHED'}
        assert ext_mod("state").load_json(sc.qnet.last_render)["timings"].keys() == {"qnet"}
    # What matters is the volume: a duplicate moved elsewhere is refused in words.
    dup.location.x += 1.0
    bpy.context.view_layer.update()
    sc.qnet.domain = dup
    msg = run_error(bpy.ops.qnet.render, method='QNET')
    assert "placed elsewhere" in msg and "has been moved, rotated or scaled" in msg
    no_leaks()


def test_a_fit_stores_its_model_on_the_domain_renamed_during_the_fit(ext, tmp_path, monkeypatch):
    bpy = ext
    dom = with_model(bpy, tmp_path)
    dom.qnet.data, dom.qnet.summary = "", ""
    monkeypatch.setattr(ext_mod("common"), "is_batch", lambda context: False)
    op, reports = _modal_operator("QNET_OT_fit", bpy, seconds=1.0, frames='CURRENT')
    ctx = _Context(bpy)
    assert op.invoke(ctx, _Event('LEFTMOUSE')) == {'RUNNING_MODAL'}
    dom.name = "Renamed While Fitting"
    assert _drive(op, ctx, timeout=120) in ({'FINISHED'},)
    assert bpy.data.objects["Renamed While Fitting"].qnet.key
    assert not any("was deleted during the fit" in m for _, m in reports)
    no_leaks()


def test_poll_and_draw_look_at_the_key_not_the_model(ext, tmp_path):
    bpy = ext
    dom = with_model(bpy, tmp_path)
    state = ext_mod("state")
    text = dom.qnet.data
    assert bpy.ops.qnet.turntable.poll()
    dom.qnet.key = ""                     # the key alone says whether there is a model
    assert not bpy.ops.qnet.turntable.poll()
    assert state.model_problem(bpy.context) == "'Domain' has no Q-Net model; fit or import one"
    # A file saved before the key existed: keyed when it is opened.
    path = str(tmp_path / "unkeyed.blend")
    _reopen(bpy, path)
    dom = bpy.data.objects["Domain"]
    assert dom.qnet.data == text and dom.qnet.key == state.model_key(text)
    assert bpy.ops.qnet.turntable.poll()
    dom.qnet.data = ""                    # writing the model keeps the key in step
    assert dom.qnet.key == "" and not bpy.ops.qnet.turntable.poll()


# ------------------------------------------------------------- preferences
@pytest.fixture
def prefs(ext):
    """The extension enabled as an add-on, so its preferences exist (a script's load has none)."""
    bpy = ext
    addons = bpy.context.preferences.addons
    entry = addons.new()
    entry.module = PKG
    try:
        yield entry.preferences
    finally:
        addons.remove(entry)


def test_machine_settings_come_from_the_preferences(ext, prefs, tmp_path):
    bpy = ext
    state = ext_mod("state")
    plume_copy(bpy, tmp_path)
    assert type(prefs).__name__ == "QNET_AP_preferences" and type(prefs).bl_idname == PKG
    for name in ("device", "workers", "torch_python"):
        assert not hasattr(bpy.context.scene.qnet, name)        # no longer stored in every .blend
    prefs.workers, prefs.device = 3, 'CUDA'
    assert state.render_settings(bpy.context, ("dda",))["workers"] == 3
    assert state.fit_kwargs(bpy.context)["device"] == "cuda"
    prefs.workers, prefs.device = 0, 'CPU'
    assert state.render_settings(bpy.context, ("dda",))["workers"] is None
    # a path that is no Python: the fit says so (poll message), and the panel does too
    prefs.torch_python = str(tmp_path)
    assert not bpy.ops.qnet.fit.poll()
    assert "holds no bin/python" in run_error(bpy.ops.qnet.fit)
    labels, _ = _draw_all(bpy)
    assert any("holds no bin/python" in t for t in labels)
    prefs.torch_python = ""
    assert state.fit_python(bpy.context) is None


def test_the_fit_worker_runs_with_the_preferences_python(ext, prefs, tmp_path, monkeypatch):
    """An environment folder whose bin/python records each start and runs this test's Python (which
    has torch): the fit goes through it, even where Blender's own Python has no torch."""
    bpy = ext
    plume_copy(bpy, tmp_path)
    env = tmp_path / "torch_env"
    (env / "bin").mkdir(parents=True)
    marker = tmp_path / "started"
    exe = env / "bin" / "python"
    exe.write_text(f"#!/bin/sh\necho \"$@\" >> '{marker}'\nexec '{sys.executable}' \"$@\"\n")
    exe.chmod(exe.stat().st_mode | stat.S_IXUSR)
    prefs.torch_python = str(env)
    state = ext_mod("state")
    monkeypatch.setitem(state._TORCH, "ok", False)          # Blender's Python: no torch
    assert state.fit_python(bpy.context) == str(exe) and state.torch_available()
    assert bpy.ops.qnet.fit.poll()
    assert bpy.ops.qnet.fit(seconds=1.0) == {'FINISHED'}
    assert "qnet_addon.fitting.worker" in marker.read_text()
    assert bpy.data.objects["Domain"].qnet.key
    no_leaks()


# ----------------------------------------------------------- small things
def _props(bpy):
    state = ext_mod("state")
    ops = [getattr(ext_mod(m), c) for m, c in (("op_jobs", "QNET_OT_fit"), ("op_jobs", "QNET_OT_render"),
                                               ("op_turntable", "QNET_OT_turntable"),
                                               ("op_files", "QNET_OT_save_results"))]
    for cls in [state.QNET_PG_settings, state.QNET_AP_preferences, state.QNET_PG_model]:
        yield cls.__name__, cls.bl_rna.properties
    for cls in ops:
        yield cls.__name__, getattr(bpy.ops.qnet, cls.bl_idname.split(".")[1]).get_rna_type().properties


def test_property_subtypes_units_limits_and_descriptions(ext):
    bpy = ext
    props = dict(_props(bpy))
    render = props["QNET_OT_render"]
    for side in ("width", "height"):
        p = render[side]
        assert p.subtype == 'PIXEL' and p.hard_max == 16384 and p.hard_min < 0     # -5 is refused in words
    tt, s = props["QNET_OT_turntable"], props["QNET_PG_settings"]
    assert tt["step"].subtype == 'ANGLE' and s["turntable_step"].subtype == 'ANGLE'
    assert math.degrees(s["turntable_step"].default) == pytest.approx(2.5)
    assert props["QNET_OT_fit"]["seconds"].unit == 'TIME_ABSOLUTE' and s["seconds"].unit == 'TIME_ABSOLUTE'
    assert s["neurons"].soft_max == 512 and s["bricks"].soft_max == 8
    missing = [f"{owner}.{p.identifier}" for owner, ps in props.items() for p in ps
               if p.type == 'ENUM' and p.identifier != "rna_type" and not p.description]
    assert missing == []


def test_a_turntable_step_typed_in_degrees_gives_those_views(ext, tmp_path):
    bpy = ext
    with_model(bpy, tmp_path)
    bpy.context.scene.qnet.turntable_step = math.radians(120)
    out = tmp_path / "tt_deg"
    assert bpy.ops.qnet.turntable(directory=str(out), width=W, height=H) == {'FINISHED'}
    from qnet_addon.turntable import read_csv
    assert [r["angle_deg"] for r in read_csv(str(out / "turntable_Z.csv"))] == [0.0, 120.0, 240.0]


def test_relative_paths_in_an_unsaved_file_are_refused(ext, tmp_path):
    bpy = ext
    with_model(bpy, tmp_path)
    text = bpy.data.objects["Domain"].qnet.data
    blend = bpy.data.filepath
    bpy.ops.wm.read_factory_settings(use_empty=True)
    with bpy.data.libraries.load(blend, link=False) as (src, dst):
        dst.objects = ["Domain", "Camera"]
    sc = bpy.context.scene
    for obj in dst.objects:
        sc.collection.objects.link(obj)
    sc.camera = bpy.data.objects["Camera"]
    dom = bpy.data.objects["Domain"]
    dom.qnet.data = text
    assert not bpy.data.filepath and sc.qnet.turntable_dir.startswith("//")
    cwd_before = sorted(os.listdir(os.getcwd()))
    assert not bpy.ops.qnet.turntable.poll()
    msg = run_error(bpy.ops.qnet.turntable)
    assert "turntable output folder '//turntable/' is relative to the .blend file, which is not saved yet" in msg
    assert "save the file first or give an absolute path" in msg
    msg = run_error(bpy.ops.qnet.render, method='DDA', filepath="//od.exr")
    assert "The file path '//od.exr' is relative to the .blend file, which is not saved yet" in msg
    msg = run_error(bpy.ops.qnet.export_model, filepath="//m.npz")
    assert "relative to the .blend file" in msg
    labels, _ = _draw_all(bpy)
    assert any("relative to the .blend file" in t for t in labels)
    assert sorted(os.listdir(os.getcwd())) == cwd_before          # nothing landed in the working folder
    no_leaks()


def test_turntable_plots_do_not_pile_up_copies(ext, tmp_path):
    bpy = ext
    with_model(bpy, tmp_path)
    for sub in ("a", "b", "b"):
        out = tmp_path / sub
        assert bpy.ops.qnet.turntable(step=math.pi, directory=str(out), width=W, height=H) == {'FINISHED'}
    plots = sorted(i.name for i in bpy.data.images if "_vs_angle" in i.name)
    assert plots == ["error_vs_angle_Z.png", "time_vs_angle_Z.png"]
    img = bpy.data.images["error_vs_angle_Z.png"]
    assert os.path.samefile(bpy.path.abspath(img.filepath), tmp_path / "b" / "error_vs_angle_Z.png")
    tt = ext_mod("state").load_json(bpy.context.scene.qnet.last_turntable)
    assert tt["plots"] == ["error_vs_angle_Z.png", "time_vs_angle_Z.png"]


def test_the_legend_is_not_drawn_as_editable_colours(ext, tmp_path):
    bpy = ext
    with_model(bpy, tmp_path)
    assert bpy.ops.qnet.render(method='BOTH') == {'FINISHED'}
    labels, log = _draw_all(bpy)
    assert any("legend" in t for t in labels)
    assert not hasattr(bpy.types.WindowManager, "qnet_legend")      # no colour properties to edit
    vmax = bpy.context.scene.qnet.error_max
    ticks = [f"{vmax * x:.3g}" for x in ext_mod("state").LEGEND_STOPS]
    ticks[-1] = ">=" + ticks[-1]
    at = labels.index(ticks[0])
    assert labels[at:at + len(ticks)] == ticks                      # the stops, as labels
