"""The fields a voxel grid (or a proxy) is integrated as, and where each one is exactly zero.

A *field* is one reading of the stored numbers as a function of space.  Its
*pad* is how far, in voxels, the field reaches beyond the outer voxel centres
on every side: the field is exactly zero outside the index box
``[-pad, n - 1 + pad]``.  :meth:`Volume.bounds_index` and
:func:`render.check_renderable` take the box from here, so a new field needs
only its :func:`register_field` line (and the kernel that integrates it).

This module imports nothing but the errors, so that :mod:`..io.volume` can
read it without importing any integrator.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..errors import QNetError

__all__ = ["Field", "DEFAULT_FIELD", "register_field", "unregister_field", "get_field", "field_names",
           "field_pad"]

#: The field every renderer, the CLI and the panel use unless told otherwise:
#: what Blender's renderer samples.
DEFAULT_FIELD = "trilinear"


@dataclass(frozen=True)
class Field:
    """One reading of a grid: ``name`` (the ``interpolation=`` value), a UI ``label``
    and ``description``, and ``pad``: the field is zero outside ``[-pad, n - 1 + pad]``
    in index coordinates."""

    name: str
    label: str
    description: str
    pad: float


_FIELDS: dict = {}


def register_field(field: Field, replace: bool = False) -> Field:
    """Add ``field``; an existing name is an error unless ``replace``."""
    if not isinstance(field, Field):
        raise QNetError(f"register_field takes a Field, got a {type(field).__name__}.")
    if not field.name or not field.name.isidentifier() or field.name != field.name.lower():
        raise QNetError(f"A field name must be a lower-case identifier, got {field.name!r}.")
    if not (float(field.pad) >= 0.0):
        raise QNetError(f"The field {field.name!r} has pad {field.pad!r}; give a non-negative number of voxels.")
    if field.name in _FIELDS and not replace:
        raise QNetError(f"A field named {field.name!r} is already registered; pick another name or pass replace=True.")
    _FIELDS[field.name] = field
    return field


def unregister_field(name: str) -> None:
    """Remove a field (for plug-ins that unload, and tests)."""
    _FIELDS.pop(name, None)


def field_names() -> tuple:
    return tuple(_FIELDS)


def get_field(name) -> Field:
    """The field called ``name`` (None: :data:`DEFAULT_FIELD`), or one sentence listing the fields."""
    name = DEFAULT_FIELD if name is None else name
    try:
        return _FIELDS[name]
    except (KeyError, TypeError):
        known = ", ".join(repr(n) for n in _FIELDS)
        raise QNetError(f"Unknown interpolation {name!r}; use one of {known}.") from None


def field_pad(name) -> float:
    """Voxels the field ``name`` reaches beyond the outer voxel centres."""
    return float(get_field(name).pad)


register_field(Field("trilinear", "Trilinear",
                     "Exact integral of the trilinear field (what Blender renders)", 1.0))
register_field(Field("nearest", "Nearest", "Voxels as constant cells", 0.5))
register_field(Field("proxy", "Proxy",
                     "The fitted proxy's own field: its nets' boxes tile the voxel cells [-1/2, n - 1/2]", 0.5))
