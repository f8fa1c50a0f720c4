"""Turntable: orbit the camera round the smoke and score Q-Net against DDA per view.

The orbit, the per-view records, the CSV and the plots are the core's
(``qnet_addon.turntable``); this operator reads the scene, runs it as a job,
moves the scene camera along with the finished views (interactive runs, for
feedback) and always puts the camera back where it was, then opens the plots
as image datablocks.
"""

import json
import os
import time

import bpy
from bpy.props import EnumProperty, FloatProperty, StringProperty
from bpy.types import Operator
from mathutils import Matrix

from . import state
from ..qnet_addon import tasks as work
from .common import ImageSizeProps, JobOperatorMixin, no_job_running, poll_ok, sentence


def turntable_task(spec, frame, cam_dict, model_text, settings, axis, distance, step, out_dir, progress, cancel,
                   views_out=None):
    """Run the core turntable; a cancelled run returns the views it finished."""
    from ..qnet_addon import turntable
    from ..qnet_addon.io.camera import CameraSpec

    progress({"stage": "reading", "fraction": 0.0})
    vol = work.load_volume(spec, frame)
    proxy = work.model_for_frame(work.model_from_text(model_text), frame)
    work.check_model_matches(proxy, vol, spec.get("name"), frame)
    w, h = settings["resolution"]
    base = CameraSpec.from_dict(cam_dict).with_resolution(w, h)
    corners = vol.world_corners()
    centre, auto_distance = turntable.fit_distance(corners, base)
    if distance <= 0:
        distance = float(auto_distance)          # the whole smoke in view from every angle
    if views_out is not None:
        views_out.extend(turntable.orbit_cameras(base, centre, distance, axis, step))
    render_pool = _render_pool(settings["workers"])

    def render_view(camera):
        images, timings, _ = work.render_images(
            camera, ("qnet", "dda"), volume=vol, proxy=proxy, interpolation=settings["interpolation"],
            density_multiplier=settings["density_multiplier"], resolution=None, workers=settings["workers"],
            schedule=settings["schedule"], chunk=settings["chunk"], cancel=cancel, render_pool=render_pool)
        return {"dda": images["dda"], "qnet": images["qnet"], "dda_s": timings["dda"], "qnet_s": timings["qnet"]}

    def on_view(done, total, rec):
        progress({"stage": f"view {done} of {total}", "fraction": done / max(total, 1), "view": done - 1})

    t0 = time.perf_counter()
    try:
        return _run(turntable, base, centre, distance, axis, render_view, out_dir, step, settings, cancel,
                    on_view, views_out, t0)
    finally:
        if render_pool is not None:
            render_pool.close()


def _render_pool(workers):
    """One set of render workers for all views of a run (None: the core has no pool)."""
    try:
        from ..qnet_addon import pool
    except ImportError:
        return None
    if not hasattr(pool, "RenderPool"):
        return None
    opts = {k: v for k, v in work.POOL_OPTIONS.items() if k in ("workers", "start_method")}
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
    bl_options = {'REGISTER', 'UNDO'}
    job_kind = "turntable"

    axis: EnumProperty(
        name="Axis", default='SETTINGS', options={'SKIP_SAVE'},
        items=[('SETTINGS', "Panel Setting", "Use the axis chosen in the panel"),
               ('X', "X", "Orbit about the X axis"), ('Y', "Y", "Orbit about the Y axis"),
               ('Z', "Z", "Orbit about the Z axis"),
               ('ZSIN', "Z Wobble", "Orbit about Z with a sinusoidal elevation")])
    distance: FloatProperty(name="Distance", default=-1.0, options={'SKIP_SAVE'},
                            description="Camera distance from the smoke's centre (0: frame the whole smoke; -1: the panel's)")
    step: FloatProperty(name="Step", default=0.0, min=0.0, max=360.0, options={'SKIP_SAVE'},
                        description="Degrees between views (0: the panel's setting, 2.5 by default)")
    directory: StringProperty(name="Output", default="", subtype='DIR_PATH', options={'SKIP_SAVE'},
                              description="Output folder (empty: the panel's setting)")

    @classmethod
    def poll(cls, context):
        return (poll_ok(cls, state.domain_problem(context), state.camera_problem(context), state.model_problem(context))
                and no_job_running(cls))

    def prepare(self, context):
        s = state.settings(context)
        obj = state.resolve_domain(context)
        cam_obj = context.scene.camera
        self._camera_name = cam_obj.name if cam_obj else ""
        self._camera_pose = _pose(cam_obj) if cam_obj else None
        try:
            spec = state.domain_spec(obj)
            cam = state.camera_spec(context)
        except ValueError as exc:
            self.report({'ERROR'}, sentence(exc))
            return None
        if not obj.qnet.data:
            self.report({'ERROR'}, f"'{obj.name}' has no Q-Net model yet; fit one (Fit Model) or import one.")
            return None
        axis = s.turntable_axis if self.axis == 'SETTINGS' else self.axis
        distance = s.turntable_distance if self.distance < 0 else self.distance
        step = self.step if self.step > 0 else s.turntable_step
        out_dir = bpy.path.abspath(self.directory or s.turntable_dir or "//turntable/")
        if not bpy.data.filepath and (self.directory or s.turntable_dir or "//").startswith("//"):
            out_dir = os.path.join(os.getcwd(), (self.directory or s.turntable_dir or "//turntable/")[2:])
        out_dir = os.path.abspath(out_dir)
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
        cam_obj = bpy.data.objects.get(self._camera_name)
        if idx is not None and idx != self._shown and cam_obj is not None and idx < len(self._views):
            cam_obj.matrix_world = Matrix(self._views[idx][1].matrix_world.tolist())
            self._shown = idx
        return f"Q-Net turntable of '{self._target}': {job.progress.get('stage', 'starting')} (Esc to cancel)"

    def cleanup(self, context):
        cam_obj = bpy.data.objects.get(getattr(self, "_camera_name", "") or "")
        pose = getattr(self, "_camera_pose", None)
        if cam_obj is not None and pose is not None and _pose(cam_obj) != pose:
            _set_pose(cam_obj, pose)

    def finish(self, context, result):
        opened = []
        for key in ("error_vs_angle", "time_vs_angle"):
            path = result["plots"].get(key)
            if not path or not os.path.exists(path):
                continue
            name = os.path.basename(path)
            img = bpy.data.images.get(name)
            if img is not None and bpy.path.abspath(img.filepath) == path:
                img.reload()
            else:
                img = bpy.data.images.load(path, check_existing=False)
                img.name = name
            opened.append(img.name)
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
