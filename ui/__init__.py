"""User interface: the 3D View sidebar panel (draws only; all actions are operators)."""
import bpy

from . import panel

CLASSES = (*panel.CLASSES,)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    panel.register_icons()


def unregister():
    panel.unregister_icons()
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
