"""What the extension keeps for a Blender session: the compiled kernels' cache folder and one render pool.

* The numba kernels are cached in the extension's user folder
  (``bpy.utils.extension_path_user(<extension>, path="numba_cache")``), not in
  the installed extension's ``__pycache__`` (read-only for a system repository,
  wiped on every upgrade), so they compile once per machine and version.  The
  core takes the folder (:func:`qnet_addon.jit.set_cache_dir`) and hands it to
  every worker process it starts.
* One :data:`qnet_addon.pool.SESSION` render pool: a render from the panel
  reuses the workers of the previous one (no process start-up, imports or
  kernel loading).  Opening another file (``load_pre``) stops them, and so
  does ``unregister``; the workers also leave on their own when Blender exits.

``register`` runs before the other modules import the kernels, ``unregister`` after
the jobs that could use the pool were cancelled.
"""
import bpy

from ..qnet_addon import jit
from ..qnet_addon import pool

CACHE_FOLDER = "numba_cache"


def _root_package():
    return __package__.rpartition(".")[0]


def kernel_cache_dir(create=False):
    """The extension's user folder for compiled kernels, or None outside an installed extension."""
    try:
        return bpy.utils.extension_path_user(_root_package(), path=CACHE_FOLDER, create=create) or None
    except (ValueError, RuntimeError, AttributeError, TypeError):
        return None


@bpy.app.handlers.persistent
def _stop_pool_on_load(*_args):
    """Another file: the session's render workers stop (the jobs were cancelled by operators' handler)."""
    pool.SESSION.close()


_STATE = {}


def register():
    path = kernel_cache_dir(create=True)
    if path:
        _STATE["cache_before"] = jit.cache_dir()
        jit.set_cache_dir(path)
    pool.SESSION.enable()
    bpy.app.handlers.load_pre.append(_stop_pool_on_load)


def unregister():
    while _stop_pool_on_load in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.remove(_stop_pool_on_load)
    pool.SESSION.disable()
    if "cache_before" in _STATE:
        jit.set_cache_dir(_STATE.pop("cache_before"))
