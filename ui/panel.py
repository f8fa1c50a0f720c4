"""The "Fit & Render Optical Depth" panel in the 3D View sidebar, "Q-Net" tab."""

import bpy
from bpy.types import Panel

from ..operators import common, state
from ..qnet_addon.io.blender_domain import find_fluid_domain_modifier
from ..qnet_addon.io.mantaflow import frames_text

# The error overlay's legend: one small icon per stop, filled with the overlay's colour there (icons,
# not colour properties: a colour field would look editable and change nothing).
_LEGEND = {}
_SWATCH = 16
# Why a fit missed its target (meta["auto_search"]["stopped"]), short enough for a panel row;
# the report after the fit says it in full, with what would meet it.
_MISSED = {"float cap": "the model is at its float cap", "budget": "the time budget ran out",
           "no progress": "the error stopped falling"}


def register_icons():
    try:
        import bpy.utils.previews
    except ImportError:
        return
    pcoll = bpy.utils.previews.new()
    for i, (r, g, b) in enumerate(state.legend_colours()):
        icon = pcoll.new(f"qnet_legend_{i}")
        icon.icon_size = (_SWATCH, _SWATCH)
        icon.icon_pixels_float = [r, g, b, 1.0] * (_SWATCH * _SWATCH)
    _LEGEND["icons"] = pcoll


def unregister_icons():
    pcoll = _LEGEND.pop("icons", None)
    if pcoll is not None:
        import bpy.utils.previews
        bpy.utils.previews.remove(pcoll)


def legend_icon(i):
    """The icon id of legend swatch ``i`` (0: none, e.g. without a GPU)."""
    pcoll = _LEGEND.get("icons")
    return pcoll[f"qnet_legend_{i}"].icon_id if pcoll is not None else 0



def _mb(n):
    return f"{n / 2 ** 20:.2f} MiB" if n >= 2 ** 16 else f"{n / 1024:.1f} KiB"


def _why(layout, *messages):
    """Show the first reason a button cannot run; True when there is one."""
    for msg in messages:
        if msg:
            layout.label(text=msg, icon='ERROR')
            return True
    return False


def _busy():
    job = common.running_job()             # cheap: draw runs many times a second during a job
    return f"A {job.kind} is running" if job else None


class _QNetPanel(Panel):
    """Where every Q-Net panel lives: the 3D viewport's sidebar, tab Q-Net."""

    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "Q-Net"


class QNET_PT_main(_QNetPanel):
    bl_idname = "QNET_PT_main"
    bl_label = "Fit & Render Optical Depth"

    def draw(self, context):
        layout = self.layout
        job = common.running_job()
        if job is None:
            obj = state.resolve_domain(context)
            layout.label(text=f"Domain: {obj.name}" if obj else "No smoke domain",
                         icon='MOD_FLUIDSIM' if obj else 'ERROR')
            return
        row = layout.row(align=True)
        frac = job.fraction()
        stage = job.progress.get("stage") or "working"
        text = f"{job.kind.title()}: {stage} {100 * frac:.0f} %"
        if hasattr(row, "progress"):
            row.progress(factor=frac, type='BAR', text=text)
        else:
            row.label(text=text)
        row.operator("qnet.cancel", text="", icon='CANCEL')
        p = job.progress
        if job.kind == "fit" and "frames" in p:
            layout.label(text=f"Frame {p.get('frame')} ({p.get('frame_index')} of {p['frames']}), "
                              f"{p.get('done', 0)} done")
        if job.kind == "fit" and "elapsed" in p:
            col = layout.column(align=True)
            col.label(text=f"Iteration {p.get('iteration', 0)}, elapsed {p.get('elapsed', 0):.1f} s, "
                           f"left {p.get('eta', 0) or 0:.1f} s")
            if isinstance(p.get("rmse"), (int, float)):
                col.label(text=f"Density RMSE {p['rmse']:.4g}")
        layout.label(text="Esc or the X button cancels; results so far stay.", icon='INFO')


class _Sub(_QNetPanel):
    bl_parent_id = "QNET_PT_main"

    def draw(self, context):
        """A settings sub-panel: property split, no decorators, then its own part of the scene's settings."""
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        self.draw_settings(context, layout, context.scene.qnet)


