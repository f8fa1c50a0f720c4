"""Blender-side state: the extension's properties and the helpers that read
Blender data into plain values for the core (and write results back).

Property groups
---------------
``Scene.qnet`` (:class:`QNET_PG_settings`)
    the panel's settings: source, fit, render, turntable; and the figures of
    the last render (hidden JSON).
``Object.qnet`` (:class:`QNET_PG_model`)
    the trained model of a smoke domain, stored with the object in the .blend:
    base64 of ``Proxy.to_bytes()`` (or of a ``ProxySequence``, one proxy per fitted
    frame, after a frame-range fit) plus a JSON summary, a short key of the data
    (what ``poll`` and ``draw`` look at, so they never copy the megabytes of the
    model), and what was last read from its cache.  A model belongs to whatever
    object carries it: renders check it against the volume (grid, placement,
    frame, densities: ``Proxy.check_matches``), never against the object's name,
    so a renamed or duplicated domain keeps working.

Preferences (:class:`QNET_AP_preferences`)
    the machine's settings, kept in Blender's preferences rather than in every
    .blend: the fit device, the render workers, and a Python environment with
    PyTorch for the fit worker.

The result images ``OD *`` are float images packed into the .blend (OpenEXR),
updated in place, so they survive a save and a reopen and stay linked to the
user's nodes.
"""

import hashlib
import importlib.util
import json
import math
import os

import bpy
import numpy as np
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty
from bpy.types import AddonPreferences, PropertyGroup

from ..qnet_addon import integrators
from ..qnet_addon.io.blender_domain import domain_spec_dict, find_fluid_domain_modifier, find_smoke_domains
from ..qnet_addon.io.blender_camera import camera_spec_dict

IMAGE_NAMES = {"qnet": "OD Q-Net", "dda": "OD DDA", "error": "OD Error"}


def _method_items():
    """The panel's methods from the integrator registry (baselines left out), plus Both."""
    items = [(m.upper(), label, desc) for m, label, desc in integrators.method_items()]
    ref, approx = (integrators.get(m).label for m in integrators.COMPARE)
    return items + [('BOTH', "Both", f"{approx} and {ref}, and their error overlay")]


#: EnumProperty items of the render method and the interpolation, from the registry.
METHOD_ITEMS = _method_items()
INTERPOLATION_ITEMS = [(f.upper(), label, desc) for f, label, desc in integrators.field_items("dda")]


def methods_of(identifier):
    """The core's method names for a Method enum identifier ('DDA', 'BOTH', ...)."""
    return integrators.expand_methods(identifier.lower())


def needs_model(identifier):
    """Whether the Method enum value renders from a fitted proxy."""
    return any(integrators.get(m).source == "proxy" for m in methods_of(identifier))


#: What a Fit covers: the Source frame (one proxy), or a frame range (a proxy sequence).
FIT_RANGE_ITEMS = [
    ('CURRENT', "Current Frame", "Fit the Source frame; the model is one proxy"),
    ('SCENE', "Scene Range", "Fit every frame of the scene's frame range (with its step), each starting from "
                             "the previous frame's fit; the model is a proxy sequence"),
    ('CUSTOM', "Custom Range", "Fit every frame from First to Last, each starting from the previous frame's fit; "
                               "the model is a proxy sequence"),
]


def _poll_domain(self, obj):
    return find_fluid_domain_modifier(obj) is not None


def _redraw(self, context):
    tag_redraw(context)


def model_key(text):
    """The short key of a stored model's text ("" for none)."""
    return hashlib.sha1(text.encode("ascii", "replace")).hexdigest()[:16] if text else ""


def _data_changed(self, context):
    self.key = model_key(self.data)      # once per write of the model, never per redraw


