"""Build, bake and save the sample smoke scenes with Blender's own Mantaflow.

Run with the Blender binary (Debian's Blender 3.4.1 was used):

    blender -b --factory-startup --python samples/make_samples.py -- [--only NAME] [--keep N]

For every scene NAME in (plume, cloud, adaptive, smoke64, smoke128, smoke256) this writes

    samples/NAME/NAME.blend          the scene (domain cache_directory = "//NAME_cache")
    samples/NAME/NAME_cache/         the REPLAY cache, only the last few frames kept
    samples/NAME/scene.json          summary: frames kept, object names, density per frame
    samples/NAME/blender_truth.json  placement data read back from Blender per kept frame

The bake itself is a ``scene.frame_set(f)`` loop over the frames with cache type REPLAY and
an ABSOLUTE cache directory (a ``//`` path wrote nothing headless).  After the bake the
cache directory is switched to the relative ``//NAME_cache`` and the file is saved; the
saved file is then reopened and every kept frame is read back from the cache (this is where
blender_truth.json comes from), so the JSON describes what a fresh Blender sees.

This script runs only inside Blender (it imports bpy); it is not part of the add-on.
"""

import array
import hashlib
import json
import math
import os
import shutil
import sys
import time

import bpy
from mathutils import Euler, Matrix, Vector

HERE = os.path.dirname(os.path.abspath(__file__))
N_FRAMES = 40

SCENES = {}


def scene(fn):
    SCENES[fn.__name__.replace("build_", "")] = fn
    return fn


# --------------------------------------------------------------------------- helpers


def reset():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    sc.frame_start = 1
    sc.frame_end = N_FRAMES
    sc.render.engine = "CYCLES"
    sc.render.resolution_x = 160
    sc.render.resolution_y = 120
    sc.render.resolution_percentage = 100
    return sc


def add_cube(name, size=2.0):
    me = bpy.data.meshes.new(name)
    h = size / 2.0
    verts = [(x, y, z) for x in (-h, h) for y in (-h, h) for z in (-h, h)]
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    me.from_pydata(verts, [], faces)
    me.update()
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def add_primitive(op, name, **kw):
    op(**kw)
    ob = bpy.context.active_object
    ob.name = name
    ob.data.name = name
    return ob


def make_domain(ob, res, cache_abs, **settings):
    mod = ob.modifiers.new("Fluid", "FLUID")
    mod.fluid_type = "DOMAIN"
    ds = mod.domain_settings
    ds.domain_type = "GAS"
    ds.resolution_max = res
    ds.cache_type = "REPLAY"
    ds.cache_data_format = "OPENVDB"
    ds.cache_noise_format = "OPENVDB"
    ds.cache_frame_start = 1
    ds.cache_frame_end = N_FRAMES
    ds.cache_directory = cache_abs
    for k, v in settings.items():
        setattr(ds, k, v)
    ob.display_type = "WIRE"
    return ds


def make_flow(ob, **settings):
    mod = ob.modifiers.new("Fluid", "FLUID")
    mod.fluid_type = "FLOW"
    fs = mod.flow_settings
    fs.flow_type = "SMOKE"
    fs.flow_behavior = "INFLOW"
    fs.flow_source = "MESH"
    for k, v in settings.items():
        setattr(fs, k, v)
    ob.hide_render = True  # emitters never show in the reference renders
    ob.display_type = "WIRE"
    return fs


def add_camera(name, location, target, lens=50.0):
    cam = bpy.data.cameras.new(name)
    cam.lens = lens
    cam.clip_start = 0.05
    cam.clip_end = 100.0
    ob = bpy.data.objects.new(name, cam)
    bpy.context.scene.collection.objects.link(ob)
    ob.location = Vector(location)
    d = Vector(target) - Vector(location)
    ob.rotation_mode = "QUATERNION"
    ob.rotation_quaternion = d.to_track_quat("-Z", "Y")
    bpy.context.scene.camera = ob
    return ob


def world_point(domain, local):
    """World position of a domain-local point (uses the evaluated world matrix)."""
    bpy.context.view_layer.update()
    return domain.matrix_world @ Vector(local)


def absorption_material(name="SmokeAbsorption"):
    """Absorption-only volume, coefficient = grid 'density' (colour black)."""
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nt = mat.node_tree
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    absn = nt.nodes.new("ShaderNodeVolumeAbsorption")
    absn.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    attr = nt.nodes.new("ShaderNodeAttribute")
    attr.attribute_name = "density"
    nt.links.new(attr.outputs["Fac"], absn.inputs["Density"])
    nt.links.new(absn.outputs["Volume"], out.inputs["Volume"])
    return mat


