# SPDX-License-Identifier: GPL-3.0-or-later
"""Q-Net Optical Depth: register and unregister only.

The core lives in ``qnet_addon`` (never imports bpy); ``operators`` translates
Blender state into core calls; ``ui`` draws.  Dependencies point one way:
ui -> operators -> qnet_addon.
"""
from . import operators, ui

_MODULES = (operators, ui)


def register():
    for module in _MODULES:
        module.register()


def unregister():
    for module in reversed(_MODULES):
        module.unregister()