class QNET_PG_model(PropertyGroup):
    """A Q-Net model stored with its smoke domain object."""

    data: StringProperty(name="Model Data", description="Base64 of the model's .npz bytes",
                         options={'HIDDEN'}, update=_data_changed)
    key: StringProperty(name="Model Key", description="Short hash of the model data (empty: no model)",
                        options={'HIDDEN'})
    summary: StringProperty(name="Model Summary", description="JSON figures of the model's fit",
                            options={'HIDDEN'})
    source: StringProperty(name="Source Summary", description="JSON figures of what was read from the cache",
                           options={'HIDDEN'})


class QNET_PG_settings(PropertyGroup):
    """Settings of the Fit & Render Optical Depth panel."""

    # ---------------------------------------------------------------- source
    domain: PointerProperty(
        name="Domain", type=bpy.types.Object, poll=_poll_domain,
        description="Smoke domain to fit and render (empty: the active object, or the scene's only domain)")
    use_scene_frame: BoolProperty(
        name="Current Frame", default=True,
        description="Read the scene's current frame (off: the frame below)")
    frame: IntProperty(name="Frame", default=1, min=0, description="Cache frame to read")
    # ------------------------------------------------------------------- fit
    # soft_max: the slider's range stays where models are megabytes, not a gigabyte (16^3 nets x 4096)
    neurons: IntProperty(name="Neurons", default=64, min=1, max=4096, soft_max=512,
                         description="Hidden neurons of each net")
    neurons_auto: BoolProperty(name="Auto Neurons", default=True,
                               description="Per brick: more units where the error misses the target, fewer where the smoke is smooth")
    bricks: IntProperty(name="Bricks", default=1, min=1, max=16, soft_max=8,
                        description="Bricks per axis (1: one net over the whole smoke)")
    bricks_auto: BoolProperty(name="Auto Bricks", default=True,
                              description="Bricks of about 10 voxels; empty ones get no net, each brick its own unit count")
    stop: EnumProperty(
        name="Stop", default='TARGET', description="When a fit stops",
        items=[('TIME', "Time Budget", "Train for the time budget"),
               ('TARGET', "Target Error", "Stop as soon as the density error meets the target (time budget caps it)")])
    seconds: FloatProperty(name="Time Budget", default=30.0, min=0.5, max=36000.0, unit='TIME_ABSOLUTE',
                           description="Wall-clock seconds for the whole fit of a frame (of each frame of a range)")
    fit_range: EnumProperty(name="Frames", default='CURRENT', items=FIT_RANGE_ITEMS,
                            description="The frames a fit covers: the Source frame, or a frame range")
    fit_frame_start: IntProperty(name="First", default=1, min=0, description="First frame of the fit's custom range")
    fit_frame_end: IntProperty(name="Last", default=250, min=0, description="Last frame of the fit's custom range")
    target_error: FloatProperty(name="Target Error", default=3.0, min=0.001, max=100.0, subtype='PERCENTAGE',
                                description="Target density RMSE, in percent of the maximum density. A looser "
                                            "target lets the auto mode keep larger bricks, which render faster")
    # ---------------------------------------------------------------- render
    method: EnumProperty(name="Method", default='BOTH', items=METHOD_ITEMS,
                         description="How to render the optical depth")
    interpolation: EnumProperty(name="Interpolation", default=integrators.DEFAULT_FIELD.upper(),
                                items=INTERPOLATION_ITEMS,
                                description="How the DDA reads the density between voxel centres")
    resolution_percentage: IntProperty(
        name="Resolution", default=25, min=1, max=400, subtype='PERCENTAGE',
        description="Percentage of the scene's render size")
    output: EnumProperty(
        name="Values", default='TAU', description="What the result images hold",
        items=[('TAU', "Optical Depth", "Images hold tau"),
               ('TRANSMITTANCE', "Transmittance", "Images hold exp(-tau)")])
    schedule: EnumProperty(
        name="Schedule", default='DYNAMIC', description="How rays are shared among the render workers",
        items=[('DYNAMIC', "Dynamic", "Workers take chunks of rays as they finish"),
               ('STATIC', "Static", "Rays are split evenly up front")])
    chunk: IntProperty(name="Chunk", default=4096, min=64, max=1 << 22, description="Rays per work chunk")
    slack: FloatProperty(name="Slack", default=0.1, min=1e-6, max=10.0, precision=3,
                         description="Slack of the relative error |tau - tau_ref| / (tau_ref + slack)")
    error_max: FloatProperty(name="Overlay Maximum", default=0.1, min=1e-6, max=100.0, precision=3,
                             description="Relative error shown in the overlay's brightest colour")
    density_multiplier: FloatProperty(name="Density Multiplier", default=1.0, min=0.0,
                                      description="Scale the density (Blender's volume shader density)")
    # ------------------------------------------------------------- turntable
    turntable_axis: EnumProperty(
        name="Axis", default='Z', description="The axis the turntable's camera orbits",
        items=[('X', "X", "Orbit about the X axis"), ('Y', "Y", "Orbit about the Y axis"),
               ('Z', "Z", "Orbit about the Z axis"), ('ZSIN', "Z Wobble", "Orbit about Z with a sinusoidal elevation")])
    turntable_distance: FloatProperty(name="Distance", default=0.0, min=0.0, unit='LENGTH',
                                      description="Camera distance from the smoke's centre (0: far enough to see all of it from every angle)")
    turntable_step: FloatProperty(name="Step", default=math.radians(2.5), min=math.radians(0.01),
                                  max=2 * math.pi, subtype='ANGLE', description="Angle between views")
    turntable_dir: StringProperty(name="Output", default="//turntable/", subtype='DIR_PATH',
                                  description="Folder for the turntable's images, CSV and plots")
    # ----------------------------------------------------------- last results
    last_render: StringProperty(name="Last Render", options={'HIDDEN'},
                                description="JSON figures of the last render")
    last_turntable: StringProperty(name="Last Turntable", options={'HIDDEN'},
                                   description="JSON figures of the last turntable run")


