"""Read a .blend's smoke domain and camera into JSON, for the bpy-free core's CLI.

Run by :func:`qnet_addon.io.blend.extract` as ``python -m qnet_addon.io.blend_child
FILE.blend --out OUT.json [--frame N] [--domain NAME] [--camera NAME]`` in a
separate process that has the bpy module.  It is the one file of the core that
imports bpy, only inside that child process; no core module imports it (a test
checks both).  It never evaluates the fluid modifiers (they
are switched off before the frame is set), and it leaves with ``os._exit`` so
a bpy process can never turn a finished job into a crash at interpreter exit.
"""
import argparse
import json
import os
import sys
import traceback

from . import blender_camera, blender_domain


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
    if args.frame is not None:
        scene.frame_set(args.frame)
    frame = scene.frame_current

    if args.domain:
        obj = bpy.data.objects.get(args.domain)
        if obj is None:
            raise ValueError(f"There is no object named {args.domain!r} in {os.path.basename(args.blend)}; "
                             f"smoke domains here: {[o.name for o in blender_domain.find_smoke_domains(scene)]}.")
    else:
        domains = blender_domain.find_smoke_domains(scene)
        if not domains:
            raise ValueError(f"{os.path.basename(args.blend)} has no fluid domain object; add a smoke domain and bake it.")
        active = bpy.context.view_layer.objects.active
        obj = active if active in domains else domains[0]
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


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("blend")
    p.add_argument("--out", required=True)
    p.add_argument("--frame", type=int)
    p.add_argument("--domain")
    p.add_argument("--camera")
    args = p.parse_args()
    code = 0
    try:
        result = {"ok": True, **_extract(args)}
    except ImportError as exc:
        result = {"ok": False, "error": f"Reading a .blend needs the bpy module ({exc}); install it with `pip install bpy==5.0.1`."}
        code = 2
    except ValueError as exc:
        result = {"ok": False, "error": str(exc)}
        code = 2
    except Exception as exc:  # report, never hang or crash at exit
        result = {"ok": False, "error": f"Reading {args.blend!r} failed: {exc}", "traceback": traceback.format_exc()}
        code = 1
    tmp = args.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(result, f)
    os.replace(tmp, args.out)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    main()
