"""Operators: translate Blender state into core calls, and results back.

One list of classes (:data:`CLASSES`), registered in a loop, plus one
``load_pre`` handler that cancels running jobs when another file is opened.
``unregister`` also stops every background job, drops the cached volume and
removes what ``register`` added (properties, the handler, timers, the
extension's site-packages path), so disabling the extension leaves nothing
behind.
"""
import bpy

from . import common
from ..qnet_addon import jobs
from . import op_deps
from . import op_files
from . import op_jobs
from . import op_sequence
from . import op_turntable
from . import state
from ..qnet_addon import tasks as work

CLASSES = (
    *state.CLASSES,
    *op_jobs.CLASSES,
    *op_files.CLASSES,
    *op_turntable.CLASSES,
    *op_sequence.CLASSES,
    *op_deps.CLASSES,
)


@bpy.app.handlers.persistent
def _cancel_jobs_on_load(*_args):
    """A new file: jobs started for the old one are cancelled (their results belong to it)."""
    common.end_all_modal()
    for job in jobs.all_jobs():
        if job.kind != "installation":          # a download is not tied to a file
            job.cancel()
    work.clear_cache()


def register():
    # Blender 4.4+ hides its bundled Python modules (openvdb, which reads the smoke caches) until asked.
    if hasattr(bpy.utils, "expose_bundled_modules"):
        bpy.utils.expose_bundled_modules()
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    state.register_properties()
    op_deps.add_site_packages()
    bpy.app.handlers.load_pre.append(_cancel_jobs_on_load)


def unregister():
    while _cancel_jobs_on_load in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.remove(_cancel_jobs_on_load)
    op_deps.stop_install_timer()
    common.end_all_modal()
    jobs.cancel_all()
    work.clear_cache()
    op_deps.remove_site_packages()
    state.unregister_properties()
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