def white_world():
    w = bpy.data.worlds.new("White")
    w.use_nodes = True
    bg = w.node_tree.nodes.get("Background")
    bg.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    bg.inputs["Strength"].default_value = 1.0
    bpy.context.scene.world = w
    return w


def mat_list(m):
    return [[float(m[i][j]) for j in range(4)] for i in range(4)]


def vec(v):
    return [float(x) for x in v]


def files_digest(root):
    h = hashlib.sha256()
    for dp, dn, fn in sorted(os.walk(root)):
        dn.sort()
        for f in sorted(fn):
            p = os.path.join(dp, f)
            h.update(os.path.relpath(p, root).encode())
            with open(p, "rb") as fh:
                h.update(fh.read())
    return h.hexdigest()


# --------------------------------------------------------------------------- scenes


@scene
def build_plume(cache_abs):
    """Hard-edged plume: inflow cylinder on the floor of an axis-aligned cube domain."""
    reset()
    dom = add_cube("Domain")
    dom.location = (0.0, 0.0, 1.0)
    ds = make_domain(dom, 64, cache_abs, use_noise=False, use_adaptive_domain=False,
                     use_dissolve_smoke=False, vorticity=0.0, alpha=1.0, beta=1.0)
    src = add_primitive(bpy.ops.mesh.primitive_cylinder_add, "Emitter", vertices=32,
                        radius=0.28, depth=0.12, location=(0.0, 0.0, 0.06))
    make_flow(src, density=1.0, temperature=1.0, volume_density=1.0, surface_distance=1.0,
              use_initial_velocity=True, velocity_coord=(0.0, 0.0, 0.6))
    add_camera("Camera", (0.0, -4.3, 1.2), (0.0, 0.0, 1.0))
    return dom, ds, [src]


@scene
def build_cloud(cache_abs):
    """Soft cloud: low-density sphere emitter switched off early, slow dissolve, weak buoyancy;
    rotated and non-uniformly scaled domain."""
    reset()
    dom = add_cube("Domain")
    dom.location = (0.2, -0.1, 0.3)
    dom.rotation_euler = Euler((math.radians(10.0), 0.0, math.radians(30.0)), "XYZ")
    dom.scale = (1.5, 1.0, 1.25)
    ds = make_domain(dom, 56, cache_abs, use_noise=False, use_adaptive_domain=False,
                     use_dissolve_smoke=False, vorticity=0.0, alpha=-0.2, beta=0.6)
    c = world_point(dom, (0.0, 0.0, -0.45))
    src = add_primitive(bpy.ops.mesh.primitive_ico_sphere_add, "Emitter", subdivisions=3,
                        radius=0.3, location=c)
    fs = make_flow(src, density=0.9, temperature=1.0, volume_density=0.3, surface_distance=6.0,
                   use_initial_velocity=False)
    fs.use_inflow = True
    fs.keyframe_insert("use_inflow", frame=1)
    fs.keyframe_insert("use_inflow", frame=14)
    fs.use_inflow = False
    fs.keyframe_insert("use_inflow", frame=15)
    add_camera("Camera", world_point(dom, (0.0, 0.0, 0.0)) + Vector((2.8, -2.7, 1.0)),
               world_point(dom, (0.0, 0.0, 0.05)))
    return dom, ds, [src]


