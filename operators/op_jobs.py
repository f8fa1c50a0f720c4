"""Fit, render, read and cancel: the operators that run core jobs."""

import json
import math
import os

import bpy
from bpy.props import EnumProperty, StringProperty
from bpy.types import Operator

from . import state
from ..qnet_addon import tasks as work
from .common import (ImageSizeProps, JobOperatorMixin, NeedsDomain, job_inputs, no_job_running, poll_ok, running_job,
                     sentence)


def _fmt_s(v):
    return f"{v:.1f} s" if v is not None else "?"


class QNET_OT_read_source(NeedsDomain, Operator):
    bl_idname = "qnet.read_source"
    bl_label = "Read Smoke Cache"
    bl_description = "Read the smoke domain's cached frame and show its resolution, bounds, active voxels and memory"
    bl_options = {'REGISTER', 'UNDO'}

    def execute(self, context):
        obj = state.resolve_domain(context)
        frame = state.current_frame(context)
        try:
            vol = work.load_volume(state.domain_spec(obj), frame)
        except Exception as exc:  # noqa: BLE001
            self.report({'ERROR'}, sentence(exc))
            return {'CANCELLED'}
        info = work.source_info(vol)
        obj.qnet.source = json.dumps(info)
        state.tag_redraw(context)
        self.report({'INFO'}, f"Read frame {frame} of '{obj.name}': grid {'x'.join(map(str, info['shape']))}, "
                              f"{info['active_voxels']} active voxels.")
        return {'FINISHED'}


