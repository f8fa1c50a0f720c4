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
    frame, after a frame-range fit) plus a JSON summary, and what was last read
    from its cache.
"""

import importlib.util
import json
import os

import bpy
import numpy as np
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty,
                       PointerProperty, StringProperty)
from bpy.types import PropertyGroup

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


class QNET_PG_model(PropertyGroup):
    """A Q-Net model stored with its smoke domain object."""

    data: StringProperty(name="Model Data", description="Base64 of the model's .npz bytes",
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
    neurons: IntProperty(name="Neurons", default=64, min=1, max=4096,
                         description="Hidden neurons of each net")
    neurons_auto: BoolProperty(name="Auto Neurons", default=True,
                               description="Per brick: more units where the error misses the target, fewer where the smoke is smooth")
    bricks: IntProperty(name="Bricks", default=1, min=1, max=16,
                        description="Bricks per axis (1: one net over the whole smoke)")
    bricks_auto: BoolProperty(name="Auto Bricks", default=True,
                              description="Bricks of about 10 voxels; empty ones get no net, each brick its own unit count")
    stop: EnumProperty(
        name="Stop", default='TARGET',
        items=[('TIME', "Time Budget", "Train for the time budget"),
               ('TARGET', "Target Error", "Stop as soon as the density error meets the target (time budget caps it)")])
    seconds: FloatProperty(name="Time Budget", default=30.0, min=0.5, max=36000.0, unit='TIME_ABSOLUTE',
                           description="Wall-clock seconds for the whole fit of a frame (of each frame of a range)")
    fit_range: EnumProperty(name="Frames", default='CURRENT', items=FIT_RANGE_ITEMS)
    fit_frame_start: IntProperty(name="First", default=1, min=0, description="First frame of the fit's custom range")
    fit_frame_end: IntProperty(name="Last", default=250, min=0, description="Last frame of the fit's custom range")
    target_error: FloatProperty(name="Target Error", default=3.0, min=0.001, max=100.0, subtype='PERCENTAGE',
                                description="Target density RMSE, in percent of the maximum density")
    device: EnumProperty(
        name="Device", default='CPU',
        items=[('CPU', "CPU", "Train on the CPU"), ('CUDA', "CUDA", "Train on an NVIDIA GPU (CUDA build of PyTorch)")])
    # ---------------------------------------------------------------- render
    method: EnumProperty(name="Method", default='BOTH', items=METHOD_ITEMS)
    interpolation: EnumProperty(name="Interpolation", default=integrators.DEFAULT_FIELD.upper(),
                                items=INTERPOLATION_ITEMS)
    resolution_percentage: IntProperty(
        name="Resolution", default=25, min=1, max=400, subtype='PERCENTAGE',
        description="Percentage of the scene's render size")
    output: EnumProperty(
        name="Values", default='TAU',
        items=[('TAU', "Optical Depth", "Images hold tau"),
               ('TRANSMITTANCE', "Transmittance", "Images hold exp(-tau)")])
    workers: IntProperty(name="Workers", default=0, min=0, max=256,
                         description="Render worker processes (0: one per core)")
    schedule: EnumProperty(
        name="Schedule", default='DYNAMIC',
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
        name="Axis", default='Z',
        items=[('X', "X", "Orbit about the X axis"), ('Y', "Y", "Orbit about the Y axis"),
               ('Z', "Z", "Orbit about the Z axis"), ('ZSIN', "Z Wobble", "Orbit about Z with a sinusoidal elevation")])
    turntable_distance: FloatProperty(name="Distance", default=0.0, min=0.0, unit='LENGTH',
                                      description="Camera distance from the smoke's centre (0: far enough to see all of it from every angle)")
    turntable_step: FloatProperty(name="Step", default=2.5, min=0.01, max=360.0,
                                  description="Degrees between views")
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


def _legend_colours():
    from ..qnet_addon.metrics import colormap
    return [tuple(float(c) for c in colormap(np.array([x]), 0.0, 1.0, LEGEND_MAP)[0]) for x in LEGEND_STOPS]


def _legend_group():
    ann = {}
    for i, c in enumerate(_legend_colours()):
        ann[f"c{i}"] = FloatVectorProperty(name=f"Legend {i}", subtype='COLOR_GAMMA', size=3, min=0.0, max=1.0,
                                           default=c, options={'SKIP_SAVE'},
                                           description="Colour of the error overlay at this relative error")
    return type("QNET_PG_legend", (PropertyGroup,), {"__annotations__": ann,
                                                      "__doc__": "Swatches of the error overlay's colour map."})


QNET_PG_legend = _legend_group()

CLASSES = (QNET_PG_model, QNET_PG_settings, QNET_PG_legend)


def register_properties():
    bpy.types.Scene.qnet = PointerProperty(type=QNET_PG_settings)
    bpy.types.Object.qnet = PointerProperty(type=QNET_PG_model)
    bpy.types.WindowManager.qnet_legend = PointerProperty(type=QNET_PG_legend)


def unregister_properties():
    for owner, name in ((bpy.types.WindowManager, "qnet_legend"), (bpy.types.Object, "qnet"),
                        (bpy.types.Scene, "qnet")):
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
    if not obj.qnet.data:
        return f"'{obj.name}' has no Q-Net model; fit or import one"
    return None


_TORCH = {}


def torch_available(refresh=False):
    if refresh or "ok" not in _TORCH:
        importlib.invalidate_caches()
        _TORCH["ok"] = importlib.util.find_spec("torch") is not None
    return _TORCH["ok"]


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


def fit_kwargs(s):
    kw = {"neurons": "auto" if s.neurons_auto else int(s.neurons),
          "bricks": "auto" if s.bricks_auto else (None if s.bricks == 1 else int(s.bricks)),
          "seconds": float(s.seconds), "device": s.device.lower()}
    if s.stop == 'TARGET' or s.neurons_auto or s.bricks_auto:
        kw["target_fraction"] = float(s.target_error) / 100.0
    return kw


def render_settings(context, methods, width=0, height=0):
    s = settings(context)
    return {"methods": list(methods), "interpolation": s.interpolation.lower(),
            "resolution": render_size(context, width, height), "workers": int(s.workers) or None,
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
    """A float, Non-Color image datablock holding ``array`` ((H, W) or (H, W, 3); row 0 = top).

    Blender's pixel buffer starts at the bottom-left, so rows are flipped."""
    a = np.asarray(array, dtype=np.float32)
    h, w = a.shape[:2]
    rgba = np.ones((h, w, 4), dtype=np.float32)
    if a.ndim == 2:
        rgba[..., 0] = rgba[..., 1] = rgba[..., 2] = a
    else:
        rgba[..., :3] = a[..., :3]
    rgba = np.ascontiguousarray(rgba[::-1])
    img = bpy.data.images.get(name)
    if img is not None and (not img.is_float or img.source != 'GENERATED'):
        bpy.data.images.remove(img)
        img = None
    if img is None:
        img = bpy.data.images.new(name, w, h, alpha=False, float_buffer=True, is_data=True)
    elif tuple(img.size) != (w, h):
        img.scale(w, h)
    try:
        img.colorspace_settings.name = 'Non-Color'
    except TypeError:
        img.colorspace_settings.is_data = True
    img.pixels.foreach_set(rgba.ravel())
    img.update()
    return img


def read_image(name, rgb=False):
    """An image datablock's pixels as (H, W) (red channel) or (H, W, 3), row 0 = top."""
    img = bpy.data.images.get(name)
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
