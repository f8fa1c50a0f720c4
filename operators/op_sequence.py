"""``qnet.sequence``: a frame range on Dask, from a batch run (``blender -b file.blend --python-expr``).

The operator only translates the open file's domain, camera and panel settings into a scene
file and the core's command line (``python -m qnet_addon sequence``, :mod:`qnet_addon.distributed`),
and runs it in a child process with the extension's interpreter and import path: the Dask
workers then import the core by its own name, as they do on a farm's nodes.  It blocks, so it
refuses to run where a window is open; the panel's Fit covers frame ranges on this machine.
"""
import json
import os
import subprocess
import sys

import bpy
from bpy.props import BoolProperty, IntProperty, StringProperty

from ..qnet_addon import procs
from . import state
from .op_jobs import _PATH_OPTIONS
from .common import is_batch, poll_ok, sentence


def _frames(op, context):
    """The frames to run: the operator's range, else the panel's fit range, else the scene's."""
    if op.frame_start >= 0 or op.frame_end >= 0:
        first = op.frame_start if op.frame_start >= 0 else context.scene.frame_start
        last = op.frame_end if op.frame_end >= 0 else context.scene.frame_end
        if last < first:
            raise ValueError(f"The frame range {first}-{last} ends before it starts; give frame_end >= frame_start.")
        return first, last
    frames = state.fit_frame_list(context) or state.fit_frame_list(context, 'SCENE')
    return frames[0], frames[-1]


def command(op, context, scene_json):
    """The core's command line for this operator's settings (a list of arguments)."""
    s = state.settings(context)
    first, last = _frames(op, context)
    fit = state.fit_kwargs(context)
    w, h = state.render_size(context)
    out = bpy.path.abspath(op.directory)
    cmd = [procs.python_executable(), "-m", "qnet_addon", "sequence", scene_json, "--frames", f"{first}-{last}",
           "-o", out, "--seconds", repr(float(fit["seconds"])), "--resolution", f"{w}x{h}",
           "--interpolation", s.interpolation.lower(), "--density-multiplier", repr(float(s.density_multiplier)),
           "--slack", repr(float(s.slack))]
    cmd += ["--neurons", str(fit["neurons"])]
    cmd += ["--bricks", "auto" if fit["bricks"] == "auto" else str(fit["bricks"] or 1)]
    if "target_fraction" in fit:
        cmd += ["--target-fraction", repr(float(fit["target_fraction"]))]
    if op.scheduler:
        cmd += ["--scheduler", op.scheduler]
    if op.workers:
        cmd += ["--workers", str(op.workers)]
    if op.chunk:
        cmd += ["--chunk", str(op.chunk)]
    if op.send_data:
        cmd.append("--send-data")
    if op.restart:
        cmd.append("--restart")
    return cmd, out


class QNET_OT_sequence(bpy.types.Operator):
    """Fit and render a frame range on a Dask cluster (a local one unless given a scheduler address);
    batch runs only: blender -b file.blend --python-expr "import bpy; bpy.ops.qnet.sequence(...)\""""

    bl_idname = "qnet.sequence"
    bl_label = "Fit & Render Sequence on Dask"
    bl_options = {'INTERNAL'}

    frame_start: IntProperty(name="First Frame", default=-1, min=-1,
                             description="First frame (-1: the panel's fit range, else the scene's)")
    frame_end: IntProperty(name="Last Frame", default=-1, min=-1,
                           description="Last frame (-1: the panel's fit range, else the scene's)")
    directory: StringProperty(name="Folder", default="//od_sequence", subtype='DIR_PATH', options=_PATH_OPTIONS,
                              description="Where the models, tau EXRs, error maps and sequence.json go")
    scheduler: StringProperty(name="Scheduler", default="",
                              description="A Dask scheduler address, e.g. tcp://farm:8786 (empty: "
                                          "$DASK_SCHEDULER_ADDRESS, else a local cluster)")
    workers: IntProperty(name="Local Workers", default=0, min=0,
                         description="Worker processes of the local cluster (0: one per core)")
    chunk: IntProperty(name="Chunk", default=0, min=0,
                       description="Frames per warm-started chain (0: the frames / the workers)")
    send_data: BoolProperty(name="Send Data", default=False,
                            description="Send each frame's cache files to the workers, for workers that "
                                        "cannot see the cache's folder")
    restart: BoolProperty(name="Restart", default=False,
                          description="Redo every frame (default: skip frames whose outputs match their inputs)")

    @classmethod
    def poll(cls, context):
        window = None if is_batch(context) else (
            "A Dask sequence blocks until the last frame, so it runs from a batch run: blender -b file.blend "
            "--python-expr \"import bpy; bpy.ops.qnet.sequence()\"; in a window, use Fit with a frame range")
        return poll_ok(cls, window, state.domain_problem(context), state.camera_problem(context))

    def execute(self, context):
        if self.directory.startswith("//") and not bpy.data.filepath:
            self.report({'ERROR'}, "The folder is relative to the .blend (//), which is not saved; save the file "
                                   "or give an absolute folder.")
            return {'CANCELLED'}
        try:
            obj = state.resolve_domain(context)
            scene = {"domain": state.domain_spec(obj), "camera": state.camera_spec(context),
                     "source": bpy.data.filepath or None}
            with procs.job_dir("qnet_seq_") as job:
                scene_json = os.path.join(job, "scene.json")
                with open(scene_json, "w", encoding="utf-8") as f:
                    json.dump(scene, f)
                cmd, out = command(self, context, scene_json)
                # the child's progress and errors go to Blender's own stderr (the batch run's log)
                run = subprocess.run(cmd, env=procs.child_env(), stdout=subprocess.DEVNULL, stderr=sys.stderr)
        except (ValueError, OSError) as exc:
            self.report({'ERROR'}, sentence(exc))
            return {'CANCELLED'}
        if run.returncode not in (0, 1):
            self.report({'ERROR'}, f"The sequence stopped (exit status {run.returncode}); its sentence is on "
                                   "stderr above.")
            return {'CANCELLED'}
        try:
            with open(os.path.join(out, "sequence.json"), encoding="utf-8") as f:
                doc = json.load(f)
        except (OSError, ValueError) as exc:
            self.report({'ERROR'}, f"The sequence left no readable sequence.json in {out!r} ({exc}).")
            return {'CANCELLED'}
        failed = doc.get("failed") or []
        done = [r for r in doc.get("frames", []) if r.get("status") == "fitted"]
        text = (f"Sequence: {len(done)} of {len(doc.get('frames_requested', []))} frames in {out} "
                f"({doc.get('executor')}, {doc.get('wall_s', 0):.0f} s)")
        if failed:
            self.report({'WARNING'}, text + f"; {len(failed)} failed: " + "; ".join(
                f"frame {r['frame']}: {r['error']}" for r in failed[:3]))
        else:
            self.report({'INFO'}, text + ".")
        return {'FINISHED'}


CLASSES = (QNET_OT_sequence,)