class QNET_OT_fit(JobOperatorMixin, Operator):
    bl_idname = "qnet.fit"
    bl_label = "Fit Model"
    bl_description = ("Train a Q-Net model of the smoke domain's density at the current frame, or of every frame "
                      "of a range, in the background")
    bl_options = {'UNDO'}        # no REGISTER: the redo panel and Repeat Last would re-run the fit (JobOperatorMixin)
    job_kind = "fit"

    # soft_min, not min: Blender would turn a typed -1 into 0 (the panel's setting) without a word.
    seconds: bpy.props.FloatProperty(
        name="Time Budget", default=0.0, soft_min=0.0, unit='TIME_ABSOLUTE', options={'SKIP_SAVE'},
        description="Seconds for the fit of each frame (0: the panel's setting)")
    frames: EnumProperty(
        name="Frames", default='SETTINGS', options={'SKIP_SAVE'},
        description="Which frames to fit: the panel's choice, the Source frame, or a frame range",
        items=[('SETTINGS', "Panel Setting", "Fit the frames chosen in the panel")] + state.FIT_RANGE_ITEMS)

    @classmethod
    def poll(cls, context):
        return poll_ok(cls, state.domain_problem(context), state.torch_problem(context)) and no_job_running(cls)

    def prepare(self, context):
        inputs = job_inputs(self, context)
        if inputs is None:
            return None
        obj, spec, _ = inputs
        try:
            frames = state.fit_frame_list(context, None if self.frames == 'SETTINGS' else self.frames)
        except ValueError as exc:
            self.report({'ERROR'}, sentence(exc))
            return None
        frame = state.current_frame(context)
        kwargs = state.fit_kwargs(context)
        python = state.fit_python(context)       # the preferences' PyTorch environment, or None
        if not (self.seconds >= 0 and math.isfinite(self.seconds)):
            self.report({'ERROR'}, f"The time budget is {self.seconds:g} s; give a positive number of seconds "
                                   "(0: the panel's setting).")
            return None
        if self.seconds > 0:
            kwargs["seconds"] = float(self.seconds)
        self._target, self._uid = obj.name, state.object_uid(obj)
        self._budget = kwargs["seconds"]
        self._frames = frames

        if frames is not None:
            def task(progress, cancel):
                return work.fit_frames_task(spec, frames, kwargs, progress, cancel, python=python)
            return task

        def task(progress, cancel):
            return work.fit_task(spec, frame, kwargs, progress, cancel, python=python)
        return task

    def describe(self, job):
        p = job.progress
        head = f"Q-Net fit of '{self._target}'"
        if "frames" in p:
            head += f", frame {p.get('frame')} ({p.get('frame_index')} of {p['frames']})"
        stage = p.get("stage")
        if stage == "starting":
            return f"{head}: starting the fit worker (Esc to cancel)"
        if stage == "reading":
            return f"{head}: reading the cache (Esc to cancel)"
        rmse = p.get("rmse")
        err = f", RMSE {rmse:.4g}" if isinstance(rmse, (int, float)) else ""
        if "frames" in p:
            return (f"{head}: {_fmt_s(p.get('frame_elapsed'))} of {self._budget:.0f} s, iteration "
                    f"{p.get('iteration', 0)}{err}; about {_fmt_s(p.get('eta'))} left for the range (Esc to cancel)")
        return (f"{head}: {_fmt_s(p.get('elapsed'))} of {self._budget:.0f} s, "
                f"iteration {p.get('iteration', 0)}{err} (Esc to cancel)")

    def finish(self, context, result):
        obj = state.object_by_uid(self._uid)      # renamed during the fit: still the same object
        if obj is None:
            self.report({'ERROR'}, f"The domain '{self._target}' was deleted during the fit; nothing was stored.")
            return {'CANCELLED'}
        obj.qnet.data = result["model"]
        obj.qnet.summary = json.dumps(result["summary"])
        if self._frames is not None:            # a proxy sequence: the Source box keeps what was read
            level, msg = work.fit_frames_message(obj.name, result)
            self.report({level}, msg)
            state.tag_redraw(context)
            return {'FINISHED'}
        obj.qnet.source = json.dumps(result["source"])
        s = result["summary"]
        rel = s.get("rmse_rel")
        rel_txt = f" ({100 * rel:.2f} % of the maximum)" if isinstance(rel, (int, float)) else ""
        msg = (f"Fitted '{obj.name}' frame {s.get('frame')}: density RMSE {s.get('rmse', 0):.4g}"
               f"{rel_txt}, {s['floats']} floats for {s['voxel_floats']} voxels.")
        if s.get("target_met") is False and isinstance(s.get("target_rmse"), (int, float)):
            # a shortfall is never silent: say the target and what was reached
            why = s.get("shortfall") or "the time budget ran out; give the fit more time or a larger target error"
            self.report({'WARNING'}, f"{msg} The target {s['target_rmse']:.4g} was NOT met: {why}.")
        else:
            self.report({'INFO'}, msg)
        state.tag_redraw(context)
        return {'FINISHED'}


def _path_options():
    opts = {'SKIP_SAVE', 'PATH_SUPPORTS_BLEND_RELATIVE'}
    try:  # Blender 4.5+ knows this flag; 4.2 raises TypeError for it.
        StringProperty(options=opts)
    except TypeError:
        opts = {'SKIP_SAVE'}
    return opts


_PATH_OPTIONS = _path_options()


