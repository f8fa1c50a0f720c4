"""One registry of integrators: method x backend.

An :class:`Integrator` entry is one way to compute optical depth along rays:
a *method* (``"dda"``, ``"qnet"``, ``"midpoint"``, ``"jitter"``) run by a
*backend* (``"numpy"``, ``"numba"``, ``"torch"``, ...).  It states what it
integrates from (a ``"volume"`` or a ``"proxy"``), which fields it supports
(:mod:`.fields`, whose pads give the bounds), whether it is exact, whether its
backend can run here (and why not), and it has one call::

    entry.integrate(source, origins, directions, *, density_multiplier=1.0,
                    t_min=None, t_max=None, interpolation=None,
                    return_steps=False, **options) -> tau  (or (tau, steps))

``integrate`` checks what every entry shares (rays finite and of shape
(..., 3), clip range not NaN, a finite density multiplier, a field the entry
supports, the right kind of source) and then calls the entry's *kernel* with
flat ``(N, 3)`` rays and ``(N,)`` clip ranges (or None)::

    kernel(source, origins, directions, *, density_multiplier, t_min, t_max,
           interpolation, [return_steps=True,] **options) -> tau | (tau, steps)

The pool, the CLI, the operators' tasks, ``render.py`` and ``bench/report.py``
look methods up here (:func:`get`, :func:`expand_methods`, :func:`method_items`).

Adding a backend (e.g. a compiled Q-Net kernel, or a CUDA DDA)
--------------------------------------------------------------
Write the kernel in its own module and register it there, at import::

    from qnet_addon.integrators import Integrator, register

    def _kernel(proxy, origins, directions, *, density_multiplier, t_min, t_max, interpolation, **options):
        ...                                   # flat (N, 3) rays -> (N,) tau

    register(Integrator(method="qnet", backend="numba", label="Q-Net", source="proxy", fields=("proxy",),
                        exact=True, kernel=_kernel, priority=30, needs=_why_not_available,
                        description="Closed-form optical depth of the fitted model (compiled)"))

and add the module's name to :data:`PLUGINS` below (one line, relative to the
core: ``".proxy.kernel"``), so that the registry imports it on first lookup, in
the parent and in the pool's workers.
Render workers import ``entry.module`` (the kernel's module unless given) before
they look the entry up, so a backend registered by any importable module,
even one outside the package, renders in the pool by name.  Nothing else
changes: the pool, ``render.py``, the CLI (``--backend``) and the report find
it here.  A new *field* is one :func:`.fields.register_field` call plus an
entry whose ``fields`` name it; its pad reaches :meth:`Volume.bounds_index`
and :func:`render.check_renderable` from there.
"""
from __future__ import annotations

import importlib
import importlib.util
import math
import numbers
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np

from ..errors import QNetError
from ..linalg import as_rays, clip_range, density_multiplier_value
from .fields import DEFAULT_FIELD, get_field

__all__ = ["Integrator", "register", "unregister", "get", "entries", "methods", "backends", "method_items",
           "field_items", "fields_of", "expand_methods", "resolve", "worker_modules", "density_multiplier_value",
           "pending_compiles",
           "PLUGINS", "COMPARE", "SOURCES"]

#: What an entry integrates from.
SOURCES = ("volume", "proxy")
#: The pair the panel and ``--method both`` render side by side: the exact reference and the proxy.
COMPARE = ("dda", "qnet")
#: Modules that register further entries when imported (imported on first lookup).  A name
#: with a leading dot is relative to the core package (``".proxy.kernel"``), so that it is
#: the same module inside Blender, where the core is a subpackage of the extension.
PLUGINS: tuple = ()


