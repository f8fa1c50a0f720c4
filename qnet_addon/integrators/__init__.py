"""Optical depth integrators: the exact DDA, the fixed-step baselines, and Q-Net's closed form,
in one registry of method x backend (:mod:`.registry`; fields and their bounds: :mod:`.fields`).

Look methods up here rather than naming modules::

    from qnet_addon import integrators
    tau = integrators.get("dda").integrate(volume, origins, directions, t_min=tn, t_max=tf)
"""
from .fields import DEFAULT_FIELD, Field, field_names, field_pad, get_field, register_field, unregister_field
from .registry import (ALIASES, COMPARE, PLUGINS, SOURCES, Integrator, backends, density_multiplier_value,
                       entries, expand_methods,
                       field_items, fields_of, get, import_modules, method_items, methods, pending_compiles, register,
                       resolve, unregister, worker_modules)

__all__ = ["DEFAULT_FIELD", "Field", "field_names", "field_pad", "get_field", "register_field",
           "unregister_field", "ALIASES", "COMPARE", "PLUGINS", "SOURCES", "Integrator", "backends",
           "density_multiplier_value", "entries",
           "expand_methods", "field_items", "fields_of", "get", "import_modules", "method_items", "methods", "pending_compiles",
           "register", "resolve", "unregister", "worker_modules"]
