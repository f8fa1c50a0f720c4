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
    """Whether a job runs synchronously: only in background mode (``blender -b``, the bpy module),
    where there is no event loop to run a modal operator and nobody waits on a UI."""
    return bool(bpy.app.background)


class ImageSizeProps:
    """Operator properties for an image size override, shared by render and turntable."""

    # No hard minimum: Blender would turn a typed -5 into 0 (the panel's size) without a word; the core
    # refuses it in words.  The hard maximum is the core's own limit, so the field shows what is allowed.
    width: IntProperty(name="Width", default=0, soft_min=0, max=MAX_IMAGE_SIDE, subtype='PIXEL',
                       options={'SKIP_SAVE'},
                       description="Image width in pixels (0: scene size x the panel's percentage, or the "
                                   "height's aspect)")
    height: IntProperty(name="Height", default=0, soft_min=0, max=MAX_IMAGE_SIDE, subtype='PIXEL',
                        options={'SKIP_SAVE'},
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
    if model and not state.has_model(obj):
        op.report({'ERROR'}, f"'{obj.name}' has no Q-Net model yet; fit one (Fit Model) or import one{otherwise}.")
        return None
    return obj, spec, cam


def running_job():
    """The job still at work, or None, without collecting anything: cheap enough for ``poll`` and
    ``draw`` (which Blender calls many times a second), never joins a thread.  A job whose thread has
    ended counts as done even before its owner collected it."""
    for job in jobs.all_jobs():
        if job.state == jobs.RUNNING and not job.join(0):
            return job
    return None


def no_job_running(cls):
    job = running_job()
    return poll_ok(cls, job and f"A {job.kind} is running; wait for it or cancel it (Esc)")


class _Modal:
    """What a running modal job operator added to Blender (its timer, the status text) and how to undo
    its own changes (``restore``), in plain values, so ``unregister`` can take it all back."""

    def __init__(self, wm, timer, workspace, restore):
        self.wm, self.timer, self.workspace, self.restore = wm, timer, workspace, restore

    def end(self):
        for step in (lambda: self.wm.event_timer_remove(self.timer),
                     lambda: self.workspace is not None and self.workspace.status_text_set(None),
                     self.restore):
            try:
                step()
            except (ReferenceError, RuntimeError, AttributeError):
                pass          # the window or the data went away with the file


_MODAL = []      # _Modal of each running modal job operator
_ORPHANS = []    # jobs cancelled by an operator that ended before them, collected by a timer


def _collect_orphans():
    """bpy.app.timers callback: collect cancelled jobs whose operator is gone, until none is left."""
    for job in list(_ORPHANS):
        if job.poll() != jobs.RUNNING:
            _ORPHANS.remove(job)
    return 0.25 if _ORPHANS else None


def _orphan(job):
    """Cancel ``job``; if it is still winding down (a worker's grace time), let a timer collect it."""
    job.cancel()
    if job.poll() == jobs.RUNNING:
        _ORPHANS.append(job)
        if not bpy.app.timers.is_registered(_collect_orphans):
            bpy.app.timers.register(_collect_orphans, first_interval=0.25, persistent=True)


def cancel_job(job):
    """Cancel ``job`` for good: nobody will collect its result (a file load)."""
    _orphan(job)


def end_all_modal():
    """Remove the timers and status text of modal job operators still running and undo their changes
    (``unregister``, a file load)."""
    while _MODAL:
        _MODAL.pop().end()


def stop_collecting():
    """``unregister``: no timer left behind (``jobs.cancel_all`` joins the jobs themselves)."""
    if bpy.app.timers.is_registered(_collect_orphans):
        bpy.app.timers.unregister(_collect_orphans)
    _ORPHANS.clear()


def _safely(*steps):
    """Run each step; the first exception is returned (after all have run), not raised."""
    first = None
    for step in steps:
        try:
            step()
        except Exception as exc:  # noqa: BLE001 -- tidying up must finish whatever failed
            first = first or exc
    return first


class JobOperatorMixin:
    """Mixin for operators whose work is ``self.task(progress, cancel)``.

    Subclasses define ``prepare(context)`` (read Blender state, return the
    task callable or None after reporting), ``finish(context, result)``
    (write results back on the main thread) and ``job_kind``.

    Where the job runs: in background mode (``blender -b``, the bpy module)
    synchronously, so a script's next line sees the result; with a window,
    always in a :class:`~.jobs.BackgroundJob` polled from a window timer,
    whether the operator was invoked (a button) or executed (a script, the
    Python console): a long job never blocks Blender's UI.  The job operators
    do not carry ``REGISTER``, so neither the redo panel ("Adjust Last
    Operation") nor Repeat Last (Shift+R) re-runs them.
    """

    job_kind = "job"
    _job = None
    _timer = None
    _modal_entry = None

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

    def restorer(self):
        """A callable that undoes what this run changed in Blender data, built from plain values
        (it may run after the operator itself is gone: ``unregister``)."""
        return lambda: None

    # -- entry points
    def _prepare(self, context):
        """``prepare``, with a bad setting it raises as one report (None)."""
        try:
            return self.prepare(context)
        except ValueError as exc:           # QNetError included: a setting the core refused
            self.report({'ERROR'}, sentence(exc))
            return None

    def invoke(self, context, event):
        return self.execute(context)

    def execute(self, context):
        if is_batch(context):
            return self._run_here(context)
        if context.window is None:
            self.report({'ERROR'}, f"The {self.job_kind} runs in the background of a Blender window; start it "
                                   "from the Q-Net panel, or run the script with blender -b.")
            return {'CANCELLED'}
        return self._start_modal(context)

    # -- synchronous (background mode)
    def _run_here(self, context):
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

    # -- background (a window)
    def _start_modal(self, context):
        task = self._prepare(context)
        if task is None:
            self.cleanup(context)
            return {'CANCELLED'}
        wm = context.window_manager
        self._job = jobs.BackgroundJob(self.job_kind, task).start()
        try:
            self._timer = wm.event_timer_add(0.1, window=context.window)
            self._modal_entry = _Modal(wm, self._timer, context.workspace, self.restorer())
            _MODAL.append(self._modal_entry)
            wm.modal_handler_add(self)
        except Exception as exc:  # noqa: BLE001
            self._stop(context)
            self.report({'ERROR'}, sentence(exc))
            return {'CANCELLED'}
        return {'RUNNING_MODAL'}

    def _stop(self, context):
        """End the modal run: the timer and status text go, a job still running is cancelled, the
        operator's changes are undone.  Every step runs even if one fails."""
        job, self._job = self._job, None
        entry, self._modal_entry = self._modal_entry, None
        self._timer = None

        def end_entry():
            if entry is not None:
                if entry in _MODAL:
                    _MODAL.remove(entry)
                entry.restore = lambda: None      # cleanup() below restores, with the live context
                entry.end()

        _safely(end_entry,
                lambda: job is not None and job.poll() == jobs.RUNNING and _orphan(job),
                lambda: self.cleanup(context),
                lambda: tag_redraw(context))

    def cancel(self, context):
        """Blender ends the operator (the window closes, another file opens): stop the job, tidy up."""
        self._stop(context)

    def modal(self, context, event):
        job = self._job
        if job is None or self._timer is None:      # the extension was disabled meanwhile
            return {'CANCELLED'}
        done = True
        try:
            if event.type == 'ESC' and event.value == 'PRESS':
                job.cancel()
                done = False
                return {'RUNNING_MODAL'}
            if event.type != 'TIMER':
                done = False
                return {'PASS_THROUGH'}
            state_ = job.poll()
            if state_ == jobs.RUNNING:
                if context.workspace is not None:
                    context.workspace.status_text_set(self.describe(job))
                tag_redraw(context)
                done = False
                return {'PASS_THROUGH'}
            if state_ == jobs.DONE:
                return self._finish(context, job.result)
            if state_ == jobs.CANCELLED:
                self.report({'WARNING'}, f"The {self.job_kind} was cancelled; previous results are unchanged.")
            else:
                self.report({'ERROR'}, sentence(job.error))
            return {'CANCELLED'}
        except Exception as exc:  # noqa: BLE001 -- a failure while watching the job ends it, in words
            done = True
            self.report({'ERROR'}, sentence(exc))
            return {'CANCELLED'}
        finally:
            if done:
                self._stop(context)
