"""Optional dependency: PyTorch (for fitting), installed on request into the
extension's own user directory, never into Blender's Python."""

import os
import subprocess
import sys
import threading

import bpy
from bpy.types import Operator

from ..qnet_addon import jobs
from . import state
from .common import no_job_running, poll_ok

TORCH_SPEC = "torch==2.13.0"
TORCH_INDEX = "https://download.pytorch.org/whl/cpu"
_OFFLINE = "Online access is off; allow it in Preferences > System > Network"
TORCH_SIZE = "about 200 MB to download (CPU build; about 1 GB once installed)"

_ADDED = []


def _root_package():
    return __package__.rpartition(".")[0]


def site_packages(create=False):
    """The extension's user site-packages folder, or None outside an installed extension."""
    try:
        return bpy.utils.extension_path_user(_root_package(), path="site-packages", create=create)
    except (ValueError, RuntimeError, AttributeError, TypeError):
        return None


def add_site_packages():
    path = site_packages(create=False)
    if path and os.path.isdir(path) and path not in sys.path:
        sys.path.append(path)
        _ADDED.append(path)
        state.torch_available(refresh=True)


def remove_site_packages():
    while _ADDED:
        path = _ADDED.pop()
        while path in sys.path:
            sys.path.remove(path)


def _pip_task(target):
    def task(progress, cancel):
        env = dict(os.environ, PYTHONNOUSERSITE="1")
        progress({"stage": "checking pip"})
        if subprocess.run([sys.executable, "-m", "pip", "--version"], capture_output=True, env=env).returncode:
            subprocess.run([sys.executable, "-m", "ensurepip", "--upgrade"], capture_output=True, env=env, check=True)
        progress({"stage": f"downloading {TORCH_SPEC} ({TORCH_SIZE})"})
        cmd = [sys.executable, "-m", "pip", "install", "--no-input", "--disable-pip-version-check",
               "--target", target, "--index-url", TORCH_INDEX, TORCH_SPEC]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, text=True)
        try:
            while proc.poll() is None:
                if cancel.wait(0.2):
                    proc.terminate()
                    proc.wait(10)
                    raise jobs.JobCancelled("cancelled")
            err = proc.stderr.read() if proc.stderr else ""
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            if proc.stderr:
                proc.stderr.close()
        if proc.returncode:
            last = (err.strip().splitlines() or ["pip failed"])[-1]
            raise RuntimeError(f"pip could not install {TORCH_SPEC} ({last})")
        return target
    return task


_INSTALL = {}          # "job": the running download, "message": how the last one ended


def install_message():
    return _INSTALL.get("message", "")


def _poll_install():
    """bpy.app.timers callback: watch the download, finish it on the main thread."""
    job = _INSTALL.get("job")
    if job is None:
        return None
    state_ = job.poll()
    state.tag_redraw()
    if state_ == jobs.RUNNING:
        return 0.5
    del _INSTALL["job"]
    _INSTALL["message"] = _finish_install(job.state, job.error)
    return None


def _finish_install(state_, error):
    from .common import sentence
    if state_ == jobs.DONE:
        add_site_packages()
        if state.torch_available(refresh=True):
            return "PyTorch is installed; fitting is available."
        return "PyTorch was downloaded but cannot be imported; restart Blender and try again."
    if state_ == jobs.CANCELLED:
        return "The PyTorch installation was cancelled."
    return sentence(error)


def stop_install_timer():
    if bpy.app.timers.is_registered(_poll_install):
        bpy.app.timers.unregister(_poll_install)
    _INSTALL.clear()


class QNET_OT_install_torch(Operator):
    bl_idname = "qnet.install_torch"
    bl_label = "Install PyTorch"
    bl_description = "Download PyTorch (needed for fitting) into this extension's user folder"
    bl_options = {'REGISTER'}

    @classmethod
    def poll(cls, context):
        return poll_ok(cls, "PyTorch is already installed" if state.torch_available() else None,
                       None if bpy.app.online_access else _OFFLINE) and no_job_running(cls)

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        return context.window_manager.invoke_props_dialog(self, width=420, title="Install PyTorch?",
                                                          confirm_text="Download and Install")

    def draw(self, context):
        col = self.layout.column(align=True)
        col.label(text=f"Fitting needs PyTorch: {TORCH_SIZE}.")
        col.label(text=f"From {TORCH_INDEX}")
        col.label(text="Into this extension's user folder (removed with it).")

    def execute(self, context):
        if not bpy.app.online_access:
            self.report({'ERROR'}, _OFFLINE + " and try again.")
            return {'CANCELLED'}
        target = site_packages(create=True)
        if target is None:
            self.report({'ERROR'}, "PyTorch can only be installed into an installed extension; install the "
                                   "extension from its .zip first.")
            return {'CANCELLED'}
        task = _pip_task(target)
        if bpy.app.background or context.window is None:
            try:
                task(lambda info: None, threading.Event())
            except Exception as exc:  # noqa: BLE001
                msg = _finish_install(jobs.FAILED, exc)
            else:
                msg = _finish_install(jobs.DONE, None)
            ok = msg.startswith("PyTorch is installed")
            self.report({'INFO'} if ok else {'ERROR'}, msg)
            return {'FINISHED'} if ok else {'CANCELLED'}
        # In the UI the download runs in the background, watched by a bpy.app.timers callback.
        _INSTALL["job"] = jobs.BackgroundJob("installation", task).start()
        _INSTALL.pop("message", None)
        bpy.app.timers.register(_poll_install, first_interval=0.5)
        self.report({'INFO'}, "Downloading PyTorch in the background; the Q-Net panel shows progress.")
        return {'FINISHED'}


CLASSES = (QNET_OT_install_torch,)