@scene
def build_adaptive(cache_abs):
    """Adaptive domain with noise x2, rotated, non-uniformly scaled, parented to a rotated and
    translated empty; a small emitter sweeps across the domain so the adaptive box moves."""
    reset()
    empty = bpy.data.objects.new("DomainParent", None)
    bpy.context.scene.collection.objects.link(empty)
    empty.location = (0.6, -0.4, 0.9)
    empty.rotation_euler = Euler((0.0, math.radians(15.0), math.radians(40.0)), "XYZ")
    dom = add_cube("Domain")
    dom.parent = empty
    dom.matrix_parent_inverse = Matrix.Identity(4)
    dom.location = (0.1, 0.2, 0.0)
    dom.rotation_euler = Euler((math.radians(12.0), math.radians(-8.0), math.radians(20.0)), "XYZ")
    dom.scale = (1.5, 1.0, 1.25)
    ds = make_domain(dom, 40, cache_abs, use_noise=True, noise_scale=2, use_adaptive_domain=True,
                     adapt_margin=2, adapt_threshold=0.005, additional_res=0,
                     use_dissolve_smoke=True, dissolve_speed=25, use_dissolve_smoke_log=True,
                     vorticity=0.05, alpha=1.0, beta=1.0)
    src = add_primitive(bpy.ops.mesh.primitive_uv_sphere_add, "Emitter", segments=16,
                        ring_count=8, radius=0.14, location=(0, 0, 0))
    make_flow(src, density=1.0, temperature=1.0, volume_density=1.0, surface_distance=1.0)
    for f, p in ((1, (-0.6, -0.35, -0.45)), (N_FRAMES, (0.55, 0.25, -0.3))):
        src.location = world_point(dom, p)
        src.keyframe_insert("location", frame=f)
    for fc in src.animation_data.action.fcurves:
        for kp in fc.keyframe_points:
            kp.interpolation = "LINEAR"
    add_camera("Camera", world_point(dom, (0.0, 0.0, 0.0)) + Vector((-1.3, -4.4, 1.0)),
               world_point(dom, (0.0, 0.0, 0.1)))
    return dom, ds, [src]


def _smoke_ladder(cache_abs, base_res):
    """Production-resolution smoke: two emitters with noise x2 in an axis-aligned domain, the
    same simulation at every rung of the ladder (only ``resolution_max`` differs), so frame times
    can be compared against voxels across (64, 128, 256 for base 32, 64, 128)."""
    sc = reset()
    sc.render.resolution_x = 640
    sc.render.resolution_y = 360
    dom = add_cube("Domain")
    dom.location = (0.0, 0.0, 1.0)
    dom.scale = (1.0, 0.7, 1.0)            # thinner in depth: 256 x 180 x 256 noise voxels at the top rung
    ds = make_domain(dom, base_res, cache_abs, use_noise=True, noise_scale=2, use_adaptive_domain=False,
                     use_dissolve_smoke=True, dissolve_speed=60, use_dissolve_smoke_log=True,
                     vorticity=0.15, alpha=1.0, beta=0.8)
    ds.noise_strength = 1.2
    flows = []
    for name, loc, r, vel in (("Emitter", (-0.35, 0.08, 0.08), 0.2, (0.2, 0.0, 0.35)),
                              ("Emitter2", (0.4, -0.15, 0.08), 0.15, (-0.15, 0.1, 0.5))):
        src = add_primitive(bpy.ops.mesh.primitive_cylinder_add, name, vertices=32,
                            radius=r, depth=0.1, location=loc)
        make_flow(src, density=1.0, temperature=1.0, volume_density=1.0, surface_distance=1.0,
                  use_initial_velocity=True, velocity_coord=vel)
        flows.append(src)
    add_camera("Camera", (1.3, -4.5, 1.2), (0.0, 0.0, 0.95), lens=35.0)
    return dom, ds, flows


#: The resolution ladder; KEEP overrides ``--keep``: the 256 rung keeps two frames, the lower rungs
#: only the last (they serve the crossover study at one frame), so the ladder stays within 40 MB.
KEEP = {"smoke64": 1, "smoke128": 1, "smoke256": 2}


@scene
def build_smoke64(cache_abs):
    return _smoke_ladder(cache_abs, 32)


@scene
def build_smoke128(cache_abs):
    return _smoke_ladder(cache_abs, 64)


@scene
def build_smoke256(cache_abs):
    return _smoke_ladder(cache_abs, 128)


# --------------------------------------------------------------------------- bake / save


def grid_values(ds):
    """FluidDomainSettings.density_grid as an array('f') (Blender 3.4's Python has no numpy)."""
    g = ds.density_grid
    a = array.array("f", bytes(4 * len(g)))
    if len(g):
        g.foreach_get(a)
    return a


def density_stats(ds):
    a = grid_values(ds)
    if len(a) == 0:
        return 0.0, 0.0, 0
    return float(math.fsum(a)), float(max(a)), len(a)


