"""Turntable: orbit the camera round the smoke and score Q-Net against DDA per view.

The orbit, the per-view records, the CSV and the plots are the core's
(``qnet_addon.turntable``); this operator reads the scene, runs it as a job,
moves the scene camera along with the finished views (interactive runs, for
feedback) and always puts the camera back where it was, then opens the plots
as image datablocks.
"""

import json
import math
import os
import time

import bpy
from bpy.props import EnumProperty, FloatProperty, StringProperty
from bpy.types import Operator
from mathutils import Matrix

from . import state
from ..qnet_addon import tasks as work
from .common import ImageSizeProps, JobOperatorMixin, job_inputs, no_job_running, poll_ok


def turntable_task(spec, frame, cam_dict, model_text, settings, axis, distance, step, out_dir, progress, cancel,
                   views_out=None):
    """Run the core turntable; a cancelled run returns the views it finished."""
    from ..qnet_addon import turntable
    from ..qnet_addon.io.camera import CameraSpec

    progress({"stage": "reading", "fraction": 0.0})
    vol = work.load_volume(spec, frame)
    proxy = work.model_for_volume(model_text, vol, frame)
    w, h = settings["resolution"]
    base = CameraSpec.from_dict(cam_dict).with_resolution(w, h)
    corners = vol.world_corners()
    centre, auto_distance = turntable.fit_distance(corners, base)
    if distance <= 0:
        distance = float(auto_distance)          # the whole smoke in view from every angle
    if views_out is not None:
        views_out.extend(turntable.orbit_cameras(base, centre, distance, axis, step))
    from ..qnet_addon import pool

    def on_view(done, total, rec):
        progress({"stage": f"view {done} of {total}", "fraction": done / max(total, 1), "view": done - 1})

    # The session's pool when the extension keeps one (a panel render's workers serve the orbit too),
    # else workers for this run only, stopped at its end.
    pool_args = {k: v for k, v in work.POOL_OPTIONS.items() if k in pool.POOL_ARGS and k != "workers"}
    with pool.SESSION.use(settings["workers"], **pool_args) as session_pool:
        render_pool = session_pool if session_pool is not None else _render_pool(settings["workers"])

        def render_view(camera):
            images, timings, _ = work.render_images(
                camera, ("qnet", "dda"), volume=vol, proxy=proxy, interpolation=settings["interpolation"],
                density_multiplier=settings["density_multiplier"], resolution=None, workers=settings["workers"],
                schedule=settings["schedule"], chunk=settings["chunk"], cancel=cancel, render_pool=render_pool)
            return {"dda": images["dda"], "qnet": images["qnet"], "dda_s": timings["dda"], "qnet_s": timings["qnet"]}

        t0 = time.perf_counter()
        try:
            return _run(turntable, base, centre, distance, axis, render_view, out_dir, step, settings, cancel,
                        on_view, views_out, t0)
        finally:
            if render_pool is not None and render_pool is not session_pool:
                render_pool.close()


def _render_pool(workers):
    """One set of render workers for all views of a run (None: the core has no pool)."""
    from ..qnet_addon import pool

    opts = {k: v for k, v in work.POOL_OPTIONS.items() if k in pool.POOL_ARGS}
    opts.setdefault("workers", workers or None)
    return pool.RenderPool(**opts)


