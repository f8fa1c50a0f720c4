# SPDX-License-Identifier: GPL-3.0-or-later
"""Q-Net Optical Depth: register and unregister only.

The core lives in ``qnet_addon`` (never imports bpy); ``operators`` translates
Blender state into core calls; ``ui`` draws.  Dependencies point one way:
ui -> operators -> qnet_addon.

The bpy layer is imported in register(), not at import time, so importing this
file outside Blender (e.g. pytest collecting the repository root as a package,
whatever the checkout folder is called) has no side effects and cannot fail.
"""


def _modules():
    from . import operators, ui
    from .operators import session_pool   # the kernels' cache folder and the render pool: first in, last out

    return (session_pool, operators, ui)


def register():
    for module in _modules():
        module.register()


def unregister():
    for module in reversed(_modules()):
        module.unregister()