def bake(name, keep):
    out_dir = os.path.join(HERE, name)
    cache_abs = os.path.join(out_dir, name + "_cache")
    if os.path.isdir(out_dir):
        shutil.rmtree(out_dir)
    os.makedirs(cache_abs)
    dom, ds, flows = SCENES[name](cache_abs)
    sc = bpy.context.scene
    sc.render.engine = "CYCLES"
    white_world()
    dom.data.materials.clear()
    dom.data.materials.append(absorption_material())

    t0 = time.time()
    per_frame = {}
    for f in range(1, N_FRAMES + 1):
        sc.frame_set(f)
        ev = dom.evaluated_get(bpy.context.evaluated_depsgraph_get())
        s, m, n = density_stats(ev.modifiers["Fluid"].domain_settings)
        per_frame[f] = (s, m, n)
    bake_s = time.time() - t0
    print(f"[{name}] baked {N_FRAMES} frames in {bake_s:.1f} s")

    kept = list(range(N_FRAMES - keep + 1, N_FRAMES + 1))
    removed = 0
    for sub in ("data", "noise", "config", "mesh", "particles", "guiding"):
        d = os.path.join(cache_abs, sub)
        if not os.path.isdir(d):
            continue
        for fn in sorted(os.listdir(d)):
            stem = os.path.splitext(fn)[0]
            try:
                fr = int(stem.rsplit("_", 1)[1])
            except (IndexError, ValueError):
                continue
            if fr not in kept:
                os.remove(os.path.join(d, fn))
                removed += 1
    print(f"[{name}] kept frames {kept}, removed {removed} cache files")

    ds.cache_directory = "//" + name + "_cache"
    best = max(kept, key=lambda f: per_frame[f][0])
    sc.frame_start = kept[0]
    sc.frame_end = kept[-1]
    sc.frame_current = best
    blend = os.path.join(out_dir, name + ".blend")
    bpy.ops.wm.save_as_mainfile(filepath=blend, compress=True, copy=False)
    for fn in os.listdir(out_dir):
        if fn.endswith(".blend1"):
            os.remove(os.path.join(out_dir, fn))
    info = {
        "name": name,
        "blend": name + ".blend",
        "cache_directory": "//" + name + "_cache",
        "frames_baked": [1, N_FRAMES],
        "frames_kept": kept,
        "frame_most_smoke": best,
        "domain_object": dom.name,
        "domain_parent": dom.parent.name if dom.parent else None,
        "flow_objects": [o.name for o in flows],
        "camera": sc.camera.name,
        "resolution_max": ds.resolution_max,
        "use_noise": bool(ds.use_noise),
        "noise_scale": int(ds.noise_scale),
        "use_adaptive_domain": bool(ds.use_adaptive_domain),
        "cache_type": ds.cache_type,
        "cache_data_format": ds.cache_data_format,
        "bake_seconds": round(bake_s, 1),
        "blender_version": bpy.app.version_string,
        "density_grid_at_bake": {
            str(f): {"sum": per_frame[f][0], "max": per_frame[f][1], "n_values": per_frame[f][2]}
            for f in kept
        },
        "note": (
            "density_grid_at_bake: Blender's FluidDomainSettings.density_grid (the high-res "
            "noise density when noise is on) read during the bake; the same numbers read back "
            "from the reopened file are in blender_truth.json"
        ),
    }
    return blend, info


