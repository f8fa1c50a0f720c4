"""File operators: export/import a model (.npz) and save results (OpenEXR)."""

import json

import bpy
from bpy.props import EnumProperty, StringProperty
from bpy.types import Operator
from bpy_extras.io_utils import ExportHelper, ImportHelper

from . import state
from ..qnet_addon import tasks as work
from .common import NeedsDomain, poll_ok, sentence


def _path_ok(op, path):
    """False after one report for a ``//`` path in a file never saved."""
    problem = state.relative_path_problem(path, "file path")
    if problem:
        op.report({'ERROR'}, problem + ".")
        return False
    return True


class _ModelFile:
    """The file browser of the model operators: Q-Net models are .npz files."""

    filename_ext = ".npz"
    filter_glob: StringProperty(default="*.npz", options={'HIDDEN'})


class QNET_OT_export_model(_ModelFile, Operator, ExportHelper):
    bl_idname = "qnet.export_model"
    bl_label = "Export Q-Net Model"
    bl_description = "Save the smoke domain's Q-Net model as a .npz file"
    bl_options = {'REGISTER'}

    @classmethod
    def poll(cls, context):
        return poll_ok(cls, state.model_problem(context))

    def execute(self, context):
        obj = state.resolve_domain(context)
        if not _path_ok(self, self.filepath):
            return {'CANCELLED'}
        try:
            proxy = work.model_from_text(obj.qnet.data)
            proxy.save(bpy.path.abspath(self.filepath))
        except Exception as exc:  # noqa: BLE001
            self.report({'ERROR'}, sentence(exc))
            return {'CANCELLED'}
        self.report({'INFO'}, f"Saved the model of '{obj.name}' to {self.filepath!r}.")
        return {'FINISHED'}


class QNET_OT_import_model(NeedsDomain, _ModelFile, Operator, ImportHelper):
    bl_idname = "qnet.import_model"
    bl_label = "Import Q-Net Model"
    bl_description = "Load a Q-Net model (.npz) and store it with the smoke domain"
    bl_options = {'REGISTER', 'UNDO'}

    def execute(self, context):
        from ..qnet_addon.proxy import load_model

        obj = state.resolve_domain(context)
        if not _path_ok(self, self.filepath):
            return {'CANCELLED'}
        try:
            proxy = load_model(bpy.path.abspath(self.filepath))   # a proxy or a proxy sequence
            text = work.model_to_text(proxy)
        except Exception as exc:  # noqa: BLE001
            self.report({'ERROR'}, sentence(exc))
            return {'CANCELLED'}
        obj.qnet.data = text
        obj.qnet.summary = json.dumps(work.model_summary(proxy))
        fitted = proxy.meta.get("domain")
        if fitted and fitted != obj.name:
            self.report({'WARNING'}, f"Imported a model fitted to '{fitted}' onto '{obj.name}'; it renders "
                                     "only where its grid, placement and frame match this domain's.")
        else:
            self.report({'INFO'}, f"Imported the model into '{obj.name}'.")
        state.tag_redraw(context)
        return {'FINISHED'}


class QNET_OT_save_results(Operator, ExportHelper):
    bl_idname = "qnet.save_results"
    bl_label = "Save Results as EXR"
    bl_description = "Save the last optical-depth images (Q-Net, DDA, error overlay) as OpenEXR"
    bl_options = {'REGISTER'}

    filename_ext = ".exr"
    filter_glob: StringProperty(default="*.exr", options={'HIDDEN'})
    which: EnumProperty(
        name="Images", default='ALL', description="Which result images to save",
        items=[('ALL', "All", "Every result image as channels of one file"),
               ('QNET', "Q-Net", "Only the Q-Net image (channel Y)"),
               ('DDA', "DDA", "Only the DDA image (channel Y)"),
               ('ERROR', "Error Overlay", "Only the error overlay (channels R, G, B)")])

    @classmethod
    def poll(cls, context):
        # an image that reopened black (a file saved before results were packed) is no result
        return poll_ok(cls, None if any(state.result_image(n) for n in state.IMAGE_NAMES.values())
                       else "No results yet; render first")

    def execute(self, context):
        from ..qnet_addon.io.imageio import write_exr

        if not _path_ok(self, self.filepath):
            return {'CANCELLED'}
        ch = {}
        keys = {'ALL': ("qnet", "dda", "error"), 'QNET': ("qnet",), 'DDA': ("dda",), 'ERROR': ("error",)}[self.which]
        for key in keys:
            name = state.IMAGE_NAMES[key]
            if key == "error":
                rgb = state.read_image(name, rgb=True)
                if rgb is not None:
                    prefix = "" if self.which == 'ERROR' else "Error."
                    for i, c in enumerate("RGB"):
                        ch[prefix + c] = rgb[..., i]
            else:
                a = state.read_image(name)
                if a is not None:
                    ch["Y" if self.which != 'ALL' else work.method_label(key).replace("-", "")] = a
        if not ch:
            self.report({'ERROR'}, "There is no such result image yet; render first.")
            return {'CANCELLED'}
        shapes = {v.shape for v in ch.values()}
        if len(shapes) > 1:
            self.report({'ERROR'}, "The result images have different sizes; render again with Method Both "
                                   "or save them one at a time.")
            return {'CANCELLED'}
        path = bpy.path.abspath(self.filepath)
        try:
            write_exr(path, ch)
        except Exception as exc:  # noqa: BLE001
            self.report({'ERROR'}, sentence(exc))
            return {'CANCELLED'}
        self.report({'INFO'}, f"Saved {', '.join(sorted(ch))} to {self.filepath!r}.")
        return {'FINISHED'}


CLASSES = (QNET_OT_export_model, QNET_OT_import_model, QNET_OT_save_results)
