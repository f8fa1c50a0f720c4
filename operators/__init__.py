"""Operators: translate Blender state into core calls, and results back.

One list of classes (:data:`CLASSES`), registered in a loop.  ``unregister``
also stops every background job, drops the cached volume and removes what
``register`` added (properties, the extension's site-packages path), so
disabling the extension leaves nothing behind.
"""
import bpy

from . import common, jobs, op_deps, op_files, op_jobs, op_turntable, state, work

CLASSES = (
    *state.CLASSES,
    *op_jobs.CLASSES,
    *op_files.CLASSES,
    *op_turntable.CLASSES,
    *op_deps.CLASSES,
)


def register():
    # Blender 4.4+ hides its bundled Python modules (openvdb, which reads the smoke caches) until asked.
    if hasattr(bpy.utils, "expose_bundled_modules"):
        bpy.utils.expose_bundled_modules()
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    state.register_properties()
    op_deps.add_site_packages()


def unregister():
    op_deps.stop_install_timer()
    common.end_all_modal()
    jobs.cancel_all()
    work.clear_cache()
    op_deps.remove_site_packages()
    state.unregister_properties()
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