def _run(turntable, base, centre, distance, axis, render_view, out_dir, step, settings, cancel, on_view,
         views_out, t0):
    try:
        res = turntable.run_turntable(base, centre, distance, axis, render_view, out_dir, step_deg=step,
                                      slack_for_image=settings["slack"], cancel=cancel, progress=on_view)
        out = {"records": res.records, "csv": res.csv_path, "plots": dict(res.plot_paths),
               "cancelled": bool(res.cancelled), "total": res.total_views}
    except Exception as exc:  # noqa: BLE001
        from ..qnet_addon.errors import is_cancel
        if not (is_cancel(exc) or cancel.is_set()):
            raise
        # Cancelled inside a view: the core wrote the CSV and plots of the finished views.
        csv_path = os.path.join(out_dir, f"turntable_{axis}.csv")
        records = turntable.read_csv(csv_path) if os.path.exists(csv_path) else []
        plots = {k: os.path.join(out_dir, f"{k}_{axis}.png") for k in ("error_vs_angle", "time_vs_angle")}
        out = {"records": records, "csv": csv_path,
               "plots": {k: p for k, p in plots.items() if records and os.path.exists(p)},
               "cancelled": True, "total": len(views_out or [])}
    out.update(axis=axis, distance=float(distance), step=float(step), out_dir=out_dir,
               seconds=time.perf_counter() - t0)
    return out


def _degrees(radians):
    """An ANGLE property's value (radians, float32) as the degrees the user typed: 120, not 119.99999."""
    return float(f"{math.degrees(float(radians)):.6g}")


def _same_file(a, b):
    return os.path.normcase(os.path.normpath(os.path.abspath(a))) == os.path.normcase(os.path.normpath(os.path.abspath(b)))


def _show_plot(path):
    """The image datablock of the plot file ``path``, named after the file: the one image of that
    name is pointed at the file and reloaded, so runs (in any folder) never pile up ``.001`` copies."""
    name = os.path.basename(path)
    img = next((i for i in bpy.data.images if i.source == 'FILE' and i.filepath
                and _same_file(bpy.path.abspath(i.filepath), path)), None)
    if img is None:
        img = bpy.data.images.get(name)
        if img is not None and img.source == 'FILE' and img.packed_file is None:
            img.filepath = path
    if img is None:
        return bpy.data.images.load(path, check_existing=False)
    img.reload()
    return img


def _camera_restorer(uid, pose):
    """Put the camera (by its session id: a rename does not lose it) back to ``pose``."""
    def restore():
        cam_obj = state.object_by_uid(uid) if uid is not None else None
        if cam_obj is not None and pose is not None and _pose(cam_obj) != pose:
            _set_pose(cam_obj, pose)
    return restore


_POSE = ("location", "rotation_mode", "rotation_euler", "rotation_quaternion", "rotation_axis_angle", "scale")


def _pose(obj):
    """The object's own transform channels, exactly (restoring matrix_world would round them)."""
    return tuple(v if isinstance(v, str) else tuple(v) for v in (getattr(obj, k) for k in _POSE))


def _set_pose(obj, pose):
    for k, v in zip(_POSE, pose):
        setattr(obj, k, v)


