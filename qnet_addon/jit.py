"""``numba.njit`` with an on-disk cache of its own for each name the core is imported under.

numba names a cache file after the source file and the function, but what the
file holds names the module (its ``__name__``), which numba imports again when
it loads the file (numba issues #2116 and #7075).  The core has one name per
process, but not the same name in every process: top-level ``qnet_addon`` in
worker processes, the CLI and tests; ``bl_ext.<repo>.qnet_optical_depth.qnet_addon``
inside Blender.  A kernel cached under one name and loaded under the other
would import the core under the other name too, or fail (the top-level name is
not on Blender's path; Blender's cannot be imported outside Blender).  So the
kernels of a module imported under any name but its top-level one get their
qualified name tagged with a hash of that name, and with it cache files of their own.

    njit = cached_njit(__name__)

    @njit(cache=True, parallel=True)
    def kernel(...): ...
"""
import hashlib

#: The top-level package name of the core: the name worker processes import it under.
CORE = "qnet_addon"


def name_tag(module_name):
    """"" for a module of top-level ``qnet_addon``, else a short tag of ``module_name``."""
    if module_name == CORE or module_name.startswith(CORE + "."):
        return ""
    return "_n" + hashlib.sha1(module_name.encode()).hexdigest()[:8]


def cached_njit(module_name):
    """``numba.njit`` for the functions of module ``module_name`` (see the module docstring)."""
    import numba

    tag = name_tag(module_name)

    def njit(*args, **kwargs):
        def jit(func):
            if tag and not func.__qualname__.endswith(tag):
                func.__qualname__ += tag
            return numba.njit(**kwargs)(func)
        if len(args) == 1 and callable(args[0]) and not kwargs:
            return jit(args[0])
        if args:
            raise TypeError("cached_njit's decorator takes keyword options only (no explicit signatures).")
        return jit
    return njit
