"""Translate a Blender smoke domain into a plain dict for the bpy-free core.

It reads attributes of Blender objects and never imports bpy, so the operators
(inside Blender) and the ``.blend`` reader's child process (``blend_child.py``)
share it.  The dict is validated by :class:`qnet_addon.io.mantaflow.DomainSpec`.
"""
import os


def find_fluid_domain_modifier(obj):
    """The object's Fluid modifier of type DOMAIN, or None."""
    if obj is None:
        return None
    for mod in getattr(obj, "modifiers", ()):
        if mod.type == 'FLUID' and getattr(mod, "fluid_type", None) == 'DOMAIN':
            return mod
    return None


def find_smoke_domains(scene):
    return [o for o in scene.objects if find_fluid_domain_modifier(o) is not None]


def domain_spec_dict(obj, blend_filepath=""):
    """Settings of ``obj``'s fluid domain that decide what Blender renders.

    ``blend_filepath`` is the .blend the cache path is relative to (``//``);
    pass ``bpy.data.filepath``.  The mesh bounds are those of the object's own
    (un-evaluated) mesh: the box a non-adaptive domain renders into.
    """
    if obj is None:
        raise ValueError("No smoke domain was given; select the smoke domain object or pick one in the panel.")
    mod = find_fluid_domain_modifier(obj)
    if mod is None:
        raise ValueError(f"Object '{obj.name}' is not a fluid domain; select the smoke domain object (Physics > Fluid > Domain).")
    ds = mod.domain_settings
    bounds = None
    mesh = getattr(obj, "data", None)
    verts = getattr(mesh, "vertices", None)
    if verts is not None and len(verts):
        xs = [v.co[0] for v in verts]
        ys = [v.co[1] for v in verts]
        zs = [v.co[2] for v in verts]
        bounds = [[min(xs), min(ys), min(zs)], [max(xs), max(ys), max(zs)]]
    return {
        "name": obj.name,
        "domain_type": str(ds.domain_type),
        "cache_directory": str(ds.cache_directory),
        "blend_dir": os.path.dirname(os.path.abspath(blend_filepath)) if blend_filepath else "",
        "cache_data_format": str(ds.cache_data_format),
        "use_noise": bool(ds.use_noise),
        "noise_scale": int(ds.noise_scale),
        "use_adaptive_domain": bool(ds.use_adaptive_domain),
        "matrix_world": [[float(v) for v in row] for row in obj.matrix_world],
        "mesh_bounds": bounds,
        "cache_frame_start": int(ds.cache_frame_start),
        "cache_frame_end": int(ds.cache_frame_end),
    }
