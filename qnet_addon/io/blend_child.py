"""Read a .blend's smoke domain and camera into JSON, for the bpy-free core's CLI.

Run by :func:`qnet_addon.io.blend.extract` as ``python -m qnet_addon.io.blend_child``
through :func:`qnet_addon.procs.run`, in a separate process that has the bpy
module; the request is ``{"blend": PATH, "frame": N or null, "domain": NAME or
null, "camera": NAME or null}``.  It is the one file of the core that imports
bpy, only inside that child process; no core module imports it at module level
(a test checks both).  It never evaluates the fluid modifiers (they are
switched off before the frame is set), and it leaves with ``os._exit``
(:func:`procs.serve`) so a bpy process can never turn a finished job into a
crash at interpreter exit.
"""
import os
import traceback
from types import SimpleNamespace

from ..errors import QNetError
from . import blender_camera, blender_domain
from .mantaflow import DomainSpec, check_cache_directory
from .blend import ADVICE, WHAT


def _extract(args):
    import bpy

    if not os.path.exists(args.blend):
        raise ValueError(f"The file {args.blend!r} does not exist; check the path.")
    bpy.ops.wm.open_mainfile(filepath=os.path.abspath(args.blend), load_ui=False)
    scene = bpy.context.scene
    # Keep the fluid solver out of the depsgraph: matrices do not depend on it,
    # and evaluating it would read (or try to bake) the cache in this process.
    for obj in bpy.data.objects:
        for mod in obj.modifiers:
            if mod.type == 'FLUID':
                mod.show_viewport = False
                mod.show_render = False
    name = os.path.basename(args.blend)
    if args.domain:
        obj = bpy.data.objects.get(args.domain)
        if obj is None:
            raise ValueError(f"There is no object named {args.domain!r} in {name}; "
                             f"smoke domains here: {[o.name for o in blender_domain.find_smoke_domains(scene)]}.")
    else:
        obj = pick_domain(blender_domain.find_smoke_domains(scene), bpy.context.view_layer.objects.active, name)
    # The cache is checked before the frame is set: Mantaflow aborts the process (SIGABRT, in
    # fluidsolver.cpp) on a frame change when a baked domain's cache directory is gone.
    check_cache_directory(DomainSpec.from_dict(blender_domain.domain_spec_dict(obj, bpy.data.filepath)))
    if args.frame is not None:
        scene.frame_set(args.frame)
    frame = scene.frame_current
    # The modifier was switched off above; its settings are still readable.
    domain = blender_domain.domain_spec_dict(obj, bpy.data.filepath)

    if args.camera:
        cam = bpy.data.objects.get(args.camera)
        if cam is None:
            raise ValueError(f"There is no camera named {args.camera!r} in {os.path.basename(args.blend)}.")
    else:
        cam = scene.camera
        if cam is None:
            raise ValueError(f"Scene {scene.name!r} in {os.path.basename(args.blend)} has no active camera; set one (Scene properties > Camera).")
    camera = blender_camera.camera_spec_dict(cam, scene)
    return {"blend": os.path.abspath(args.blend), "scene": scene.name, "frame": int(frame),
            "blender_version": bpy.app.version_string, "domain": domain, "camera": camera}


def pick_domain(domains, active, name):
    """The smoke domain to read when none is named: the rule of the operators (``state.resolve_domain``)
    -- the active object if it is a domain, else the only domain; several and none active is an error
    naming them."""
    if active in domains:
        return active
    if len(domains) == 1:
        return domains[0]
    if not domains:
        raise ValueError(f"{name} has no fluid domain object; add a smoke domain and bake it.")
    names = ", ".join(repr(o.name) for o in domains)
    raise ValueError(f"{name} has {len(domains)} smoke domains ({names}) and none is the active object; "
                     f"pick one with --domain NAME.")


def read_scene(request, progress, cancel):
    """The child's work: the request's scene as JSON-able data (errors as one sentence)."""
    args = SimpleNamespace(**request)
    try:
        return _extract(args)
    except ImportError as exc:
        raise QNetError(f"Reading a .blend needs the bpy module ({exc}); install it with `pip install bpy==5.0.1`.") from None
    except QNetError:
        raise
    except ValueError as exc:
        raise QNetError(str(exc)) from None
    except Exception as exc:  # noqa: BLE001 -- one sentence for the parent, the traceback on stderr
        traceback.print_exc()
        raise QNetError(f"Reading {args.blend!r} failed: {exc}") from None


if __name__ == "__main__":
    from .. import procs

    procs.serve(read_scene, WHAT, ADVICE)