class QNET_OT_render(ImageSizeProps, JobOperatorMixin, Operator):
    bl_idname = "qnet.render"
    bl_label = "Render Optical Depth"
    bl_description = "Render optical depth from the active camera with Q-Net, DDA or both, in the background"
    bl_options = {'UNDO'}        # no REGISTER: see QNET_OT_fit
    job_kind = "render"

    method: EnumProperty(
        name="Method", default='SETTINGS', options={'SKIP_SAVE'},
        description="How to render the optical depth (the panel's method unless set)",
        items=[('SETTINGS', "Panel Setting", "Use the method chosen in the panel")] + state.METHOD_ITEMS)
    filepath: StringProperty(
        name="File Path", default="", subtype='FILE_PATH', options=_PATH_OPTIONS,
        description="Also save the results as OpenEXR here ('//' = the .blend's folder, '#' = frame digits)")

    @classmethod
    def poll(cls, context):
        return poll_ok(cls, state.domain_problem(context), state.camera_problem(context)) and no_job_running(cls)

    def prepare(self, context):
        s = state.settings(context)
        method = s.method if self.method == 'SETTINGS' else self.method
        methods = state.methods_of(method)
        problem = state.relative_path_problem(self.filepath, "file path")
        if problem:
            self.report({'ERROR'}, problem + ".")
            return None
        inputs = job_inputs(self, context, camera=True, model=state.needs_model(method), otherwise=", or render with DDA")
        if inputs is None:
            return None
        obj, spec, cam = inputs
        frame = state.current_frame(context)
        settings = state.render_settings(context, methods, self.width, self.height)
        if self.filepath:
            # checked now, not after the render: an EXR is what is written, and where must be writable
            path = work.expand_frame_path(self.filepath, frame, state.blend_dir())
            if os.path.splitext(path)[1].lower() != ".exr":
                self.report({'ERROR'}, f"The file path {self.filepath!r} must end in .exr: the results are saved "
                                       "as OpenEXR.")
                return None
            from ..qnet_addon.io.outputs import check_writable
            check_writable(path, "file path")
        model = obj.qnet.data
        self._target = obj.name
        self._transmittance = s.output == 'TRANSMITTANCE'
        self._frame = frame

        def task(progress, cancel):
            return work.render_task(spec, frame, cam, model, settings, progress, cancel)
        return task

    def describe(self, job):
        return f"Q-Net render of '{self._target}': {job.progress.get('stage', 'rendering')} (Esc to cancel)"

    def finish(self, context, result):
        images = result["images"]
        # Write the file first: a bad path must leave the previous images intact too.
        if self.filepath:
            from ..qnet_addon.io.imageio import write_exr
            path = work.expand_frame_path(self.filepath, self._frame, state.blend_dir())
            try:
                os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
                write_exr(path, work.exr_channels(images, result.get("overlay"), result.get("rel_error"),
                                                  self._transmittance))
            except Exception as exc:  # noqa: BLE001
                self.report({'ERROR'}, f"Could not write {path!r}: {sentence(exc)}")
                return {'CANCELLED'}
        import numpy as np
        for m, tau in images.items():
            state.write_image(state.IMAGE_NAMES[m], np.exp(-tau) if self._transmittance else tau)
        if "overlay" in result:
            state.write_image(state.IMAGE_NAMES["error"], result["overlay"])
        summary = work.render_summary(result)
        summary["values"] = "transmittance" if self._transmittance else "tau"
        context.scene.qnet.last_render = json.dumps(summary)
        t = ", ".join(f"{work.method_label(m)} {v:.3f} s" for m, v in summary["timings"].items())
        msg = f"Rendered '{self._target}' frame {self._frame} at {summary['size'][0]}x{summary['size'][1]}: {t}"
        if "metrics" in summary:
            k = f"{summary['slack']:g}"
            mre = summary["metrics"].get(f"mre_{k}")
            if mre is not None:
                msg += f"; MRE {mre:.4f} (slack {k})"
        self.report({'INFO'}, msg + ".")
        state.tag_redraw(context)
        return {'FINISHED'}


class QNET_OT_cancel(Operator):
    bl_idname = "qnet.cancel"
    bl_label = "Cancel Q-Net Job"
    bl_description = "Cancel the running fit, render or turntable; previous results stay as they were"
    bl_options = {'REGISTER'}

    @classmethod
    def poll(cls, context):
        return poll_ok(cls, None if running_job() else "No Q-Net job is running")

    def execute(self, context):
        job = running_job()
        if job is not None:
            job.cancel()
            self.report({'INFO'}, f"Cancelling the {job.kind}.")
        return {'FINISHED'}


CLASSES = (QNET_OT_read_source, QNET_OT_fit, QNET_OT_render, QNET_OT_cancel)
