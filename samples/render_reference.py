"""Blender's own absorption-only reference renders of the sample scenes (Cycles, CPU).

Run with the Blender binary (Debian's Blender 3.4.1 was used):

    blender -b --factory-startup --python samples/render_reference.py -- \
        [--only plume,cloud] [--frames 38,40] [--samples N] [--max-steps N]
        [--step-rate 0.1] [--res WxH] [--tag _suffix]
    blender -b --factory-startup --python samples/render_reference.py -- --calibrate

Per scene and frame it writes (EXR only to a temporary folder, never into samples/)

    samples/NAME/cycles_T_fFFFF.npy      float32 (H, W) transmittance, row 0 = TOP of the image
    samples/NAME/cycles_T_fFFFF.json     the exact settings used and the render time
    samples/NAME/blender_density_fFFFF.npz  Blender's FluidDomainSettings.density_grid at that
                                         frame (what Cycles renders), array "density" shaped
                                         (nx, ny, nz) indexed [i, j, k], plus "texspace_location",
                                         "texspace_size" and "matrix_world"

The domain material is replaced by an absorption-only volume (Volume Absorption, colour black,
Density <- Attribute "density"), the world is a white background of strength 1 and the flow
objects are hidden, so each pixel = exp(-tau) along the camera ray through the pixel centre
(the pixel filter is a 0.01 px box).  Blender 3.4's Python has no numpy: arrays are written
with a tiny .npy writer below.
"""

import array
import io
import json
import math
import os
import struct
import sys
import tempfile
import time
import zipfile

import bpy
from mathutils import Vector

HERE = os.path.dirname(os.path.abspath(__file__))
# What the committed references used.  The adaptive domain is rotated about several axes, so
# Cycles 3.4's automatic step (the smallest |component| of the rotated voxel diagonal) is far
# below a voxel and every ray runs into volume_max_steps: there the step is
# (segment length) / max_steps; 1024 steps keep it at ~0.1 noise voxel and the render ~2 min.
SCENE_DEFAULTS = {
    "plume": {"frames": [38, 40], "samples": 128, "max_steps": 2048},
    "cloud": {"frames": [38, 40], "samples": 128, "max_steps": 2048},
    "adaptive": {"frames": [38, 40], "samples": 64, "max_steps": 1024},
    # The production-resolution ladder (noise x2; 64, 128 and 256 voxels across), rendered at its
    # camera's own 640x360 with 16 samples and step rate 0.25 (more samples or a finer step
    # changed the 64 rung by < 1e-4).  A render at 25 % of the camera differed from the exact
    # trilinear integral by ~10x more (p99 5.7e-3 against 6.6e-4 at full size, the cause not found),
    # so the references are at full size.
    # Their density grids are stored as half floats (lossless: the cache holds halves) to keep the
    # ladder within its 40 MB.
    "smoke64": {"frames": [40], "samples": 16, "max_steps": 2048, "step_rate": 0.25, "half": True},
    "smoke128": {"frames": [40], "samples": 16, "max_steps": 2048, "step_rate": 0.25, "half": True},
    "smoke256": {"frames": [40], "samples": 16, "max_steps": 2048, "step_rate": 0.25, "half": True},
}
DEFAULT_STEP_RATE = 0.1


# --------------------------------------------------------------------------- .npy writer


def npy_bytes(values, shape, descr="<f4"):
    header = "{'descr': '%s', 'fortran_order': False, 'shape': (%s), }" % (
        descr, "".join("%d, " % s for s in shape) if len(shape) != 1 else "%d," % shape[0])
    pad = 64 - (10 + len(header) + 1) % 64
    header = header + " " * pad + "\n"
    out = io.BytesIO()
    out.write(b"\x93NUMPY\x01\x00")
    out.write(struct.pack("<H", len(header)))
    out.write(header.encode("latin1"))
    if descr == "<f2":          # half floats: exactly what the cache stores, half the bytes
        step = 1 << 20
        for i in range(0, len(values), step):
            chunk = values[i:i + step]
            out.write(struct.pack("<%de" % len(chunk), *chunk))
        return out.getvalue()
    a = array.array("f", values)
    if sys.byteorder != "little":
        a.byteswap()
    out.write(a.tobytes())
    return out.getvalue()


def write_npy(path, values, shape):
    with open(path, "wb") as fh:
        fh.write(npy_bytes(values, shape))