def read_back(blend, name, info):
    """Reopen the saved file and record what Blender sees at each kept frame."""
    cache_dir = os.path.join(os.path.dirname(blend), name + "_cache")
    digest_before = files_digest(cache_dir)
    bpy.ops.wm.open_mainfile(filepath=blend)
    sc = bpy.context.scene
    dom = bpy.data.objects[info["domain_object"]]
    cam = sc.camera
    frames = {}
    for f in info["frames_kept"]:
        sc.frame_set(f)
        dg = bpy.context.evaluated_depsgraph_get()
        ev = dom.evaluated_get(dg)
        ds = ev.modifiers["Fluid"].domain_settings
        me = ev.data
        co = [ev.matrix_world @ v.co for v in me.vertices]
        loc = [v.co.copy() for v in me.vertices]
        s, m, n = density_stats(ds)
        res = list(ds.domain_resolution)
        frames[str(f)] = {
            "domain_matrix_world": mat_list(ev.matrix_world),
            "domain_matrix_basis": mat_list(dom.matrix_basis),
            "domain_matrix_parent_inverse": mat_list(dom.matrix_parent_inverse),
            "parent": dom.parent.name if dom.parent else None,
            "parent_matrix_world": mat_list(dom.parent.matrix_world) if dom.parent else None,
            "evaluated_mesh_n_vertices": len(me.vertices),
            "evaluated_mesh_bbox_object": [vec(Vector([min(p[i] for p in loc) for i in range(3)])),
                                           vec(Vector([max(p[i] for p in loc) for i in range(3)]))],
            "evaluated_mesh_bbox_world": [[min(p[i] for p in co) for i in range(3)],
                                          [max(p[i] for p in co) for i in range(3)]],
            "evaluated_mesh_vertices_object": [vec(p) for p in loc] if len(loc) <= 8 else None,
            "texspace_location": vec(me.texspace_location),
            "texspace_size": vec(me.texspace_size),
            "use_auto_texspace": bool(me.use_auto_texspace),
            "domain_resolution": res,
            "start_point": vec(ds.start_point),
            "cell_size": vec(ds.cell_size),
            "density_grid_len": n,
            "density_grid_sum": s,
            "density_grid_max": m,
        }
        print(f"[{name}] reopened frame {f}: res {res} n {n} sum {s:.3f} max {m:.3f}")
        if n == 0 or s <= 0.0:
            raise RuntimeError(f"{name}: frame {f} has no density after reopening")
    ds = dom.modifiers["Fluid"].domain_settings
    settings = {}
    for p in ds.bl_rna.properties:
        if p.identifier in ("rna_type",) or p.type in ("POINTER", "COLLECTION"):
            continue
        if p.identifier.endswith("_grid"):
            continue
        try:
            v = getattr(ds, p.identifier)
        except Exception:
            continue
        if isinstance(v, (bool, int, float, str)):
            settings[p.identifier] = v
        else:
            try:
                settings[p.identifier] = [float(x) for x in v]
            except TypeError:
                pass
    cd = cam.data
    r = sc.render
    truth = {
        "blender_version": bpy.app.version_string,
        "domain_object": dom.name,
        "matrix_conventions": "row-major lists: M[i][j] = row i, column j; world = M @ [x,y,z,1]",
        "mesh_vertex_order_note": "bbox_object is the EVALUATED mesh (Blender resizes an adaptive "
                                  "domain mesh to the adaptive box each frame)",
        "frames": frames,
        "domain_settings": settings,
        "camera": {
            "name": cam.name,
            "matrix_world": mat_list(cam.matrix_world),
            "type": cd.type,
            "lens": cd.lens,
            "lens_unit": cd.lens_unit,
            "angle": cd.angle,
            "angle_x": cd.angle_x,
            "angle_y": cd.angle_y,
            "sensor_width": cd.sensor_width,
            "sensor_height": cd.sensor_height,
            "sensor_fit": cd.sensor_fit,
            "shift_x": cd.shift_x,
            "shift_y": cd.shift_y,
            "clip_start": cd.clip_start,
            "clip_end": cd.clip_end,
            "ortho_scale": cd.ortho_scale,
        },
        "render": {
            "resolution_x": r.resolution_x,
            "resolution_y": r.resolution_y,
            "resolution_percentage": r.resolution_percentage,
            "pixel_aspect_x": r.pixel_aspect_x,
            "pixel_aspect_y": r.pixel_aspect_y,
        },
    }
    digest_after = files_digest(cache_dir)
    if digest_after != digest_before:
        raise RuntimeError(f"{name}: reopening the file changed the cache directory")
    return truth


def main():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    only = None
    keep = 5
    i = 0
    while i < len(argv):
        if argv[i] == "--only":
            only = argv[i + 1].split(",")
            i += 2
        elif argv[i] == "--keep":
            keep = int(argv[i + 1])
            i += 2
        else:
            raise SystemExit(f"unknown argument {argv[i]}")
    names = only or list(SCENES)
    for name in names:
        t0 = time.time()
        blend, info = bake(name, KEEP.get(name, keep) if only is None or '--keep' not in argv else keep)
        truth = read_back(blend, name, info)
        out_dir = os.path.dirname(blend)
        info["domain_resolution_per_frame"] = {f: v["domain_resolution"]
                                               for f, v in truth["frames"].items()}
        info["total_seconds"] = round(time.time() - t0, 1)
        with open(os.path.join(out_dir, "scene.json"), "w") as fh:
            json.dump(info, fh, indent=1)
        with open(os.path.join(out_dir, "blender_truth.json"), "w") as fh:
            json.dump(truth, fh, indent=1)
        print(f"[{name}] done in {info['total_seconds']} s")


if __name__ == "__main__":
    main()