class QNET_OT_turntable(ImageSizeProps, JobOperatorMixin, Operator):
    bl_idname = "qnet.turntable"
    bl_label = "Run Turntable"
    bl_description = ("Orbit the camera round the smoke, render Q-Net and DDA at every step and write images, "
                      "a CSV and plots of error and time against angle")
    bl_options = {'UNDO'}        # no REGISTER: the redo panel and Repeat Last would re-run it (JobOperatorMixin)
    job_kind = "turntable"

    axis: EnumProperty(
        name="Axis", default='SETTINGS', options={'SKIP_SAVE'},
        description="The axis the camera orbits (the panel's unless set)",
        items=[('SETTINGS', "Panel Setting", "Use the axis chosen in the panel"),
               ('X', "X", "Orbit about the X axis"), ('Y', "Y", "Orbit about the Y axis"),
               ('Z', "Z", "Orbit about the Z axis"),
               ('ZSIN', "Z Wobble", "Orbit about Z with a sinusoidal elevation")])
    distance: FloatProperty(name="Distance", default=-1.0, unit='LENGTH', options={'SKIP_SAVE'},
                            description="Camera distance from the smoke's centre (0: frame the whole smoke; -1: the panel's)")
    step: FloatProperty(name="Step", default=0.0, min=0.0, max=2 * math.pi, subtype='ANGLE', options={'SKIP_SAVE'},
                        description="Angle between views, in radians from Python (0: the panel's setting, "
                                    "2.5 degrees by default)")
    directory: StringProperty(name="Output", default="", subtype='DIR_PATH', options={'SKIP_SAVE'},
                              description="Output folder (empty: the panel's setting)")

    @classmethod
    def poll(cls, context):
        return (poll_ok(cls, state.domain_problem(context), state.camera_problem(context), state.model_problem(context),
                        state.relative_path_problem(state.settings(context).turntable_dir, "turntable output folder"))
                and no_job_running(cls))

    def prepare(self, context):
        s = state.settings(context)
        cam_obj = context.scene.camera
        self._camera_uid = state.object_uid(cam_obj) if cam_obj else None
        self._camera_pose = _pose(cam_obj) if cam_obj else None
        where = self.directory or s.turntable_dir or "//turntable/"
        problem = state.relative_path_problem(where, "turntable output folder")
        if problem:
            self.report({'ERROR'}, problem + ".")
            return None
        inputs = job_inputs(self, context, camera=True, model=True)
        if inputs is None:
            return None
        obj, spec, cam = inputs
        axis = s.turntable_axis if self.axis == 'SETTINGS' else self.axis
        distance = s.turntable_distance if self.distance < 0 else self.distance
        step = _degrees(self.step if self.step > 0 else s.turntable_step)
        out_dir = os.path.abspath(bpy.path.abspath(where))
        settings = state.render_settings(context, ("qnet", "dda"), self.width, self.height)
        frame = state.current_frame(context)
        model = obj.qnet.data
        self._views = []
        self._shown = -1
        self._target = obj.name
        views = self._views

        def task(progress, cancel):
            return turntable_task(spec, frame, cam, model, settings, axis, distance, step, out_dir,
                                  progress, cancel, views_out=views)
        return task

    def describe(self, job):
        # Interactive runs: show the last finished view in the viewport (the camera is restored at the end).
        idx = job.progress.get("view")
        cam_obj = state.object_by_uid(self._camera_uid)
        if idx is not None and idx != self._shown and cam_obj is not None and idx < len(self._views):
            cam_obj.matrix_world = Matrix(self._views[idx][1].matrix_world.tolist())
            self._shown = idx
        return f"Q-Net turntable of '{self._target}': {job.progress.get('stage', 'starting')} (Esc to cancel)"

    def restorer(self):
        return _camera_restorer(getattr(self, "_camera_uid", None), getattr(self, "_camera_pose", None))

    def cleanup(self, context):
        self.restorer()()

    def finish(self, context, result):
        opened = []
        for key in ("error_vs_angle", "time_vs_angle"):
            path = result["plots"].get(key)
            if path and os.path.exists(path):
                opened.append(_show_plot(path).name)
        recs = result["records"]
        mean = {}
        if recs:
            for k in ("qnet_s", "dda_s", "mre_0.1", "T_err_mean"):
                vals = [r[k] for r in recs if k in r]
                if vals:
                    mean[k] = sum(vals) / len(vals)
        context.scene.qnet.last_turntable = json.dumps({
            "views": len(recs), "total": result["total"], "axis": result["axis"], "cancelled": result["cancelled"],
            "csv": result["csv"], "plots": opened, "mean": mean, "out_dir": result["out_dir"]})
        state.tag_redraw(context)
        if result["cancelled"]:
            self.report({'WARNING'}, f"Turntable cancelled after {len(recs)} of {result['total']} views; "
                                     f"kept them in {result['csv']!r}.")
            return {'FINISHED'}
        self.report({'INFO'}, f"Turntable about {result['axis']}: {len(recs)} views, mean MRE "
                              f"{mean.get('mre_0.1', 0):.4f} (slack 0.1), CSV and plots in {result['out_dir']!r}.")
        return {'FINISHED'}


CLASSES = (QNET_OT_turntable,)
