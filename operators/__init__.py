"""Operators: translate Blender state into core calls, and results back.

One list of classes (:data:`CLASSES`), registered in a loop, plus a
``load_pre`` handler that cancels running jobs when another file is opened and a
``load_post`` one that keys the models of files saved before models had a key.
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

@bpy.app.handlers.persistent
def _fill_model_keys(*_args):
    """A file saved before models had a key: give them one, so poll and draw need not read the models."""
    state.fill_model_keys()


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
            common.cancel_job(job)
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
    bpy.app.handlers.load_post.append(_fill_model_keys)
    try:
        state.fill_model_keys()                 # enabled with a file open
    except AttributeError:                      # bpy.data is not readable while Blender starts up
        pass


def unregister():
    while _cancel_jobs_on_load in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.remove(_cancel_jobs_on_load)
    while _fill_model_keys in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(_fill_model_keys)
    op_deps.stop_install_timer()
    common.end_all_modal()
    common.stop_collecting()
    jobs.cancel_all()
    work.clear_cache()
    op_deps.remove_site_packages()
    state.unregister_properties()
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