@dataclass(frozen=True)
class Integrator:
    """One method x backend.  See the module docstring for the call conventions.

    ``fields``: the fields it integrates (:mod:`.fields`); its default is
    :data:`.fields.DEFAULT_FIELD` when listed, else the first.
    ``exact``: tau is the field's integral up to rounding (not an estimate).
    ``steps``: the kernel also counts cells visited (``return_steps=True``).
    ``per_ray``: each ray's tau depends on that ray alone, bit for bit, so the
    pool may split an image into chunks in any way.
    ``baseline``: a comparison baseline for the report, not offered in the panel.
    ``priority``: the highest available one is used when no backend is named.
    ``needs``: ``() -> None`` when the backend can run here, else the reason it cannot.
    ``options``: default keyword options passed to the kernel (e.g. ``n_samples``).
    ``checked``: options for callers that have already checked the source once
    (:func:`render.check_renderable`) and march it many times, e.g. the pool's
    chunks: the DDA then skips its NaN scan of the grid.
    ``module``: the module whose import registers the entry (default: the kernel's).
    ``compiled``: ``() -> dispatchers`` of the cached numba kernels the entry runs, so that a
    render can say when they will be compiled first (:func:`..jit.compile_pending`).
    """

    method: str
    backend: str
    label: str
    description: str
    source: str
    fields: tuple
    exact: bool
    kernel: Callable
    steps: bool = False
    per_ray: bool = True
    baseline: bool = False
    priority: int = 0
    needs: Callable | None = None
    options: Mapping = field(default_factory=dict)
    checked: Mapping = field(default_factory=dict)
    module: str | None = None
    compiled: Callable | None = None

    @property
    def name(self) -> str:
        return f"{self.method}/{self.backend}"

    def unavailable(self):
        """None when this backend can run here, else one phrase saying why not."""
        if self.needs is None:
            return None
        return self.needs()

    @property
    def available(self) -> bool:
        return self.unavailable() is None

    @property
    def default_field(self) -> str:
        return DEFAULT_FIELD if DEFAULT_FIELD in self.fields else self.fields[0]

    def field(self, interpolation=None) -> str:
        """The field this entry integrates for ``interpolation`` (None: its default).

        A proxy carries its own field, so the volume's ``interpolation`` does not
        apply to it (one interpolation setting serves a DDA + Q-Net render)."""
        if interpolation is None or self.source == "proxy":
            return self.default_field
        get_field(interpolation)   # unknown names: one sentence listing the fields
        if interpolation not in self.fields:
            ok = " or ".join(repr(f) for f in self.fields)
            raise QNetError(f"The {self.label} ({self.backend}) integrates the {ok} field, not "
                            f"{interpolation!r}; use interpolation {ok}.")
        return interpolation

    def pad(self, interpolation=None) -> float:
        """Voxels beyond the outer voxel centres where this entry's field can be non-zero."""
        return float(get_field(self.field(interpolation)).pad)

    def integrate(self, source, origins, directions, *, density_multiplier=1.0, t_min=None, t_max=None,
                  interpolation=None, return_steps=False, **options):
        """tau (...) float64 along world rays ``origins + t directions``, t >= 0 and
        inside ``[t_min, t_max]``; with ``return_steps`` also the cells each ray visited."""
        why = self.unavailable()
        if why:
            raise QNetError(f"The {self.label} {self.backend!r} backend is not available here ({why}); "
                            f"use one of {', '.join(repr(b) for b in backends(self.method, available=True))}.")
        _check_source(self, source)
        fld = self.field(interpolation)
        density_multiplier = density_multiplier_value(density_multiplier)
        if return_steps and not self.steps:
            raise QNetError(f"The {self.label} ({self.backend}) counts no cell steps; ask for return_steps only "
                            "from entries with steps=True.")
        o, d, shape = as_rays(origins, directions)
        tn = clip_range(t_min, shape, "t_min")
        tf = clip_range(t_max, shape, "t_max")
        kw = {**self.options, **options}
        if return_steps:
            kw["return_steps"] = True
        out = self.kernel(source, o, d, density_multiplier=density_multiplier, t_min=tn, t_max=tf,
                          interpolation=fld, **kw)
        if return_steps:
            tau, steps = out
            return (np.asarray(tau, dtype=np.float64).reshape(shape),
                    np.asarray(steps, dtype=np.int64).reshape(shape))
        return np.asarray(out, dtype=np.float64).reshape(shape)


def _check_source(entry, source):
    if entry.source == "volume":
        ok = isinstance(getattr(source, "density", None), np.ndarray) and hasattr(source, "index_to_world")
        what = "a Volume"
    else:
        ok = callable(getattr(source, "optical_depth", None))
        what = "a fitted proxy"
    if not ok:
        raise QNetError(f"The {entry.label} integrates {what}, got a {type(source).__name__}; pass {what}.")