#: The error overlay's colour map (the one ``work.error_overlay`` uses) at the legend's stops.
LEGEND_MAP = "magma"
LEGEND_STOPS = (0.0, 0.25, 0.5, 0.75, 1.0)


def legend_colours():
    """The overlay's colour (linear RGB) at each of :data:`LEGEND_STOPS`."""
    from ..qnet_addon.metrics import colormap
    return [tuple(float(c) for c in colormap(np.array([x]), 0.0, 1.0, LEGEND_MAP)[0]) for x in LEGEND_STOPS]


# -------------------------------------------------------------- preferences
ROOT_PACKAGE = __package__.rpartition(".")[0]      # the extension's package: what Blender enables


def _prefs_changed(self, context):
    torch_available(refresh=True)


class QNET_AP_preferences(AddonPreferences):
    """The machine's settings (the same for every .blend)."""

    bl_idname = ROOT_PACKAGE

    device: EnumProperty(
        name="Fit Device", default='CPU', description="Where the fit trains",
        items=[('CPU', "CPU", "Train on the CPU"), ('CUDA', "CUDA", "Train on an NVIDIA GPU (CUDA build of PyTorch)")])
    workers: IntProperty(name="Render Workers", default=0, min=0, max=256,
                         description="Render worker processes (0: one per core)")
    torch_python: StringProperty(
        name="PyTorch Python", default="", subtype='FILE_PATH', update=_prefs_changed,
        description="A Python interpreter (or the folder of a virtual or conda environment) that already has "
                    "PyTorch: the fit worker runs with it instead of Blender's Python (empty: Blender's Python, "
                    "with PyTorch installed from the Q-Net panel)")

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.prop(self, "device")
        layout.prop(self, "workers")
        layout.prop(self, "torch_python")
        exe, problem = _resolve_python(self.torch_python)
        if problem:
            layout.label(text=problem, icon='ERROR')
        elif exe:
            layout.label(text=f"The fit worker runs with {exe}", icon='CHECKMARK')


class _Defaults:
    """The preferences' defaults, where the extension is loaded without being an enabled add-on."""

    device, workers, torch_python = 'CPU', 0, ""


