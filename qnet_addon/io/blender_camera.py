"""Translate Blender scene state into plain dicts for the bpy-free core.

It reads attributes of Blender objects and never imports bpy, so the operators
(inside Blender) and the ``.blend`` reader's child process (``blend_child.py``)
share it.  The dicts it returns are validated by the core
(``qnet_addon.io.camera.CameraSpec.from_dict``).
"""


# --------------------------------------------------------------------- camera
def camera_spec_dict(cam_obj, scene) -> dict:
    """Dict for ``CameraSpec.from_dict`` from a Blender camera object and scene.

    Takes the object's current ``matrix_world`` (camera-to-world, evaluated
    for the current frame), the camera data (type, lens, sensor, shift,
    clipping, ortho scale) and the scene's render dimensions (resolution,
    percentage, pixel aspect).  Unsupported camera types such as PANO are
    passed through and rejected, with a clear message, by the core.
    """
    if cam_obj is None:
        raise ValueError(
            "No camera was given; set the scene's active camera (Scene properties > Camera) "
            "or select a camera object.")
    obj_type = getattr(cam_obj, "type", None)
    if obj_type != 'CAMERA':
        name = getattr(cam_obj, "name", repr(cam_obj))
        raise ValueError(
            f"Object '{name}' is a {obj_type or type(cam_obj).__name__}, not a camera; "
            "choose a camera object.")
    if scene is None:
        raise ValueError("No scene was given; pass the scene whose render settings to use.")
    cam = cam_obj.data
    render = scene.render
    return {
        "kind": "qnet_camera",
        "version": 1,
        "matrix_world": [[float(v) for v in row] for row in cam_obj.matrix_world],
        "type": str(cam.type),
        "lens": float(cam.lens),
        "sensor_width": float(cam.sensor_width),
        "sensor_height": float(cam.sensor_height),
        "sensor_fit": str(cam.sensor_fit),
        "shift_x": float(cam.shift_x),
        "shift_y": float(cam.shift_y),
        "clip_start": float(cam.clip_start),
        "clip_end": float(cam.clip_end),
        "ortho_scale": float(cam.ortho_scale),
        "resolution_x": int(render.resolution_x),
        "resolution_y": int(render.resolution_y),
        "resolution_percentage": int(render.resolution_percentage),
        "pixel_aspect_x": float(render.pixel_aspect_x),
        "pixel_aspect_y": float(render.pixel_aspect_y),
    }