# --------------------------------------------------------------------------
# The registry
# --------------------------------------------------------------------------

_ENTRIES: dict = {}
_plugins_loaded = False


def _load_plugins():
    global _plugins_loaded
    if _plugins_loaded:
        return
    _plugins_loaded = True
    for mod in PLUGINS:
        importlib.import_module(mod, package=_core_package())


def _ident(kind, value):
    if not isinstance(value, str) or not value.isidentifier() or value != value.lower():
        raise QNetError(f"An integrator's {kind} must be a lower-case identifier, got {value!r}.")


def register(entry: Integrator, replace: bool = False) -> Integrator:
    """Add ``entry``; the same method/backend again is an error unless ``replace``.
    Returns the entry (with ``module`` filled in)."""
    if not isinstance(entry, Integrator):
        raise QNetError(f"register takes an Integrator, got a {type(entry).__name__}.")
    _ident("method", entry.method)
    _ident("backend", entry.backend)
    if entry.method in ALIASES:
        raise QNetError(f"{entry.method!r} names a group of methods; pick another method name.")
    if entry.source not in SOURCES:
        raise QNetError(f"An integrator's source must be 'volume' or 'proxy', got {entry.source!r}.")
    if not entry.fields:
        raise QNetError(f"The integrator {entry.name} lists no fields; name at least one.")
    for f in entry.fields:
        get_field(f)
    if not callable(entry.kernel):
        raise QNetError(f"The integrator {entry.name} has no callable kernel.")
    others = [e for e in _ENTRIES.values() if e.method == entry.method and e.backend != entry.backend]
    if others and others[0].source != entry.source:
        raise QNetError(f"The method {entry.method!r} integrates from a {others[0].source}; a backend of it "
                        f"cannot integrate from a {entry.source}.")
    key = (entry.method, entry.backend)
    if key in _ENTRIES and not replace:
        raise QNetError(f"The integrator {entry.name} is already registered; pass replace=True to replace it.")
    if entry.module is None:
        entry = _with(entry, module=getattr(entry.kernel, "__module__", None) or __name__)
    _ENTRIES[key] = entry
    return entry


def _with(entry, **changes):
    from dataclasses import replace as dc_replace
    return dc_replace(entry, **changes)


def unregister(method: str, backend: str) -> None:
    """Remove one entry (for plug-ins that unload, and tests)."""
    _ENTRIES.pop((method, backend), None)


def entries(method=None) -> tuple:
    """Every entry (of ``method``), methods in registration order, backends best first."""
    _load_plugins()
    out = []
    for m in methods():
        if method is None or m == method:
            out.extend(sorted((e for e in _ENTRIES.values() if e.method == m), key=lambda e: -e.priority))
    return tuple(out)


def methods(baselines=True) -> tuple:
    """Method names in registration order (``baselines=False``: those the panel offers)."""
    _load_plugins()
    seen = []
    for e in _ENTRIES.values():
        if e.method not in seen and (baselines or not e.baseline):
            seen.append(e.method)
    return tuple(seen)


def backends(method, available=False) -> tuple:
    """The backends of ``method``, best first (``available``: only those that run here)."""
    return tuple(e.backend for e in entries(method) if not available or e.available)


def _method_list():
    return ", ".join(repr(m) for m in methods()) + " or " + " or ".join(repr(a) for a in ALIASES)


def _first(method) -> Integrator:
    es = entries(method)
    if not es:
        raise QNetError(f"Unknown integration method {method!r}; use {_method_list()}.")
    return es[0]


def get(method, backend=None) -> Integrator:
    """The entry for ``method`` run by ``backend`` (None: the best available one)."""
    head = _first(method)
    es = entries(method)
    if backend is None:
        for e in es:
            if e.available:
                return e
        why = "; ".join(f"{e.backend}: {e.unavailable()}" for e in es)
        raise QNetError(f"No backend of the {head.label} can run here ({why}).")
    for e in es:
        if e.backend == backend:
            why = e.unavailable()
            if why:
                alt = backends(method, available=True)
                hint = f"use {' or '.join(repr(b) for b in alt)}" if alt else "install what it needs"
                raise QNetError(f"The {head.label} {backend!r} backend is not available here ({why}); {hint}.")
            return e
    raise QNetError(f"The {head.label} has no backend {backend!r}; use "
                    f"{' or '.join(repr(b) for b in backends(method))}.")