def preferences(context=None):
    """The extension's preferences (or their defaults, where it was loaded by a script rather than
    enabled as an add-on)."""
    prefs = (context or bpy.context).preferences
    addon = prefs.addons.get(ROOT_PACKAGE) if prefs is not None else None
    return getattr(addon, "preferences", None) or _Defaults()


_PYTHON_NAMES = (os.path.join("bin", "python3"), os.path.join("bin", "python"), os.path.join("Scripts", "python.exe"),
                 "python.exe", "python3", "python")


def _resolve_python(path):
    """``(interpreter or None, problem sentence or None)`` for the PyTorch Python preference."""
    if not path:
        return None, None
    if path.startswith("//"):
        return None, (f"The PyTorch Python {path!r} in the Q-Net preferences is relative to a .blend; give an "
                      "absolute path")
    full = os.path.abspath(os.path.expanduser(path))
    if os.path.isdir(full):
        for name in _PYTHON_NAMES:
            cand = os.path.join(full, name)
            if os.path.isfile(cand) and os.access(cand, os.X_OK):
                return cand, None
        return None, (f"The folder {full!r} (PyTorch Python, Q-Net preferences) holds no bin/python; give the "
                      "environment's interpreter or clear the setting")
    if not (os.path.isfile(full) and os.access(full, os.X_OK)):
        return None, (f"The PyTorch Python {full!r} in the Q-Net preferences is not a program; give the "
                      "environment's interpreter or clear the setting")
    return full, None


def fit_python(context=None):
    """The interpreter the fit worker runs with (None: the one the core picks, Blender's Python)."""
    return _resolve_python(preferences(context).torch_python)[0]


def fit_python_problem(context=None):
    return _resolve_python(preferences(context).torch_python)[1]


CLASSES = (QNET_PG_model, QNET_PG_settings, QNET_AP_preferences)


def register_properties():
    bpy.types.Scene.qnet = PointerProperty(type=QNET_PG_settings)
    bpy.types.Object.qnet = PointerProperty(type=QNET_PG_model)


def unregister_properties():
    for owner, name in ((bpy.types.Object, "qnet"), (bpy.types.Scene, "qnet")):
        if hasattr(owner, name):
            delattr(owner, name)


# ------------------------------------------------------------------- reading
def settings(context):
    return context.scene.qnet


def resolve_domain(context):
    """The picked domain, else the active object if it is a domain, else the scene's only domain."""
    s = settings(context)
    if s.domain is not None:
        return s.domain
    obj = getattr(context, "active_object", None)
    if obj is None and context.view_layer is not None:
        obj = context.view_layer.objects.active
    if find_fluid_domain_modifier(obj) is not None:
        return obj
    domains = find_smoke_domains(context.scene)
    return domains[0] if len(domains) == 1 else None


def domain_problem(context):
    if resolve_domain(context) is None:
        n = len(find_smoke_domains(context.scene))
        if n > 1:
            return "Several smoke domains: select one or pick it in the Q-Net panel"
        return "No smoke domain: select one or pick it in the Q-Net panel"
    return None


def camera_problem(context):
    if context.scene.camera is None:
        return "The scene has no active camera; set one in Scene properties"
    return None


def model_problem(context):
    obj = resolve_domain(context)
    if obj is None:
        return domain_problem(context)
    if not has_model(obj):
        return f"'{obj.name}' has no Q-Net model; fit or import one"
    return None


def has_model(obj):
    """Whether ``obj`` carries a model: looks at the short key, never copies the model's text."""
    return bool(obj.qnet.key)


def fill_model_keys():
    """Files saved before the key existed: give each stored model its key (``load_post``)."""
    for obj in bpy.data.objects:
        q = getattr(obj, "qnet", None)
        if q is not None and not q.key and q.data:
            q.key = model_key(q.data)


def object_uid(obj):
    """What identifies ``obj`` for the whole session, whatever it is renamed to."""
    return int(obj.session_uid)


