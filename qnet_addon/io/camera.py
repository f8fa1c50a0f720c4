"""Camera description and per-pixel ray generation, matching Blender's camera model.

This module is bpy-free (numpy only) so it runs in worker processes and on
machines without Blender.  A :class:`CameraSpec` is a plain description of a
Blender camera *object* plus the scene's render dimensions; ``io/blender_camera.py::
camera_spec_dict`` builds its dict form from Blender objects.

Blender semantics reproduced here (read from Blender's
``BKE_camera_params_compute_viewplane``, ``BKE_camera_sensor_size``,
``BKE_camera_sensor_fit`` and ``BKE_camera_view_frame_ex`` and checked
against real Blender in ``tests/test_camera.py``):

* The camera looks down its local -Z axis, +Y is up and +X is right in the
  image.  Object scale in ``matrix_world`` is ignored (each axis is
  normalised), as Cycles and ``world_to_camera_view`` do.
* Final image size is ``int(resolution * percentage / 100)`` per axis
  (integer floor; Blender refuses to render when that is 0).
* Pixel aspect: one pixel is ``pixel_aspect_y / pixel_aspect_x`` times as
  tall as it is wide.
* Sensor fit: ``AUTO`` fits the *sensor width* to whichever image dimension
  is larger once pixel aspect is applied (``width*aspect_x >=
  height*aspect_y`` -> horizontal, else vertical).  ``HORIZONTAL`` fits
  ``sensor_width`` to the image width, ``VERTICAL`` fits ``sensor_height``
  to the image height, whatever the image shape.
* ``shift_x`` / ``shift_y`` are both in units of the *fitted* image
  dimension: for AUTO that is the larger dimension, but for HORIZONTAL it is
  always the width and for VERTICAL always the height.
* An orthographic camera's fitted image dimension spans ``ortho_scale``
  world units.
* Clipping is by depth along the camera's -Z axis, not by distance along
  the ray.

Ray conventions: one ray per pixel centre; pixel ``[row, col] = [0, 0]`` is the
top-left pixel of the image as a user sees it (rows go down).  Perspective
rays start at the camera position with unit directions, and the clip planes
become ``t_near = clip_start / cos`` and ``t_far = clip_end / cos`` where
``cos`` is the cosine between the ray and the view axis.  Orthographic rays
start on the near clip plane (depth ``clip_start``, where Blender's ortho
camera starts) and run along the view axis, so ``t_near = 0`` and ``t_far =
clip_end - clip_start``.
"""

from __future__ import annotations

import copy
import json
import math
import numbers
import os
from dataclasses import dataclass, field, fields

import numpy as np

from ..errors import CameraError, QNetError
from .volume import atomic_write

__all__ = ["CameraError", "CameraSpec", "CAMERA_KIND", "CAMERA_VERSION"]

CAMERA_KIND = "qnet_camera"
CAMERA_VERSION = 1

_TYPES = ("PERSP", "ORTHO")
_FITS = ("AUTO", "HORIZONTAL", "VERTICAL")
_MARKER_KEYS = ("kind", "version")
#: A camera JSON is about 1 kB; anything past this is not one (and is not read whole).
_MAX_JSON_BYTES = 1 << 20




def _identity():
    return np.eye(4, dtype=np.float64)