# --------------------------------------------------------------------------- scene setup


def absorption_material(density_from_attribute=True, density=1.0, gradient_y=False):
    mat = bpy.data.materials.new("RefAbsorption")
    mat.use_nodes = True
    nt = mat.node_tree
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    out.target = "ALL"
    absn = nt.nodes.new("ShaderNodeVolumeAbsorption")
    absn.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    absn.inputs["Density"].default_value = density
    if density_from_attribute:
        attr = nt.nodes.new("ShaderNodeAttribute")
        attr.attribute_name = "density"
        nt.links.new(attr.outputs["Fac"], absn.inputs["Density"])
    elif gradient_y:  # density * generated.y (0 at y = -1 .. 1 at y = +1): heterogeneous path
        tc = nt.nodes.new("ShaderNodeTexCoord")
        sep = nt.nodes.new("ShaderNodeSeparateXYZ")
        mul = nt.nodes.new("ShaderNodeMath")
        mul.operation = "MULTIPLY"
        mul.inputs[1].default_value = density
        nt.links.new(tc.outputs["Generated"], sep.inputs[0])
        nt.links.new(sep.outputs["Y"], mul.inputs[0])
        nt.links.new(mul.outputs[0], absn.inputs["Density"])
    nt.links.new(absn.outputs["Volume"], out.inputs["Volume"])
    mat.cycles.volume_interpolation = "LINEAR"
    mat.cycles.homogeneous_volume = False
    return mat


def setup_render(sc, samples, step_rate, res=None, max_steps=2048):
    w = bpy.data.worlds.new("RefWhite")
    w.use_nodes = True
    bg = w.node_tree.nodes.get("Background")
    bg.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    bg.inputs["Strength"].default_value = 1.0
    sc.world = w
    r = sc.render
    r.engine = "CYCLES"
    if res:
        r.resolution_x, r.resolution_y = res
    r.resolution_percentage = 100
    r.film_transparent = False
    r.use_motion_blur = False
    r.use_border = False
    cy = sc.cycles
    cy.device = "CPU"
    cy.samples = samples
    cy.use_adaptive_sampling = False
    cy.use_denoising = False
    cy.seed = 0
    cy.use_animated_seed = False
    cy.pixel_filter_type = "BOX"
    cy.filter_width = 0.01
    cy.volume_step_rate = step_rate
    cy.volume_max_steps = max_steps
    cy.max_bounces = 16
    cy.volume_bounces = 0
    cy.transparent_max_bounces = 256
    cy.sample_clamp_direct = 0.0
    cy.sample_clamp_indirect = 0.0
    cy.film_exposure = 1.0
    vs = sc.view_settings
    sc.display_settings.display_device = "sRGB"
    vs.view_transform = "Standard"
    vs.look = "None"
    vs.exposure = 0.0
    vs.gamma = 1.0
    vs.use_curve_mapping = False
    sc.sequencer_colorspace_settings.name = "Linear"
    im = r.image_settings
    im.file_format = "OPEN_EXR"
    im.color_mode = "RGB"
    im.color_depth = "32"
    im.exr_codec = "ZIP"
    r.use_compositing = False
    r.use_sequencer = False


def render_T(sc, tmpdir, tag):
    """Render the scene; return (transmittance rows top-first as a flat list, W, H, seconds)."""
    path = os.path.join(tmpdir, tag + ".exr")
    sc.render.filepath = path
    t0 = time.time()
    bpy.ops.render.render(write_still=True)
    secs = time.time() - t0
    img = bpy.data.images.load(path, check_existing=False)
    W, H = img.size
    ch = img.channels
    buf = array.array("f", bytes(4 * W * H * ch))
    img.pixels.foreach_get(buf)
    bpy.data.images.remove(img)
    os.remove(path)
    rows = []
    for y in range(H - 1, -1, -1):  # Blender's buffer starts bottom-left: flip
        base = y * W * ch
        rows.extend(buf[base + x * ch] for x in range(W))  # red channel
    return rows, W, H, secs