def object_by_uid(uid):
    return next((o for o in bpy.data.objects if int(o.session_uid) == uid), None)


_TORCH = {}


def torch_available(refresh=False):
    """Whether the fit can import PyTorch: a Python environment set in the preferences (the fit worker
    runs with it), else Blender's own Python."""
    if fit_python() is not None:
        return True
    if refresh or "ok" not in _TORCH:
        importlib.invalidate_caches()
        _TORCH["ok"] = importlib.util.find_spec("torch") is not None
    return _TORCH["ok"]


def torch_problem(context=None):
    """Why a fit cannot run for want of PyTorch (a sentence), or None."""
    problem = fit_python_problem(context)
    if problem:
        return problem
    if not torch_available():
        return ("Fitting needs PyTorch; install it from the Q-Net panel, or set a Python environment that has it "
                "in the extension's preferences")
    return None


def relative_path_problem(path, what):
    """A ``//`` path in a file never saved would land in Blender's working folder: a sentence, or None."""
    if path and path.startswith("//") and not bpy.data.filepath:
        return (f"The {what} {path!r} is relative to the .blend file, which is not saved yet; save the file "
                "first or give an absolute path")
    return None



def current_frame(context):
    s = settings(context)
    return int(context.scene.frame_current if s.use_scene_frame else s.frame)


def fit_frame_list(context, which=None):
    """The frames a Fit covers (``which``: a FIT_RANGE_ITEMS identifier, default the panel's):
    None for the Source frame alone, else the list.  ValueError (one sentence) for a range
    that ends before it starts."""
    s, scene = settings(context), context.scene
    which = which or s.fit_range
    if which == 'CURRENT':
        return None
    if which == 'SCENE':
        first, last, step = int(scene.frame_start), int(scene.frame_end), max(1, int(scene.frame_step))
        where = "The scene's frame range"
    else:
        first, last, step = int(s.fit_frame_start), int(s.fit_frame_end), 1
        where = "The fit's custom frame range"
    if last < first:
        raise ValueError(f"{where} {first}-{last} ends before it starts; set its last frame to {first} or later.")
    return list(range(first, last + 1, step))


def domain_spec(obj):
    return domain_spec_dict(obj, bpy.data.filepath)


def camera_spec(context):
    return camera_spec_dict(context.scene.camera, context.scene)