@dataclass(eq=False)
class CameraSpec:
    """A Blender camera: object transform, camera data and render dimensions.

    Lengths ``lens``, ``sensor_width`` and ``sensor_height`` are in mm like in
    Blender; ``clip_start``, ``clip_end`` and ``ortho_scale`` are in world
    units.  Defaults are those of a new Blender 5.0 camera and scene.
    Constructing a spec validates it and raises :class:`CameraError`.
    """

    matrix_world: np.ndarray = field(default_factory=_identity)
    type: str = "PERSP"
    lens: float = 50.0
    sensor_width: float = 36.0
    sensor_height: float = 24.0
    sensor_fit: str = "AUTO"
    shift_x: float = 0.0
    shift_y: float = 0.0
    clip_start: float = 0.1
    clip_end: float = 1000.0
    ortho_scale: float = 6.0
    resolution_x: int = 1920
    resolution_y: int = 1080
    resolution_percentage: int = 100
    pixel_aspect_x: float = 1.0
    pixel_aspect_y: float = 1.0

    # ------------------------------------------------------------------ checks
    def __post_init__(self):
        self._validate()

    def _validate(self):
        try:
            m = np.array(self.matrix_world, dtype=np.float64)
        except (TypeError, ValueError):
            raise CameraError(
                "Camera matrix_world is not numeric; give a 4x4 list of numbers "
                "(camera-to-world, as Blender's Object.matrix_world).") from None
        if m.shape != (4, 4):
            raise CameraError(
                f"Camera matrix_world has shape {m.shape}; give a 4x4 camera-to-world matrix.")
        if not np.all(np.isfinite(m)):
            raise CameraError(
                "Camera matrix_world contains NaN or infinity; give a finite 4x4 matrix.")
        if not np.allclose(m[3], (0.0, 0.0, 0.0, 1.0), atol=1e-9, rtol=0.0):
            raise CameraError(
                f"Camera matrix_world bottom row is {m[3].tolist()}; it must be [0, 0, 0, 1] "
                "(an affine camera-to-world transform).")
        axes = np.linalg.norm(m[:3, :3], axis=0)
        if np.any(axes < 1e-12) or abs(np.linalg.det(m[:3, :3] / axes)) < 1e-9:
            raise CameraError(
                "Camera matrix_world is degenerate (an axis has zero scale); give an invertible "
                "rotation/translation matrix.")
        self.matrix_world = m

        if not isinstance(self.type, str) or self.type not in _TYPES:
            if self.type == "PANO":
                raise CameraError(
                    "Panoramic (PANO) cameras are not supported; set the camera type to "
                    "Perspective (PERSP) or Orthographic (ORTHO).")
            raise CameraError(
                f"Camera type {self.type!r} is not supported; use 'PERSP' or 'ORTHO'.")
        if not isinstance(self.sensor_fit, str) or self.sensor_fit not in _FITS:
            raise CameraError(
                f"Camera sensor_fit {self.sensor_fit!r} is unknown; use 'AUTO', "
                "'HORIZONTAL' or 'VERTICAL'.")

        for name in ("lens", "sensor_width", "sensor_height", "shift_x", "shift_y",
                     "clip_start", "clip_end", "ortho_scale",
                     "pixel_aspect_x", "pixel_aspect_y"):
            setattr(self, name, self._float(name))
        for name in ("resolution_x", "resolution_y", "resolution_percentage"):
            setattr(self, name, self._int(name))

        if self.type == "PERSP":
            self._require_positive(("lens",), " mm", "a focal length")
        self._require_positive(("sensor_width", "sensor_height"), " mm", "a sensor size")
        if self.type == "ORTHO":
            self._require_positive(("ortho_scale",), "", "an orthographic scale")
        if self.clip_start < 0.0:
            raise CameraError(
                f"Camera clip_start is {self.clip_start:g}; set a clip start of 0 or more.")
        if not self.clip_end > self.clip_start:
            raise CameraError(
                f"Camera clip_end ({self.clip_end:g}) is not beyond clip_start "
                f"({self.clip_start:g}); set clip_end greater than clip_start.")
        self._require_positive(("pixel_aspect_x", "pixel_aspect_y"), "", "a pixel aspect")
        if self.resolution_x < 1 or self.resolution_y < 1:
            raise CameraError(
                f"Camera resolution is {self.resolution_x}x{self.resolution_y}; set a "
                "resolution of at least 1x1 pixels.")
        if self.resolution_percentage < 1:
            raise CameraError(
                f"Camera resolution_percentage is {self.resolution_percentage}; set a "
                "percentage of at least 1.")
        w, h = self.image_size()
        if w < 1 or h < 1:
            raise CameraError(
                f"Camera resolution {self.resolution_x}x{self.resolution_y} at "
                f"{self.resolution_percentage}% gives a {w}x{h} pixel image; raise the "
                "resolution or the percentage so the image is at least 1x1 pixels.")

    def _require_positive(self, names, unit, what):
        for name in names:
            v = getattr(self, name)
            if not v > 0.0:
                raise CameraError(f"Camera {name} is {v:g}{unit}; set {what} greater than 0{unit}.")

    def _float(self, name):
        v = getattr(self, name)
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise CameraError(f"Camera {name} is {v!r}; give a number.")
        v = float(v)
        if not math.isfinite(v):
            raise CameraError(f"Camera {name} is {v}; give a finite number.")
        return v

    def _int(self, name):
        v = getattr(self, name)
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or \
                not math.isfinite(float(v)) or float(v) != int(v):
            raise CameraError(f"Camera {name} is {v!r}; give a whole number.")
        return int(v)

    # ------------------------------------------------------------- (de)serialise
    def to_dict(self) -> dict:
        """Plain-JSON dict (with a ``kind``/``version`` marker)."""
        d = {"kind": CAMERA_KIND, "version": CAMERA_VERSION}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "matrix_world":
                v = [[float(x) for x in row] for row in np.asarray(v)]
            d[f.name] = v
        return d

    @classmethod
    def from_dict(cls, d) -> "CameraSpec":
        """Build and validate a spec from a dict such as :meth:`to_dict` gives.

        Missing keys take Blender's defaults; unknown keys are an error.  As an
        alternative to ``lens`` the dict may give ``fov``: Blender's camera
        ``angle`` in RADIANS, i.e. the field of view across the sensor
        dimension Blender uses for the angle (``sensor_height`` when
        ``sensor_fit`` is VERTICAL, otherwise ``sensor_width``).  It is
        converted with ``lens = sensor / (2 tan(fov / 2))``.
        """
        if not isinstance(d, dict):
            raise CameraError(
                f"Camera description is a {type(d).__name__}, not a dict; give a JSON object.")
        d = dict(d)
        kind = d.pop("kind", CAMERA_KIND)
        if kind != CAMERA_KIND:
            raise CameraError(
                f"Camera description has kind {kind!r}; expected {CAMERA_KIND!r} (is this the "
                "right file?).")
        version = d.pop("version", CAMERA_VERSION)
        if version != CAMERA_VERSION:
            raise CameraError(
                f"Camera description version {version!r} is not supported; this build reads "
                f"version {CAMERA_VERSION}.")
        fov = d.pop("fov", None)
        # Where the camera came from (``export-camera`` writes {"blend": path, "camera": name}): read by the
        # CLI to warn about a .vdb drawn through a .blend's camera, and no part of the spec.
        d.pop("source", None)
        known = {f.name for f in fields(cls)}
        unknown = sorted(k for k in d if k not in known)
        if unknown:
            raise CameraError(
                f"Camera description has unknown key(s) {', '.join(map(repr, unknown))}; "
                f"check the spelling (known keys: {', '.join(sorted(known | {'fov'}))}).")
        if fov is not None:
            if "lens" in d:
                raise CameraError(
                    "Camera description gives both 'lens' and 'fov'; give only one of them.")
            if isinstance(fov, bool) or not isinstance(fov, numbers.Real) or \
                    not (0.0 < float(fov) < math.pi):
                raise CameraError(
                    f"Camera fov is {fov!r}; give an angle in radians between 0 and pi.")
            fit = d.get("sensor_fit", "AUTO")
            sensor = d.get("sensor_height", 24.0) if fit == "VERTICAL" else \
                d.get("sensor_width", 36.0)
            try:
                sensor = float(sensor)
            except (TypeError, ValueError):
                sensor = float("nan")  # reported by validation below
            if math.isfinite(sensor) and sensor > 0:
                d["lens"] = sensor / (2.0 * math.tan(float(fov) / 2.0))
        if "matrix_world" not in d:
            raise CameraError(
                "Camera description has no 'matrix_world'; give the 4x4 camera-to-world "
                "matrix.")
        return cls(**d)

    def to_json(self, path) -> None:
        """Write the spec as JSON (atomic: temp file + rename, like every writer of the core)."""
        text = json.dumps(self.to_dict(), indent=1) + "\n"
        atomic_write(path, lambda f: f.write(text.encode("utf-8")))

    @classmethod
    def from_json(cls, path) -> "CameraSpec":
        """Read a spec written by :meth:`to_json` (or ``export-camera``); one sentence naming the
        file for a missing, unreadable, binary or malformed one."""
        if not isinstance(path, (str, os.PathLike)):
            raise CameraError(f"The camera file is {path!r:.60} (a {type(path).__name__}); give the path of a "
                              "camera JSON file.")
        name = os.fspath(path)
        hint = "export one with `python -m qnet_addon export-camera FILE.blend -o camera.json`"
        if not os.path.exists(name):
            raise CameraError(f"The camera file {name!r} does not exist; check the path, or {hint}.")
        if os.path.isdir(name):
            raise CameraError(f"The camera file {name!r} is a directory; give the camera JSON file in it.")
        try:
            with open(name, "rb") as fh:
                raw = fh.read(_MAX_JSON_BYTES + 1)
        except OSError as exc:
            raise CameraError(f"The camera file {name!r} cannot be read ({exc.strerror}); check its "
                              "permissions.") from None
        if len(raw) > _MAX_JSON_BYTES:
            raise CameraError(f"The camera file {name!r} is larger than {_MAX_JSON_BYTES // 1024} kB, so it is "
                              f"not a camera JSON file; {hint}.")
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise CameraError(f"The camera file {name!r} is not a text file (not UTF-8); {hint}.") from None
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CameraError(
                f"Camera file {name} is not valid JSON ({exc.msg} at line {exc.lineno}); "
                "re-export the camera.") from None
        except RecursionError:
            raise CameraError(f"Camera file {name} is nested too deeply to be a camera; re-export the camera.") \
                from None
        return cls.from_dict(d)

    def __eq__(self, other):
        if not isinstance(other, CameraSpec):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    # ---------------------------------------------------------------- geometry
    def image_size(self) -> tuple:
        """Final rendered (width, height) in pixels, as Blender computes it."""
        pct = self.resolution_percentage
        return (self.resolution_x * pct) // 100, (self.resolution_y * pct) // 100

    def with_resolution(self, width: int, height: int) -> "CameraSpec":
        """A copy whose final image is ``width`` x ``height`` pixels (percentage 100)."""
        c = copy.deepcopy(self)
        c.resolution_x, c.resolution_y, c.resolution_percentage = width, height, 100
        c._validate()
        return c

    def _rotation_position(self):
        m = np.asarray(self.matrix_world, dtype=np.float64)
        rot = m[:3, :3] / np.linalg.norm(m[:3, :3], axis=0)
        return rot, m[:3, 3].copy()

    def view_plane(self, width=None, height=None):
        """Image rectangle (xmin, xmax, ymin, ymax) in camera space.

        For PERSP it is on the plane at depth 1 (z = -1); for ORTHO it is in
        world units.  Follows ``BKE_camera_params_compute_viewplane``.
        """
        w, h = self._size(width, height)
        aspx, aspy = self.pixel_aspect_x, self.pixel_aspect_y
        ycor = aspy / aspx
        if self.sensor_fit == "AUTO":
            horizontal = aspx * w >= aspy * h
        else:
            horizontal = self.sensor_fit == "HORIZONTAL"
        if self.type == "ORTHO":
            fitted = self.ortho_scale
        else:
            sensor = self.sensor_height if self.sensor_fit == "VERTICAL" else self.sensor_width
            fitted = sensor / self.lens
        viewfac = w if horizontal else ycor * h
        pix = fitted / viewfac
        dx = self.shift_x * viewfac
        dy = self.shift_y * viewfac
        return ((-0.5 * w + dx) * pix, (0.5 * w + dx) * pix,
                (-0.5 * ycor * h + dy) * pix, (0.5 * ycor * h + dy) * pix)

    def _size(self, width, height):
        if width is None and height is None:
            return self.image_size()
        W, H = self.image_size()
        if width is None:
            width = max(1, int(round(W * height / H)))
        if height is None:
            height = max(1, int(round(H * width / W)))
        for name, v in (("width", width), ("height", height)):
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise CameraError(f"Ray image {name} is {v!r}; give a whole number of at least 1.")
        return int(width), int(height)

    def rays(self, width=None, height=None):
        """One ray through each pixel centre.

        ``width``/``height`` override the final image size (same as
        ``with_resolution(width, height).rays()``); if only one is given the
        other follows the image's aspect ratio.

        Returns ``(origins, directions, t_near, t_far)`` with shapes (H, W, 3),
        (H, W, 3), (H, W), (H, W), float64; directions are unit vectors and
        element ``[row, col]`` is the pixel ``row`` from the top, ``col`` from
        the left.  The visible segment of each ray is ``t_near <= t <= t_far``.
        """
        w, h = self._size(width, height)
        o, d, t_near, t_far = self.rays_for_pixels(0, w * h, width, height)
        return o.reshape(h, w, 3), d.reshape(h, w, 3), t_near.reshape(h, w), t_far.reshape(h, w)

    def rays_for_pixels(self, start, stop, width=None, height=None):
        """The rays of the flat pixel indices ``start <= i < stop`` (row-major, row 0 at the top).

        Pixel ``i`` is ``[row, col] = divmod(i, W)`` of :meth:`rays` with the same
        ``width``/``height``: :meth:`rays` is this over the whole image, so the
        result equals the matching slice of ``rays()`` (reshaped to ``(H*W, ...)``)
        bit for bit.  Render workers use it to make the rays of their own pixels
        only.

        Returns ``(origins, directions, t_near, t_far)`` of shapes (n, 3), (n, 3),
        (n,), (n,), float64, with ``n = stop - start``.
        """
        w, h = self._size(width, height)
        total = w * h
        for name, v in (("start", start), ("stop", stop)):
            if isinstance(v, bool) or not isinstance(v, numbers.Integral):
                raise CameraError(f"Pixel range {name} is {v!r}; give a whole number.")
        start, stop = int(start), int(stop)
        if not 0 <= start <= stop <= total:
            raise CameraError(
                f"Pixel range [{start}, {stop}) is not inside the {w}x{h} image's {total} "
                f"pixels; give 0 <= start <= stop <= {total}.")
        spec = self if (w, h) == self.image_size() else self.with_resolution(w, h)
        xmin, xmax, ymin, ymax = spec.view_plane()
        # Per-axis coordinates, computed for the whole axis and then picked, so a
        # pixel's values never depend on the range asked for.
        u = (np.arange(w, dtype=np.float64) + 0.5) / w
        v = (np.arange(h, dtype=np.float64) + 0.5) / h
        x = xmin + u * (xmax - xmin)
        y = ymax - v * (ymax - ymin)
        rows, cols = np.divmod(np.arange(start, stop, dtype=np.int64), w)
        xs = x[cols]
        ys = y[rows]
        rot, pos = spec._rotation_position()
        z = -1.0 if spec.type == "PERSP" else -spec.clip_start
        n = stop - start
        world = np.empty((n, 3), dtype=np.float64)
        for k in range(3):
            world[:, k] = (xs * rot[k, 0] + ys * rot[k, 1]) + z * rot[k, 2]
        if spec.type == "PERSP":
            norm = np.sqrt(np.einsum("nk,nk->n", world, world))
            directions = world
            directions /= norm[:, None]
            origins = np.empty_like(directions)
            origins[...] = pos
            t_near = spec.clip_start * norm
            t_far = spec.clip_end * norm
        else:
            origins = world
            origins += pos
            axis = -rot[:, 2] / np.linalg.norm(rot[:, 2])
            directions = np.empty_like(origins)
            directions[...] = axis
            t_near = np.zeros(n)
            t_far = np.full(n, spec.clip_end - spec.clip_start)
        return origins, directions, t_near, t_far

    def frame_corners(self, depth=1.0):
        """World-space corners of the image frame at camera depth ``depth``.

        Order matches ``bpy.types.Camera.view_frame``: top-right, bottom-right,
        bottom-left, top-left.  For ORTHO the frame is at depth ``depth`` too.
        """
        xmin, xmax, ymin, ymax = self.view_plane()
        s = depth if self.type == "PERSP" else 1.0
        local = np.array([[xmax * s, ymax * s, -depth], [xmax * s, ymin * s, -depth],
                          [xmin * s, ymin * s, -depth], [xmin * s, ymax * s, -depth]])
        rot, pos = self._rotation_position()
        return local @ rot.T + pos
