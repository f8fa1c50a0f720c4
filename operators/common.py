"""What every job operator shares: run a task in the background (modal + timer)
or synchronously (batch), show progress, cancel with Esc, report one sentence."""

import threading

import bpy
from bpy.props import IntProperty

from ..qnet_addon import jobs
from ..qnet_addon.errors import is_cancel
from ..qnet_addon.limits import MAX_IMAGE_SIDE
from . import state
from .state import tag_redraw


def sentence(exc):
    """One sentence for the user from an exception."""
    from ..qnet_addon.errors import CameraInside, QNetError

    if isinstance(exc, CameraInside):      # the core's sentence names allow_inside, which no operator has
        return "The camera is inside the smoke domain's bounds; move the camera outside the domain and render again."
    if isinstance(exc, (QNetError, ValueError)) and str(exc):
        text = str(exc)
    else:
        text = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    text = text.strip()
    if text and text[-1] not in ".!?":
        text += "."
    return text


def is_batch(context):
    return bpy.app.background or context.window is None


class ImageSizeProps:
    """Operator properties for an image size override, shared by render and turntable."""

    # No hard min/max: Blender would clamp a typed -5 or 100000 silently; the core refuses them in words.
    width: IntProperty(name="Width", default=0, soft_min=0, soft_max=MAX_IMAGE_SIDE, options={'SKIP_SAVE'},
                       description="Image width in pixels (0: scene size x the panel's percentage, or the "
                                   "height's aspect)")
    height: IntProperty(name="Height", default=0, soft_min=0, soft_max=MAX_IMAGE_SIDE, options={'SKIP_SAVE'},
                        description="Image height in pixels (0: scene size x the panel's percentage, or the "
                                    "width's aspect)")


def poll_ok(cls, *problems):
    """An operator's poll result for ``problems`` (sentences, or None/"" for none):
    False with Blender's poll message set to the first one, so the tooltip says why."""
    for problem in problems:
        if problem:
            cls.poll_message_set(problem)
            return False
    return True


class NeedsDomain:
    """Operators that act on the smoke domain: greyed out, with the reason, while there is none."""

    @classmethod
    def poll(cls, context):
        return poll_ok(cls, state.domain_problem(context))


def job_inputs(op, context, camera=False, model=False, otherwise=""):
    """``(domain object, domain spec, camera spec or None)`` for a job operator's ``prepare``, or None after
    reporting one sentence: a domain whose settings cannot be read, a camera that cannot be used, or (with
    ``model``) no model yet (``otherwise``: what else the user can do)."""
    obj = state.resolve_domain(context)
    try:
        spec = state.domain_spec(obj)
        cam = state.camera_spec(context) if camera else None
    except ValueError as exc:
        op.report({'ERROR'}, sentence(exc))
        return None
    if model and not obj.qnet.data:
        op.report({'ERROR'}, f"'{obj.name}' has no Q-Net model yet; fit one (Fit Model) or import one{otherwise}.")
        return None
    return obj, spec, cam


def no_job_running(cls):
    job = jobs.active()
    return poll_ok(cls, job and f"A {job.kind} is running; wait for it or cancel it (Esc)")


_MODAL = []    # (window_manager, timer, workspace) of running modal job operators


def end_all_modal():
    """Remove the timers and progress of modal job operators still running (``unregister``)."""
    while _MODAL:
        wm, timer, workspace = _MODAL.pop()
        try:
            wm.event_timer_remove(timer)
            wm.progress_end()
            if workspace is not None:
                workspace.status_text_set(None)
        except (ReferenceError, RuntimeError):
            pass


class JobOperatorMixin:
    """Mixin for operators whose work is ``self.task(progress, cancel)``.

    Subclasses define ``prepare(context)`` (read Blender state, return the
    task callable or None after reporting), ``finish(context, result)``
    (write results back on the main thread) and ``job_kind``.  ``execute``
    runs synchronously (batch mode, scripts); ``invoke`` runs the task in a
    :class:`~.jobs.BackgroundJob` and polls it from a window timer.
    """

    job_kind = "job"
    _job = None
    _timer = None

    # -- to override
    def prepare(self, context):
        raise NotImplementedError

    def finish(self, context, result):
        raise NotImplementedError

    def describe(self, job):
        p = job.progress
        stage = p.get("stage") or "working"
        return f"Q-Net {self.job_kind}: {stage} (Esc to cancel)"

    def cleanup(self, context):
        """Called after success, error and cancel alike (restore state)."""

    # -- synchronous
    def _prepare(self, context):
        """``prepare``, with a bad setting it raises as one report (None)."""
        try:
            return self.prepare(context)
        except ValueError as exc:           # QNetError included: a setting the core refused
            self.report({'ERROR'}, sentence(exc))
            return None

    def execute(self, context):
        task = self._prepare(context)
        if task is None:
            self.cleanup(context)
            return {'CANCELLED'}
        try:
            result = task(lambda info: None, threading.Event())
        except KeyboardInterrupt:
            # Ctrl-C in a script or batch run: a cancel (the worker is gone; procs.run reaped it)
            self.cleanup(context)
            self.report({'WARNING'}, f"The {self.job_kind} was interrupted (Ctrl-C); previous results are "
                                     "unchanged.")
            return {'CANCELLED'}
        except Exception as exc:  # noqa: BLE001 -- every failure becomes one report
            self.cleanup(context)
            if is_cancel(exc):
                self.report({'WARNING'}, f"The {self.job_kind} was cancelled; previous results are unchanged.")
            else:
                self.report({'ERROR'}, sentence(exc))
            return {'CANCELLED'}
        try:
            return self._finish(context, result)
        finally:
            self.cleanup(context)

    def _finish(self, context, result):
        try:
            return self.finish(context, result)
        except Exception as exc:  # noqa: BLE001 -- writing results back failed: one report, no traceback
            self.report({'ERROR'}, sentence(exc))
            return {'CANCELLED'}

    # -- background
    def invoke(self, context, event):
        if is_batch(context):
            return self.execute(context)
        task = self._prepare(context)
        if task is None:
            self.cleanup(context)
            return {'CANCELLED'}
        self._job = jobs.BackgroundJob(self.job_kind, task).start()
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        _MODAL.append((wm, self._timer, context.workspace))
        wm.modal_handler_add(self)
        wm.progress_begin(0, 1000)
        return {'RUNNING_MODAL'}

    def _end_modal(self, context):
        wm = context.window_manager
        if self._timer is not None:
            for entry in list(_MODAL):
                if entry[1] is self._timer:
                    _MODAL.remove(entry)
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)
        tag_redraw(context)

    def modal(self, context, event):
        job = self._job
        if job is None or self._timer is None:      # the extension was disabled meanwhile
            return {'CANCELLED'}
        if event.type == 'ESC' and event.value == 'PRESS':
            job.cancel()
            return {'RUNNING_MODAL'}
        if event.type != 'TIMER':
            return {'PASS_THROUGH'}
        state = job.poll()
        if state == jobs.RUNNING:
            context.window_manager.progress_update(int(1000 * job.fraction()))
            if context.workspace is not None:
                context.workspace.status_text_set(self.describe(job))
            tag_redraw(context)
            return {'PASS_THROUGH'}
        self._end_modal(context)
        self._job = None
        if state == jobs.DONE:
            try:
                return self._finish(context, job.result)
            finally:
                self.cleanup(context)
        self.cleanup(context)
        if state == jobs.CANCELLED:
            self.report({'WARNING'}, f"The {self.job_kind} was cancelled; previous results are unchanged.")
        else:
            self.report({'ERROR'}, sentence(job.error))
        return {'CANCELLED'}