def render_size(context, width=0, height=0):
    """Scene's final render size x the panel's percentage, or an explicit size (one side given: the
    other follows the scene's aspect ratio); a negative or oversized side is a ValueError sentence."""
    from ..qnet_addon.limits import override_size

    r = context.scene.render
    w = r.resolution_x * r.resolution_percentage // 100
    h = r.resolution_y * r.resolution_percentage // 100
    p = settings(context).resolution_percentage
    return override_size((max(1, w * p // 100), max(1, h * p // 100)), width, height)


def fit_kwargs(context):
    s = settings(context)
    kw = {"neurons": "auto" if s.neurons_auto else int(s.neurons),
          "bricks": "auto" if s.bricks_auto else (None if s.bricks == 1 else int(s.bricks)),
          "seconds": float(s.seconds), "device": preferences(context).device.lower()}
    if s.stop == 'TARGET' or s.neurons_auto or s.bricks_auto:
        kw["target_fraction"] = float(s.target_error) / 100.0
    return kw


def render_settings(context, methods, width=0, height=0):
    s = settings(context)
    return {"methods": list(methods), "interpolation": s.interpolation.lower(),
            "resolution": render_size(context, width, height),
            "workers": int(preferences(context).workers) or None,
            "schedule": s.schedule.lower(), "chunk": int(s.chunk), "slack": _f32(s.slack),
            "error_max": _f32(s.error_max), "density_multiplier": _f32(s.density_multiplier)}


def _f32(v):
    """A float property's value as the decimal the user typed (0.1, not 0.10000000149011612)."""
    return float(f"{float(v):.7g}")


def load_json(text):
    if not text:
        return {}
    try:
        return json.loads(text)
    except ValueError:
        return {}


def blend_dir():
    return os.path.dirname(bpy.path.abspath(bpy.data.filepath)) if bpy.data.filepath else os.getcwd()


# ------------------------------------------------------------------- writing
def write_image(name, array):
    """The float, Non-Color image datablock ``name`` holding ``array`` ((H, W) or (H, W, 3); row 0 = top),
    packed into the .blend (as full-float OpenEXR) so it survives a save and a reopen, with a fake user
    so it is kept while nothing shows it.

    An existing float image is updated in place (resized if need be, then packed again), so an Image
    Texture node or Image Editor showing it keeps showing it; anything else of that name (an 8-bit
    image, a movie) is replaced and its users moved to the new one.  Blender's pixel buffer starts at
    the bottom-left, so rows are flipped."""
    a = np.asarray(array, dtype=np.float32)
    h, w = a.shape[:2]
    rgba = np.ones((h, w, 4), dtype=np.float32)
    if a.ndim == 2:
        rgba[..., 0] = rgba[..., 1] = rgba[..., 2] = a
    else:
        rgba[..., :3] = a[..., :3]
    rgba = np.ascontiguousarray(rgba[::-1])
    img = bpy.data.images.get(name)
    if img is not None and not (img.is_float and img.source in {'GENERATED', 'FILE'} and img.type == 'IMAGE'):
        new = bpy.data.images.new(name + " (new)", w, h, alpha=False, float_buffer=True, is_data=True)
        img.user_remap(new)
        bpy.data.images.remove(img)
        new.name = name
        img = new
    if img is None:
        img = bpy.data.images.new(name, w, h, alpha=False, float_buffer=True, is_data=True)
    if img.colorspace_settings.name != 'Non-Color':
        # before the resize: a colour-space change reloads a packed image (at its packed size)
        try:
            img.colorspace_settings.name = 'Non-Color'
        except TypeError:
            img.colorspace_settings.is_data = True
    if tuple(img.size) != (w, h):
        img.scale(w, h)
    img.pixels.foreach_set(rgba.ravel())
    img.update()
    img.pack()                  # the pixels as they are now (the image is dirty): its EXR in the .blend
    img.use_fake_user = True
    return img


def result_image(name):
    """The result image ``name`` if it holds a render: packed, or backed by a file that exists.  An
    unpacked generated image (from a file saved before results were packed) reopens black: None."""
    img = bpy.data.images.get(name)
    if img is None:
        return None
    if img.packed_file is not None:
        return img
    if img.source == 'FILE' and img.filepath and os.path.isfile(bpy.path.abspath(img.filepath)):
        return img
    return None


def results_present(last):
    """Whether the images of the last render (its JSON figures ``last``) are all there, at its size."""
    if not last:
        return False
    keys = list(last.get("timings", {}))
    if last.get("metrics"):
        keys.append("error")
    size = tuple(last.get("size") or ())
    for key in keys:
        img = result_image(IMAGE_NAMES.get(key, ""))
        if img is None or tuple(img.size) != size:
            return False
    return bool(keys)


def read_image(name, rgb=False):
    """A result image's pixels as (H, W) (red channel) or (H, W, 3), row 0 = top; None when there is
    no such result (:func:`result_image`)."""
    img = result_image(name)
    if img is None:
        return None
    w, h = img.size
    buf = np.empty(w * h * 4, dtype=np.float32)
    img.pixels.foreach_get(buf)
    a = buf.reshape(h, w, 4)[::-1]
    return np.ascontiguousarray(a[..., :3] if rgb else a[..., 0])


def tag_redraw(context=None):
    wm = bpy.context.window_manager if context is None else context.window_manager
    if wm is None:
        return
    for window in wm.windows:
        screen = window.screen
        if screen is None:
            continue
        for area in screen.areas:
            if area.type in ('VIEW_3D', 'IMAGE_EDITOR'):
                area.tag_redraw()