def settings_record(sc, extra):
    cy = sc.cycles
    r = sc.render
    rec = {
        "blender_version": bpy.app.version_string,
        "engine": r.engine,
        "device": cy.device,
        "resolution_x": r.resolution_x,
        "resolution_y": r.resolution_y,
        "resolution_percentage": r.resolution_percentage,
        "samples": cy.samples,
        "volume_step_rate": cy.volume_step_rate,
        "volume_max_steps": cy.volume_max_steps,
        "pixel_filter_type": cy.pixel_filter_type,
        "filter_width": cy.filter_width,
        "seed": cy.seed,
        "use_denoising": cy.use_denoising,
        "use_adaptive_sampling": cy.use_adaptive_sampling,
        "transparent_max_bounces": cy.transparent_max_bounces,
        "view_transform": sc.view_settings.view_transform,
        "look": sc.view_settings.look,
        "exposure": sc.view_settings.exposure,
        "gamma": sc.view_settings.gamma,
        "film_transparent": r.film_transparent,
        "world": "Background white (1,1,1), strength 1",
        "material": "Volume Absorption colour (0,0,0), Density <- Attribute 'density' (Fac); "
                    "no surface shader; volume_interpolation LINEAR",
        "pixel_layout": "array[row, col]; row 0 = top of the image, col 0 = left; value = red "
                        "channel = exp(-tau) for the ray through the pixel centre "
                        "(Blender pixel (col + 0.5, H - 1 - row + 0.5) from the bottom-left)",
    }
    rec.update(extra)
    return rec


def density_npz(path, ob, ds, half=False):
    g = ds.density_grid
    vals = array.array("f", bytes(4 * len(g)))
    g.foreach_get(vals)
    res = list(ds.domain_resolution)
    amp = ds.noise_scale if ds.use_noise else 1
    nx, ny, nz = (r * amp for r in res)
    if nx * ny * nz != len(vals):
        raise RuntimeError("density_grid length %d != %d x %d x %d" % (len(vals), nx, ny, nz))
    # Blender's smoke arrays are x-fastest: index = i + nx * (j + ny * k).  Store [i, j, k]
    # (C order, k fastest) as the project's Volume convention wants.
    out = array.array("f", bytes(4 * len(vals)))
    n = 0
    for i in range(nx):
        for j in range(ny):
            base = i + nx * j
            step = nx * ny
            for k in range(nz):
                out[n] = vals[base + step * k]
                n += 1
    ev_me = ob.data
    mw = ob.matrix_world
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("density.npy", npy_bytes(out, (nx, ny, nz), "<f2" if half else "<f4"))
        z.writestr("texspace_location.npy", npy_bytes(list(ev_me.texspace_location), (3,)))
        z.writestr("texspace_size.npy", npy_bytes(list(ev_me.texspace_size), (3,)))
        z.writestr("matrix_world.npy",
                   npy_bytes([mw[i][j] for i in range(4) for j in range(4)], (4, 4)))
    return math.fsum(vals), max(vals) if len(vals) else 0.0, (nx, ny, nz)


# --------------------------------------------------------------------------- modes


def render_scene(name, frames, samples, step_rate, tag, res, max_steps, half=False):
    d = os.path.join(HERE, name)
    info = json.load(open(os.path.join(d, "scene.json")))
    bpy.ops.wm.open_mainfile(filepath=os.path.join(d, name + ".blend"))
    sc = bpy.context.scene
    dom = bpy.data.objects[info["domain_object"]]
    for fname in info["flow_objects"]:
        bpy.data.objects[fname].hide_render = True
    mat = absorption_material()
    dom.data.materials.clear()
    dom.data.materials.append(mat)
    setup_render(sc, samples, step_rate, res, max_steps)
    tmpdir = tempfile.mkdtemp(prefix="qnet_ref_")
    for f in frames:
        sc.frame_set(f)
        dg = bpy.context.evaluated_depsgraph_get()
        ev = dom.evaluated_get(dg)
        ds = ev.modifiers["Fluid"].domain_settings
        # a tagged (trial) render leaves the committed density grids alone
        npz_dir = tmpdir if tag else d
        dsum, dmax, shape = density_npz(os.path.join(npz_dir, "blender_density_f%04d.npz" % f),
                                        ev, ds, half)
        rows, W, H, secs = render_T(sc, tmpdir, "%s_%04d" % (name, f))
        stem = "cycles_T_f%04d%s" % (f, tag)
        write_npy(os.path.join(d, stem + ".npy"), rows, (H, W))
        rec = settings_record(sc, {
            "scene": name, "frame": f, "render_seconds": round(secs, 2),
            "blend": name + ".blend", "camera": sc.camera.name,
            "domain_object": dom.name,
            "density_grid_shape": list(shape), "density_grid_sum": dsum,
            "density_grid_max": dmax,
            "T_min": min(rows), "T_mean": math.fsum(rows) / len(rows), "T_max": max(rows),
        })
        with open(os.path.join(d, stem + ".json"), "w") as fh:
            json.dump(rec, fh, indent=1)
        print("[%s] frame %d: %dx%d in %.1f s, T min %.4f mean %.4f"
              % (name, f, W, H, secs, rec["T_min"], rec["T_mean"]))