class QNET_PT_source(_Sub):
    bl_idname = "QNET_PT_source"
    bl_label = "Source"

    def draw_settings(self, context, layout, s):
        layout.prop(s, "domain", text="Domain")
        obj = state.resolve_domain(context)
        if obj is None:
            _why(layout, state.domain_problem(context))
            return
        if s.domain is None:
            layout.label(text=f"Using '{obj.name}'", icon='RIGHTARROW_THIN')
        layout.prop(s, "use_scene_frame")
        row = layout.row()
        row.enabled = not s.use_scene_frame
        row.prop(s, "frame")
        mod = find_fluid_domain_modifier(obj)
        ds = mod.domain_settings
        grid = "density_noise (noise)" if ds.use_noise else "density"
        col = layout.column(align=True)
        col.label(text=f"Grid: {grid}{', adaptive' if ds.use_adaptive_domain else ''}")
        col.label(text=f"Cache: {ds.cache_data_format}, frames {ds.cache_frame_start}-{ds.cache_frame_end}")
        layout.operator("qnet.read_source", icon='FILE_REFRESH')
        info = state.load_json(obj.qnet.source)
        if info:
            box = layout.box()
            col = box.column(align=True)
            col.label(text=f"Read frame {info.get('frame')}: resolution {'x'.join(map(str, info['resolution']))}")
            col.label(text=f"Tight bounds {'x'.join(map(str, info['shape']))} = {info['voxels']} voxels")
            col.label(text=f"Active voxels {info['active_voxels']} "
                           f"({100 * info['active_voxels'] / max(info['voxels'], 1):.1f} %)")
            col.label(text=f"Memory {_mb(info['bytes'])}, max density {info['max_density']:.4g}")
            lo, hi = info.get("bounds_world", [[0, 0, 0], [0, 0, 0]])
            col.label(text="World bounds (" + ", ".join(f"{v:.2f}" for v in lo) + ") to ("
                           + ", ".join(f"{v:.2f}" for v in hi) + ")")


class QNET_PT_fit(_Sub):
    bl_idname = "QNET_PT_fit"
    bl_label = "Fit"

    def draw_settings(self, context, layout, s):
        row = layout.row(heading="Neurons")
        row.prop(s, "neurons_auto", text="Auto")
        sub = row.row()
        sub.enabled = not s.neurons_auto
        sub.prop(s, "neurons", text="")
        row = layout.row(heading="Bricks")
        row.prop(s, "bricks_auto", text="Auto")
        sub = row.row()
        sub.enabled = not s.bricks_auto
        sub.prop(s, "bricks", text="")
        layout.prop(s, "fit_range")
        if s.fit_range == 'CUSTOM':
            row = layout.row(align=True)
            row.prop(s, "fit_frame_start")
            row.prop(s, "fit_frame_end")
        elif s.fit_range == 'SCENE':
            sc = context.scene
            step = f", step {sc.frame_step}" if sc.frame_step > 1 else ""
            layout.label(text=f"Scene frames {sc.frame_start}-{sc.frame_end}{step}", icon='RIGHTARROW_THIN')
        layout.prop(s, "stop")
        layout.prop(s, "seconds", text="Time Budget" if s.fit_range == 'CURRENT' else "Time per Frame")
        row = layout.row()
        row.enabled = s.stop == 'TARGET' or s.neurons_auto or s.bricks_auto
        row.prop(s, "target_error")
        prefs = state.preferences(context)
        layout.label(text=f"Device {prefs.device}, {prefs.workers or 'one per core'} render workers "
                          "(extension preferences)", icon='PREFERENCES')
        python_problem = state.fit_python_problem(context)
        if python_problem:
            layout.label(text=python_problem, icon='ERROR')
        elif not state.torch_available():
            box = layout.box()
            box.label(text="Fitting needs PyTorch (not installed).", icon='ERROR')
            from ..operators.op_deps import TORCH_SIZE
            box.label(text=f"Download: {TORCH_SIZE}.")
            if not bpy.app.online_access:
                box.label(text="Online access is off (Preferences > System > Network).", icon='INTERNET_OFFLINE')
            box.operator("qnet.install_torch", icon='IMPORT')
            box.label(text="Or set a Python that has it in the extension's preferences.")
        from ..operators import op_deps
        if op_deps.install_message():
            layout.label(text=op_deps.install_message(), icon='INFO')
        _why(layout, state.domain_problem(context), _busy())
        layout.operator("qnet.fit", icon='PLAY')
        row = layout.row(align=True)
        row.operator("qnet.import_model", icon='IMPORT', text="Import")
        row.operator("qnet.export_model", icon='EXPORT', text="Export")


