"""Bad settings and Ctrl-C at the operators (issue 11), on the bpy module: one report, nothing changed.

Blender clamps a typed value to a property's hard min/max without a word, so the operators' sizes
and budgets have no hard minimum and the core refuses a negative one in a sentence; the image sides'
hard maximum is the core's own limit, so the field itself shows what is allowed."""
import glob
import os
import signal
import tempfile
import threading

import pytest

from tests.test_operators import ext, ext_mod, no_leaks, plume_copy, run_error, with_model  # noqa: F401


def test_settings_blender_would_clamp_are_refused_in_words(ext, tmp_path):
    bpy = ext
    plume_copy(bpy, tmp_path)
    sc = bpy.context.scene
    last = sc.qnet.last_render
    assert "time budget is -1 s" in run_error(bpy.ops.qnet.fit, seconds=-1)
    assert "image width is -5" in run_error(bpy.ops.qnet.render, method='DDA', width=-5, height=10)
    # the fields stop at the core's limit (16384, shown as the field's maximum): a typed 100000 shows as
    # 16384, and the core's words for larger sizes are the API's (test_bad_input_api)
    for side in ("width", "height"):
        assert bpy.ops.qnet.render.get_rna_type().properties[side].hard_max == 16384
    msg = run_error(bpy.ops.qnet.render, method='DDA', filepath="//od_####.png")
    assert "must end in .exr" in msg
    assert glob.glob(str(tmp_path / "plume" / "od_*")) == []
    (tmp_path / "afile").write_text("x")
    assert "is a file, not a folder" in run_error(bpy.ops.qnet.render, method='DDA',
                                                  filepath=str(tmp_path / "afile" / "od.exr"))
    assert sc.qnet.last_render == last
    no_leaks()
    # one side given: the other follows the scene's aspect ratio (the height was ignored before)
    assert bpy.ops.qnet.render(method='DDA', width=16) == {'FINISHED'}
    size = ext_mod("state").load_json(sc.qnet.last_render)["size"]
    assert size == [16, 12]


def test_ctrl_c_during_a_synchronous_fit_is_a_cancel(ext, tmp_path):
    # was: RuntimeError: Error: Python: Traceback ... KeyboardInterrupt
    bpy = ext
    dom = with_model(bpy, tmp_path)
    model = dom.qnet.data
    # a target no fit meets, so the fit runs its whole budget and the interrupt
    # finds it running (a fit that meets the panel's 3 % can end before the
    # watcher has seen its worker)
    bpy.context.scene.qnet.target_error = 0.001
    pattern = os.path.join(tempfile.gettempdir(), f"qnet_fit_{os.getpid()}_*")
    stop = threading.Event()

    def interrupt_once_the_worker_runs():
        while not stop.is_set():
            if glob.glob(pattern):
                os.kill(os.getpid(), signal.SIGINT)
                return
            stop.wait(0.02)

    # Ctrl-C as an interactive session has it: a process started in the background
    # (nohup, `cmd &` in a script; some CI runners) begins with SIGINT ignored
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    t = threading.Thread(target=interrupt_once_the_worker_runs)
    t.start()
    try:
        assert bpy.ops.qnet.fit(seconds=30) == {'CANCELLED'}
    finally:
        stop.set()
        t.join()
        signal.signal(signal.SIGINT, previous)
    assert bpy.data.objects["Domain"].qnet.data == model
    assert glob.glob(pattern) == []
    no_leaks()


def test_camera_inside_the_domain_says_what_an_operator_user_can_do(ext, tmp_path):
    # the core's sentence suggests allow_inside, which no operator has
    bpy = ext
    plume_copy(bpy, tmp_path)
    sc = bpy.context.scene
    dom = bpy.data.objects["Domain"]
    corners = [dom.matrix_world @ __import__("mathutils").Vector(c) for c in dom.bound_box]
    sc.camera.location = sum(corners, __import__("mathutils").Vector()) / 8
    msg = run_error(bpy.ops.qnet.render, method='DDA')
    assert "inside the smoke domain's bounds; move the camera outside" in msg and "allow_inside" not in msg
    no_leaks()