#: Names that stand for several methods.
ALIASES = {"both": COMPARE}


def expand_methods(spec) -> tuple:
    """Method names from ``"dda"``, ``"both"`` or a collection of them, checked, without
    repeats, in registration order."""
    if isinstance(spec, str):
        items = [spec]
    else:
        try:
            items = list(spec)
        except TypeError:
            items = [spec]
    wanted = []
    for m in items:
        for name in ALIASES.get(m, (m,)) if isinstance(m, str) else (m,):
            _first(name)
            wanted.append(name)
    out = tuple(m for m in methods() if m in wanted)
    if not out:
        raise QNetError(f"No render method was given; use {_method_list()}.")
    return out


def resolve(method_names, backend=None) -> dict:
    """``{method: Integrator}`` for ``backend``: None (the best of each), one name for
    every method, or ``{method: backend}`` (methods left out get their best)."""
    if backend is None or isinstance(backend, str):
        return {m: get(m, backend) for m in method_names}
    if not isinstance(backend, Mapping):
        raise QNetError(f"backend is a {type(backend).__name__}; give a backend name or {{method: backend}}.")
    extra = [m for m in backend if m not in method_names]
    if extra:
        raise QNetError(f"A backend was given for {', '.join(map(repr, extra))}, which is not being rendered; "
                        f"render {' or '.join(map(repr, method_names))}.")
    return {m: get(m, backend.get(m)) for m in method_names}


def pending_compiles(entries) -> list:
    """Names of the cached numba kernels that ``entries`` run and the on-disk cache does not hold
    yet (:func:`..jit.compile_pending`): their first call compiles them, 10-50 s."""
    from ..jit import compile_pending
    kernels = []
    for entry in entries:
        if entry.compiled is not None and entry.available:
            kernels += [k for k in entry.compiled() if k not in kernels]
    return compile_pending(kernels)


def method_items(baselines=False) -> list:
    """``[(name, label, description)]`` per method, for menus (Blender EnumProperty items
    take ``(name.upper(), label, description)``)."""
    return [(m, _first(m).label, _first(m).description) for m in methods(baselines)]


def fields_of(source="volume") -> list:
    """Every field that some entry integrating from ``source`` supports, the default first
    (e.g. the CLI's ``--interpolation`` choices)."""
    names = []
    for e in entries():
        if e.source == source:
            names.extend(f for f in e.fields if f not in names)
    names.sort(key=lambda f: f != DEFAULT_FIELD)
    return names


def field_items(method="dda") -> list:
    """``[(name, label, description)]`` of the fields ``method`` integrates, its default first."""
    head = _first(method)
    names = []
    for e in entries(method):
        names.extend(f for f in e.fields if f not in names)
    names.sort(key=lambda f: f != head.default_field)
    return [(f, get_field(f).label, get_field(f).description) for f in names]


def _core_package():
    return __name__.rsplit(".integrators.", 1)[0]


def _importable(module):
    """``module`` as the pool's workers import it: the core as top-level ``qnet_addon``
    (inside Blender the core is a subpackage of the extension, whose ``__init__`` imports bpy)."""
    core = _core_package()
    if module == core or module.startswith(core + "."):
        return "qnet_addon" + module[len(core):]
    return module


def worker_modules(chosen) -> tuple:
    """The modules a worker imports so that ``chosen`` entries are registered there too."""
    out = []
    for e in chosen:
        mod = _importable(e.module or __name__)
        if mod not in out:
            out.append(mod)
    return tuple(out)


def import_modules(names) -> None:
    """Worker side of :func:`worker_modules`: import them (each registers its entries)."""
    for mod in names:
        try:
            importlib.import_module(mod)
        except ImportError as exc:
            raise QNetError(f"A render worker could not import {mod!r}, which registers an integrator ({exc}); "
                            "install it where the workers' Python can import it.") from None
    _load_plugins()