class QNET_PT_render(_Sub):
    bl_idname = "QNET_PT_render"
    bl_label = "Render"

    def draw_settings(self, context, layout, s):
        layout.prop(s, "method")
        layout.prop(s, "interpolation")
        w, h = state.render_size(context)
        layout.prop(s, "resolution_percentage", text=f"Resolution ({w}x{h})")
        layout.prop(s, "output")
        layout.prop(s, "density_multiplier")
        col = layout.column(align=True)
        col.prop(s, "schedule")
        col.prop(s, "chunk")
        col = layout.column(align=True)
        col.prop(s, "slack")
        col.prop(s, "error_max")
        needs_model = state.model_problem(context) if state.needs_model(s.method) else None
        _why(layout, state.domain_problem(context), state.camera_problem(context), needs_model, _busy())
        layout.operator("qnet.render", icon='RENDER_STILL')
        layout.operator("qnet.save_results", icon='FILE_IMAGE')


class QNET_PT_results(_Sub):
    bl_idname = "QNET_PT_results"
    bl_label = "Last Fit & Render"

    def draw(self, context):
        layout = self.layout
        obj = state.resolve_domain(context)
        fit = state.load_json(obj.qnet.summary) if obj is not None else {}
        box = layout.box()
        col = box.column(align=True)
        if fit and "sequence" in fit:
            _draw_sequence(context, col, fit)
        elif fit:
            col.label(text=f"Model of '{fit.get('domain')}' frame {fit.get('frame')}", icon='NODE_MATERIAL')
            rmse, rel = fit.get("rmse"), fit.get("rmse_rel")
            if isinstance(rmse, (int, float)):
                extra = f" ({100 * rel:.2f} % of max)" if isinstance(rel, (int, float)) else ""
                col.label(text=f"Fit error: density RMSE {rmse:.4g}{extra}")
            if fit.get("target_met") is False:
                why = _MISSED.get(fit.get("stopped"), "the time budget ran out")
                col.label(text=f"Target {fit.get('target_rmse') or 0:.4g} missed: {why}", icon='ERROR')
            col.label(text=f"{fit.get('floats')} floats vs {fit.get('voxel_floats')} voxels "
                           f"({fit.get('compression', 0):.1f}x smaller)")
            edge = f" on {fit['brick_edge']}-voxel bricks" if fit.get("brick_edge") else ""
            col.label(text=f"{fit.get('nets')} net(s) of {fit.get('neurons')} neurons{edge}, "
                           f"{fit.get('method')}, {fit.get('seconds') or 0:.1f} s")
        else:
            col.label(text="No model yet", icon='INFO')
        last = state.load_json(context.scene.qnet.last_render)
        box = layout.box()
        col = box.column(align=True)
        if not last:
            col.label(text="No render yet", icon='INFO')
            return
        if not state.results_present(last):          # removed, or reopened black from an older file
            col.label(text="The last render's OD images are gone; render again", icon='INFO')
            return
        size = last.get("size", [0, 0])
        col.label(text=f"Render of frame {last.get('frame')} at {size[0]}x{size[1]}", icon='RENDER_RESULT')
        for m, t in last.get("timings", {}).items():
            col.label(text=f"{'Q-Net' if m == 'qnet' else 'DDA'}: {t:.3f} s")
        from ..qnet_addon.tasks import backend_lines
        for line in backend_lines(last):         # which kernel ran, and why when it is a fallback
            col.label(text=line, icon='ERROR' if "fallback" in line else 'NONE')
        met = last.get("metrics")
        if met:
            from ..qnet_addon.metrics import SLACKS
            for sl in SLACKS:
                k = f"{sl:g}"
                if f"mre_{k}" in met:
                    col.label(text=f"MRE (slack {k}): {met[f'mre_{k}']:.4f} +- {met[f'mre_std_{k}']:.4f}")
            col.label(text=f"Transmittance error: mean {met['T_err_mean']:.2e}, p99 {met['T_err_p99']:.2e}, "
                           f"max {met['T_err_max']:.2e}")
            box = layout.box()
            col = box.column(align=True)
            col.label(text="Error overlay legend (OD Error)", icon='COLOR')
            vmax = context.scene.qnet.error_max
            col.label(text=f"Colour = |tau_qnet - tau_dda| / (tau_dda + {last.get('slack', 0.1):g})")
            col.label(text=f"over the DDA transmittance (grey), {state.LEGEND_MAP} map:")
            ticks = box.row(align=True)
            for i, x in enumerate(state.LEGEND_STOPS):
                last_stop = i == len(state.LEGEND_STOPS) - 1
                text = f"{'>=' if last_stop else ''}{vmax * x:.3g}"
                icon = legend_icon(i)
                if icon:
                    ticks.label(text=text, icon_value=icon)
                else:
                    ticks.label(text=text)


