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

Where the compiled kernels are kept: numba's default is a ``__pycache__``
beside the source, which inside Blender is the installed extension's own
folder (read-only for a system repository, and wiped on every upgrade).
:func:`set_cache_dir` points the core's kernels at another folder (the
extension's user folder; ``register()`` passes it), through the environment
variable :data:`CACHE_ENV`, so that every process the core starts (render
workers, the fit worker) inherits it.  Only the core's kernels read it: other
numba users in the same process (another add-on) keep numba's own setting.

:func:`numba_problem` says why numba cannot be used here (None when it can),
in the words the panel shows ("numba not importable: ...").
"""
import contextlib
import hashlib
import os

#: The top-level package name of the core: the name worker processes import it under.
CORE = "qnet_addon"
#: The folder for the core's compiled kernels (unset: numba's default, beside the source).
CACHE_ENV = "QNET_NUMBA_CACHE_DIR"

_NUMBA_PROBLEM = []      # [None] or [reason] once numba's import was tried
_CACHED = []             # the dispatchers made with cache=True, re-pointed by set_cache_dir


def set_cache_dir(path):
    """Keep the compiled kernels in ``path`` (created if need be; None: numba's default) from now on,
    in this process and in the processes it starts.  Kernels already created are re-pointed too
    (numba picks a kernel's cache folder when the kernel is created)."""
    if path:
        path = os.path.abspath(path)
        os.makedirs(path, exist_ok=True)
        os.environ[CACHE_ENV] = path
    else:
        os.environ.pop(CACHE_ENV, None)
    if _CACHED:
        import numba

        with _cache_dir_for_numba(numba):
            for disp in _CACHED:
                disp.enable_caching()
    return path or None


def cache_dir():
    """The folder set by :func:`set_cache_dir` (or inherited from the parent process), or None."""
    return os.environ.get(CACHE_ENV) or None


def numba_problem():
    """None when numba imports here, else one phrase: ``"numba not importable: <why>"``."""
    if not _NUMBA_PROBLEM:
        try:
            import numba  # noqa: F401
            from llvmlite import ir  # noqa: F401  (the Q-Net kernel's intrinsics need it)
        except Exception as exc:  # noqa: BLE001 - ImportError, or a numba that does not match this NumPy
            text = str(exc).strip() or type(exc).__name__
            _NUMBA_PROBLEM.append(f"numba not importable: {text}")
        else:
            _NUMBA_PROBLEM.append(None)
    return _NUMBA_PROBLEM[0]


#: What a render says while its kernels compile (:func:`compile_pending` named some).
COMPILING = "compiling kernels (first render only)"


def compile_pending(kernels):
    """The names of those of ``kernels`` (dispatchers made by :func:`cached_njit` with ``cache=True``)
    that the on-disk cache holds nothing valid for, for the current source: the first call of each,
    in this process or in a worker that shares the cache folder, compiles it (10-50 s).  A kernel
    whose cache cannot be read (numba's private layout changed) is left out: nothing is claimed."""
    out = []
    for disp in kernels:
        try:
            index = disp._cache._cache_file._load_index()      # {} when missing or stale
        except Exception:  # noqa: BLE001 - numba internals; say nothing rather than guess
            continue
        if not index:
            out.append(disp.py_func.__qualname__)
    return out


def numba_threads():
    """The threads a numba kernel of this process uses (None without numba)."""
    import sys

    numba = sys.modules.get("numba")
    if numba is None or numba_problem():
        return None
    try:
        return int(numba.get_num_threads())
    except Exception:  # noqa: BLE001
        return None


@contextlib.contextmanager
def _cache_dir_for_numba(numba):
    """numba's ``CACHE_DIR`` is :func:`cache_dir` while a kernel is created (its cache locator is
    chosen then), and numba's own setting again afterwards."""
    path = cache_dir()
    if not path:
        yield
        return
    config = numba.core.config
    saved = config.CACHE_DIR
    config.CACHE_DIR = path
    try:
        yield
    finally:
        config.CACHE_DIR = saved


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
            with _cache_dir_for_numba(numba):
                disp = numba.njit(**kwargs)(func)
            if kwargs.get("cache"):
                _CACHED.append(disp)
            return disp
        if len(args) == 1 and callable(args[0]) and not kwargs:
            return jit(args[0])
        if args:
            raise TypeError("cached_njit's decorator takes keyword options only (no explicit signatures).")
        return jit
    return njit