def calibrate(samples, step_rate):
    """Constant-density cubes: compare the centre pixel with exp(-sigma * path length)."""
    results = []
    cases = [
        ("cube2_sigma0.5", 0.5, (1.0, 1.0, 1.0), 2.0),
        ("cube2_sigma2.0", 2.0, (1.0, 1.0, 1.0), 2.0),
        ("box_y_scaled1.5_sigma0.5", 0.5, (1.0, 1.5, 1.0), 3.0),
        # density rises linearly 0 -> 2 along the ray: tau = 2 * 0.5 * 2 = 2
        ("cube2_gradient_0_to_2", -2.0, (1.0, 1.0, 1.0), 1.0),
    ]
    tmpdir = tempfile.mkdtemp(prefix="qnet_cal_")
    for label, sigma, scale, path_len in cases:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        sc = bpy.context.scene
        bpy.ops.mesh.primitive_cube_add(size=2.0, location=(0, 0, 0))
        cube = bpy.context.active_object
        cube.scale = scale
        if sigma < 0:  # gradient case: density = |sigma| * generated.y, mean |sigma| / 2
            cube.data.materials.append(absorption_material(False, -sigma, gradient_y=True))
            sigma = -sigma
        else:
            cube.data.materials.append(absorption_material(False, sigma))
        cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
        sc.collection.objects.link(cam)
        cam.location = (0.0, -8.0, 0.0)
        cam.rotation_mode = "QUATERNION"
        cam.rotation_quaternion = Vector((0.0, 8.0, 0.0)).to_track_quat("-Z", "Y")
        sc.camera = cam
        setup_render(sc, samples, step_rate, (81, 61))
        rows, W, H, secs = render_T(sc, tmpdir, label)
        centre = rows[(H // 2) * W + W // 2]
        expect = math.exp(-sigma * path_len)
        rec = {"case": label, "sigma": sigma, "path_length": path_len,
               "centre_pixel": centre, "expected": expect,
               "rel_error": centre / expect - 1.0, "corner_pixel": rows[0],
               "render_seconds": round(secs, 2)}
        print("[calibrate]", json.dumps(rec))
        results.append(rec)
    return results


def main():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    opts = {"only": None, "frames": None, "samples": None, "step-rate": DEFAULT_STEP_RATE,
            "tag": "", "res": None, "max-steps": None}
    cal = False
    i = 0
    while i < len(argv):
        a = argv[i]
        if a == "--calibrate":
            cal = True
            i += 1
            continue
        if not a.startswith("--") or a[2:] not in opts:
            raise SystemExit("unknown argument " + a)
        opts[a[2:]] = argv[i + 1]
        i += 2
    step_rate = float(opts["step-rate"])
    if cal:
        res = calibrate(int(opts["samples"] or 32), step_rate)
        out = os.environ.get("QNET_CAL_OUT")
        if out:
            with open(out, "w") as fh:
                json.dump(res, fh, indent=1)
        return
    names = opts["only"].split(",") if opts["only"] else list(SCENE_DEFAULTS)
    for name in names:
        dflt = SCENE_DEFAULTS[name]
        res = tuple(int(v) for v in opts["res"].split("x")) if opts["res"] else dflt.get("res")
        step_rate = float(opts["step-rate"]) if opts["step-rate"] != DEFAULT_STEP_RATE else \
            dflt.get("step_rate", DEFAULT_STEP_RATE)
        frames = ([int(v) for v in opts["frames"].split(",")] if opts["frames"]
                  else dflt["frames"])
        samples = int(opts["samples"] or dflt["samples"])
        max_steps = int(opts["max-steps"] or dflt["max_steps"])
        render_scene(name, frames, samples, step_rate, opts["tag"], res, max_steps, dflt.get("half", False))


if __name__ == "__main__":
    main()