def _draw_sequence(context, col, fit):
    """The figures of a proxy sequence: its fitted frames, worst and mean error, size, misses."""
    seq, frames = fit["sequence"], fit.get("frames", [])
    col.label(text=f"Model of '{fit.get('domain')}' frames {fit.get('frame_range')} ({len(frames)} frames)",
              icon='NODE_MATERIAL')
    if isinstance(seq.get("worst_rmse_rel"), (int, float)):
        col.label(text=f"Fit error: density RMSE at most {100 * seq['worst_rmse_rel']:.2f} % of max "
                       f"(frame {seq.get('worst_frame')}), mean {100 * seq['mean_rmse_rel']:.2f} %")
    cost = seq.get("mean_render_cost")
    cost_txt = f", {cost:.0f} units per ray" if isinstance(cost, (int, float)) else ""
    col.label(text=f"{seq.get('mean_floats', 0):.0f} floats a frame on average{cost_txt}")
    col.label(text=f"{seq.get('seconds') or 0:.1f} s of fitting, each frame from the one before")
    if seq.get("missed_target"):
        col.label(text=f"Target missed at frames {frames_text(seq['missed_target'])}", icon='ERROR')
    frame = state.current_frame(context)
    if frames and frame not in frames:
        col.label(text=f"Frame {frame} is not fitted; renders need a fitted frame", icon='INFO')


class QNET_PT_turntable(_Sub):
    bl_idname = "QNET_PT_turntable"
    bl_label = "Turntable"
    bl_options = {'DEFAULT_CLOSED'}

    def draw_settings(self, context, layout, s):
        layout.prop(s, "turntable_axis")
        layout.prop(s, "turntable_distance")
        layout.prop(s, "turntable_step")
        layout.prop(s, "turntable_dir")
        _why(layout, state.domain_problem(context), state.camera_problem(context),
             state.model_problem(context), state.relative_path_problem(s.turntable_dir, "output folder"), _busy())
        layout.operator("qnet.turntable", icon='FILE_MOVIE')
        last = state.load_json(s.last_turntable)
        if last:
            col = layout.box().column(align=True)
            done = f"{last.get('views')} of {last.get('total')} views" + (" (cancelled)" if last.get("cancelled") else "")
            col.label(text=f"Last run about {last.get('axis')}: {done}", icon='INFO')
            m = last.get("mean", {})
            if m:
                col.label(text=f"Mean Q-Net {m.get('qnet_s', 0):.3f} s, DDA {m.get('dda_s', 0):.3f} s")
                col.label(text=f"Mean MRE (slack 0.1) {m.get('mre_0.1', 0):.4f}, T error {m.get('T_err_mean', 0):.2e}")
            for name in last.get("plots", []):
                col.label(text=f"Image: {name}", icon='IMAGE_DATA')


CLASSES = (QNET_PT_main, QNET_PT_source, QNET_PT_fit, QNET_PT_render, QNET_PT_results, QNET_PT_turntable)