# --------------------------------------------------------------------------
# The built-in entries
# --------------------------------------------------------------------------

def _needs_numba():
    from . import dda
    from ..jit import numba_problem
    return None if dda._numba is not None else (numba_problem() or "numba did not import with the DDA")


def _needs_torch():
    return None if importlib.util.find_spec("torch") is not None else \
        "PyTorch is not installed; install it from the add-on preferences or with pip"


def _dda_kernel(backend):
    def kernel(volume, origins, directions, *, density_multiplier, t_min, t_max, interpolation,
               return_steps=False, check_finite=True):
        from .dda import march
        return march(volume, origins, directions, interpolation=interpolation,
                     density_multiplier=density_multiplier, t_min=t_min, t_max=t_max, backend=backend,
                     return_steps=return_steps, check_finite=check_finite)
    kernel.__qualname__ = f"dda_{backend}"
    return kernel


def _qnet_kernel(backend):
    def kernel(proxy, origins, directions, *, density_multiplier, t_min, t_max, interpolation, **options):
        return proxy.optical_depth(origins, directions, density_multiplier, backend=backend,
                                   t_min=t_min, t_max=t_max, **options)
    kernel.__qualname__ = f"qnet_{backend}"
    return kernel


def _fixed_kernel(method, backend):
    def kernel(volume, origins, directions, *, density_multiplier, t_min, t_max, interpolation,
               n_samples, seed=0, device=None):
        from .raymarch import march_fixed
        return march_fixed(volume, origins, directions, n_samples, method=method, seed=seed,
                           density_multiplier=density_multiplier, t_min=t_min, t_max=t_max, backend=backend,
                           device=device)
    kernel.__qualname__ = f"{method}_{backend}"
    return kernel


_DDA = dict(method="dda", label="DDA", description="Exact optical depth through the voxel grid",
            source="volume", fields=("trilinear", "nearest"), exact=True, steps=True,
            checked={"check_finite": False})
def _dda_compiled():
    from . import dda
    return (dda._nb_march, dda._nb_occupancy)


register(Integrator(backend="numba", kernel=_dda_kernel("numba"), priority=20, needs=_needs_numba,
                    compiled=_dda_compiled, **_DDA))
register(Integrator(backend="numpy", kernel=_dda_kernel("numpy"), priority=10, **_DDA))

_QNET = dict(method="qnet", label="Q-Net", description="Closed-form optical depth of the fitted model",
             source="proxy", fields=("proxy",), exact=True)
def _needs_qnet_numba():
    from ..proxy import kernel_numba
    from ..jit import numba_problem
    return None if kernel_numba.available() else (numba_problem() or "numba did not import with the Q-Net kernel")


# The compiled kernel is the default where numba imports; NumPy stays the reference and the fallback.
def _qnet_compiled():
    from ..proxy import kernel_numba
    return (kernel_numba._trace,)


register(Integrator(backend="numba", kernel=_qnet_kernel("numba"), priority=30, needs=_needs_qnet_numba,
                    compiled=_qnet_compiled, **_QNET))
register(Integrator(backend="numpy", kernel=_qnet_kernel("numpy"), priority=20, **_QNET))
register(Integrator(backend="torch", kernel=_qnet_kernel("torch"), priority=10, needs=_needs_torch, **_QNET))

#: Samples per ray of the fixed-step baselines unless ``n_samples=`` is given.
FIXED_SAMPLES = 256
for _m, _desc in (("midpoint", "Fixed-step ray marching, N samples at the stratum midpoints"),
                  ("jitter", "Fixed-step ray marching, one seeded random sample per stratum")):
    _FIXED = dict(method=_m, label=f"fixed-step {_m}", description=_desc, source="volume", fields=("trilinear",),
                  exact=False, per_ray=False, baseline=True, options={"n_samples": FIXED_SAMPLES})
    register(Integrator(backend="numpy", kernel=_fixed_kernel(_m, "numpy"), priority=20, **_FIXED))
    register(Integrator(backend="torch", kernel=_fixed_kernel(_m, "torch"), priority=10, needs=_needs_torch,
                        **_FIXED))
del _m, _desc, _FIXED
