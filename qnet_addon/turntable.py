"""Turntable experiments (dissertation §4.3): orbit the camera round the volume and measure the proxy.

bpy-free.  :func:`orbit_cameras` makes the views, :func:`run_turntable` renders
each with a caller-supplied ``render_view`` (so the Blender operator can use the
process pool and the proxy, and tests the single-process DDA), scores the
Q-Net image against the DDA one with :func:`qnet_addon.metrics.summary`, and
writes a CSV, per-view images and two PNG plots.

Orbits
------
The camera stays ``distance`` from ``centre`` and always looks at it.  At
angle ``theta`` (degrees) its offset from the centre is
``distance * (cos(theta) * a + sin(theta) * b)`` where ``(a, b)`` are the
axes of the orbit plane in :data:`ORBIT_PLANES`: theta = 0 puts the camera on
the positive ``a`` axis and the angle grows anti-clockwise in the (a, b) plane,
i.e. from ``+a`` towards ``+b``:

======  ==============  ==============================  ================
axis    plane (a, b)    theta = 0 camera offset         image up
======  ==============  ==============================  ================
``X``   ZY: (+Z, +Y)    +Z (above, looking down)        +X
``Y``   ZX: (+Z, +X)    +Z (above, looking down)        +Y
``Z``   YX: (+Y, +X)    +Y (behind, looking along -Y)   +Z
``ZSIN``  YX, elevated  +Y                              +Z (levelled)
======  ==============  ==============================  ================

The image's up vector is the rotation axis itself: it is perpendicular to the
view direction at every angle, so a view never degenerates or flips and the
orbit looks like the volume spinning on a turntable about the image's
vertical.  ``ZSIN`` orbits Z like ``Z`` with the elevation
``45 deg * sin(theta)`` (one period per 360 deg, between -45 and +45 deg);
its up vector is world +Z levelled to the view (never parallel to it, since
the elevation stays within +-45 deg), so the horizon stays horizontal.

Angles are ``start + k * step`` on ``[start, stop]``; an angle equal to an
earlier one modulo 360 is dropped, so a full turn 0..360 at 2.5 deg gives 144
views with 0 and without 360.
"""
from __future__ import annotations

import csv
import io
import math
import numbers
import os
import time
from dataclasses import dataclass, field

import numpy as np

from .io.camera import CameraSpec
from .errors import QNetError, cancel_test
from .metrics import SLACKS, relative_error_map, summary as metrics_summary

__all__ = ["AXES", "ORBIT_PLANES", "orbit_angles", "orbit_position", "orbit_cameras", "look_at",
           "run_turntable", "TurntableRun", "TurntableResult", "fit_distance", "CSV_COLUMNS", "read_csv", "view_stem", "ZSIN_AMPLITUDE_DEG"]

AXES = ("X", "Y", "Z", "ZSIN")
_E = {"X": np.array([1.0, 0.0, 0.0]), "Y": np.array([0.0, 1.0, 0.0]), "Z": np.array([0.0, 0.0, 1.0])}
#: axis -> (a, b, up): theta = 0 on +a, anti-clockwise towards +b; image up.
ORBIT_PLANES = {
    "X": ("Z", "Y", "X"),
    "Y": ("Z", "X", "Y"),
    "Z": ("Y", "X", "Z"),
    "ZSIN": ("Y", "X", "Z"),
}
ZSIN_AMPLITUDE_DEG = 45.0
_MAX_VIEWS = 100000


# --------------------------------------------------------------------------
# geometry
# --------------------------------------------------------------------------

def look_at(position, target, up):
    """Camera-to-world 4x4 for a Blender camera at ``position`` looking at ``target``.

    Blender's camera looks down its local -Z with +Y up, so local Z points from
    the target to the camera, X = up x Z (normalised) and Y = Z x X.  ``up``
    must not be parallel to the view direction.
    """
    p = np.asarray(position, dtype=np.float64)
    back = p - np.asarray(target, dtype=np.float64)
    n = np.linalg.norm(back)
    if not n > 0:
        raise QNetError("The camera sits on the point it should look at; use a distance greater than 0.")
    back /= n
    right = np.cross(np.asarray(up, dtype=np.float64), back)
    rn = np.linalg.norm(right)
    if rn < 1e-9:
        raise QNetError("The up vector is parallel to the view direction; pick another up vector.")
    right /= rn
    true_up = np.cross(back, right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, true_up, back, p
    return m


def _finite_number(name, v, positive=False):
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(float(v)):
        raise QNetError(f"The turntable {name} is {v!r}; give a finite number.")
    v = float(v)
    if positive and not v > 0:
        raise QNetError(f"The turntable {name} is {v:g}; give a number greater than 0.")
    return v


def _axis(axis):
    a = str(axis).strip().upper() if isinstance(axis, str) else axis
    if a not in AXES:
        raise QNetError(f"Turntable axis {axis!r} is unknown; use one of {', '.join(AXES)}.")
    return a


def _centre(centre):
    try:
        c = np.asarray(centre, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        c = np.zeros(0)
    if c.size != 3 or not np.all(np.isfinite(c)):
        raise QNetError(f"The turntable centre {centre!r} is not a finite (x, y, z) point.")
    return c


def orbit_angles(step_deg=2.5, start_deg=0.0, stop_deg=360.0):
    """The view angles (degrees) of an orbit: see the module docstring."""
    step = _finite_number("step_deg", step_deg, positive=True)
    start = _finite_number("start_deg", start_deg)
    stop = _finite_number("stop_deg", stop_deg)
    if stop < start:
        raise QNetError(f"The turntable stops ({stop:g} deg) before it starts ({start:g} deg); "
                        "give stop_deg >= start_deg.")
    n = int(math.floor((stop - start) / step + 1e-9)) + 1
    if n > _MAX_VIEWS:
        raise QNetError(f"A {step:g} deg step from {start:g} to {stop:g} deg gives {n} views; use a larger step.")
    out, seen = [], set()
    for k in range(n):
        a = round(start + k * step, 9)
        key = round(a % 360.0, 6) % 360.0
        if key in seen:
            continue
        seen.add(key)
        out.append(a)
    return out


def orbit_position(centre, distance, axis, angle_deg):
    """(camera position (3,), up vector (3,)) at ``angle_deg`` on the orbit."""
    axis = _axis(axis)
    c = _centre(centre)
    a, b, up = (_E[k] for k in ORBIT_PLANES[axis])
    th = math.radians(angle_deg)
    d = math.cos(th) * a + math.sin(th) * b
    if axis == "ZSIN":
        el = math.radians(ZSIN_AMPLITUDE_DEG * math.sin(th))
        d = math.cos(el) * d + math.sin(el) * up
    return c + distance * d, up.copy()


def orbit_cameras(base: CameraSpec, centre, distance, axis, step_deg=2.5, start_deg=0.0, stop_deg=360.0):
    """``[(angle_deg, CameraSpec), ...]``: ``base``'s intrinsics at each orbit position.

    Each camera is at ``distance`` from ``centre``, looking at it (the centre
    projects to the image centre when ``base`` has no lens shift), with the
    up vector of :data:`ORBIT_PLANES`.
    """
    if not isinstance(base, CameraSpec):
        raise QNetError(f"The turntable needs a CameraSpec as its base camera, got {type(base).__name__}.")
    axis = _axis(axis)
    c = _centre(centre)
    dist = _finite_number("distance", distance, positive=True)
    out = []
    for ang in orbit_angles(step_deg, start_deg, stop_deg):
        pos, up = orbit_position(c, dist, axis, ang)
        d = base.to_dict()
        d["matrix_world"] = look_at(pos, c, up)
        out.append((ang, CameraSpec.from_dict(d)))
    return out


# --------------------------------------------------------------------------
# the experiment
# --------------------------------------------------------------------------

def _k(s):
    return f"{s:g}"


#: CSV columns, in order.  Times in seconds, angles in degrees, camera_* in world units.
CSV_COLUMNS = (
    ["view", "angle_deg", "elevation_deg", "camera_x", "camera_y", "camera_z", "qnet_s", "dda_s", "speedup"]
    + [c for s in SLACKS for c in (f"mre_{_k(s)}", f"mre_std_{_k(s)}")]
    + ["T_err_mean", "T_err_p99", "T_err_max", "tau_rmse", "tau_max_abs_error", "tau_ref_max", "tau_max",
       "n_pixels"]
)


@dataclass
class TurntableResult:
    """What :func:`run_turntable` did.

    ``records``: one dict per finished view with the :data:`CSV_COLUMNS` keys.
    ``csv_path``: the CSV.  ``plot_paths``: ``{"error_vs_angle": path,
    "time_vs_angle": path}`` (empty when no view finished).
    ``image_paths``: one dict per finished view ``{"angle_deg", "dda",
    "qnet", "error"}`` (EXR, EXR, PNG paths; empty list when images were not
    written).  ``cancelled``: the run stopped early on ``cancel``.
    ``total_views``: views the orbit has.  ``error_vmax``: the error
    heat maps' colour-scale top.  ``elapsed_s``: wall time of the run.
    """

    axis: str
    distance: float
    centre: tuple
    step_deg: float
    out_dir: str
    total_views: int
    records: list = field(default_factory=list)
    csv_path: str = ""
    plot_paths: dict = field(default_factory=dict)
    image_paths: list = field(default_factory=list)
    cancelled: bool = False
    elapsed_s: float = 0.0
    error_vmax: float = None

    def mean(self):
        """Mean of every numeric column over the finished views (``{}`` when none)."""
        if not self.records:
            return {}
        skip = ("view", "angle_deg", "elevation_deg", "camera_x", "camera_y", "camera_z")
        return {k: float(np.mean([r[k] for r in self.records])) for k in CSV_COLUMNS if k not in skip}


def view_stem(angle_deg, decimals=1):
    """File-name stem of a view: ``view_012.5deg`` (``decimals`` places, zero padded to 3 digits)."""
    a = float(angle_deg)
    body = f"{abs(a):0{4 + decimals if decimals else 3}.{decimals}f}"
    return f"view_{'-' if a < 0 else ''}{body}deg"


def _decimals(angles):
    for d in range(1, 7):
        if all(abs(round(a, d) - a) < 1e-9 for a in angles):
            return d
    return 6


def _check_view(out, shape_hint, angle):
    where = f"The render_view function at {angle:g} deg"
    if not isinstance(out, dict):
        raise QNetError(f"{where} returned a {type(out).__name__}; it must return a dict with "
                        "'dda', 'qnet', 'dda_s' and 'qnet_s'.")
    for k in ("dda", "qnet", "dda_s", "qnet_s"):
        if k not in out:
            raise QNetError(f"{where} returned no {k!r}; it must return 'dda', 'qnet', 'dda_s' and 'qnet_s'.")
    dda = np.asarray(out["dda"], dtype=np.float64)
    qnet = np.asarray(out["qnet"], dtype=np.float64)
    if dda.ndim != 2 or dda.shape != qnet.shape or dda.size == 0:
        raise QNetError(f"{where} returned images of shapes {dda.shape} and {qnet.shape}; "
                        "both must be the same (H, W).")
    if shape_hint is not None and dda.shape != shape_hint:
        raise QNetError(f"{where} returned a {dda.shape} image but the camera renders {shape_hint}; "
                        "render at the camera's resolution.")
    times = []
    for k in ("qnet_s", "dda_s"):
        v = out[k]
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(float(v)) or v < 0:
            raise QNetError(f"{where} returned {k} = {v!r}; give the time in seconds as a number >= 0.")
        times.append(float(v))
    return dda, qnet, times[0], times[1]


def _csv_text(records):
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in records:
        w.writerow([r[c] if isinstance(r[c], (int, str)) else repr(float(r[c])) for c in CSV_COLUMNS])
    return buf.getvalue()


def _write_csv(path, records):
    from .io.volume import atomic_write
    data = _csv_text(records).encode("utf-8")
    atomic_write(path, lambda f: f.write(data))


def _axis_title(axis):
    return {"X": "X orbit", "Y": "Y orbit", "Z": "Z orbit", "ZSIN": "Z orbit, elevation 45\u00b0 sin"}[axis]


def _write_plots(out_dir, axis, records, size=(800, 480)):
    from .plot import line_chart
    ang = np.array([r["angle_deg"] for r in records])
    ser = [dict(label=f"slack {_k(s)}", x=ang, y=[r[f"mre_{_k(s)}"] for r in records],
                yerr=[r[f"mre_std_{_k(s)}"] for r in records]) for s in SLACKS]
    paths = {"error_vs_angle": os.path.join(out_dir, f"error_vs_angle_{axis}.png"),
             "time_vs_angle": os.path.join(out_dir, f"time_vs_angle_{axis}.png")}
    # errors are >= 0: the axis starts at 0 and bars of mean - std < 0 stop there
    top = max(r[f"mre_{_k(s)}"] + r[f"mre_std_{_k(s)}"] for r in records for s in SLACKS)
    line_chart(ser, f"Q-Net relative error, {_axis_title(axis)}", "camera angle (\u00b0)",
               "mean relative error \u00b1 std", path=paths["error_vs_angle"], size=size,
               ylim=(0.0, top * 1.05) if top > 0 else None)
    tq = np.array([r["qnet_s"] for r in records])
    td = np.array([r["dda_s"] for r in records])
    pos = np.concatenate([tq, td])
    pos = pos[pos > 0]
    ylog = pos.size > 0 and pos.max() / pos.min() > 30.0
    line_chart([dict(label="Q-Net", x=ang, y=tq), dict(label="DDA (exact)", x=ang, y=td)],
               f"Render time, {_axis_title(axis)}", "camera angle (\u00b0)", "time (s)",
               path=paths["time_vs_angle"], size=size, ylog=ylog)
    return paths


def _auto_vmax(dda, qnet, slack):
    """A round colour-scale top from the first view: its 99th percentile error, rounded up to 1/2/5 x 10^k."""
    p = float(np.percentile(relative_error_map(qnet, dda, slack), 99))
    p = max(p, 1e-3)
    mag = 10.0 ** math.floor(math.log10(p))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * mag >= p * (1 - 1e-12):
            return m * mag
    return 10.0 * mag


def _error_image(dda, qnet, slack, vmax):
    from .io.imageio import transmittance_preview
    from .metrics import colormap, overlay
    from .plot import colorbar
    e = relative_error_map(qnet, dda, slack)
    rgb = colormap(e, 0.0, vmax, "viridis")
    alpha = 0.9 * np.sqrt(np.clip(e / vmax, 0.0, 1.0))     # no error: the plain grey image
    img = overlay(transmittance_preview(dda), rgb, alpha)
    if img.shape[0] >= 120:
        label = f"relative error (slack {slack:g})" if img.shape[0] >= 200 else "relative error"
        bar = colorbar(img.shape[0], 0.0, vmax, label)
        img = np.concatenate([img, bar], axis=1)
    return img


class TurntableRun:
    """A turntable experiment driven one view at a time (for a modal Blender operator).

    Same arguments as :func:`run_turntable` (less ``cancel``/``progress``).
    Creating it validates everything, makes ``out_dir`` and writes the CSV
    header.  Then call :meth:`step` until it returns None (or :attr:`done` is
    True) and finally :meth:`finish` to write the plots and get the
    :class:`TurntableResult`.  :func:`run_turntable` is exactly that loop.

    ``views``: the ``[(angle_deg, CameraSpec)]`` still to render and already
    rendered (``next_index`` is the next one).
    """

    def __init__(self, base, centre, distance, axis, render_view, out_dir, step_deg=2.5, slack_for_image=0.1,
                 write_images=True, start_deg=0.0, stop_deg=360.0, error_vmax=None, plot_size=(800, 480)):
        axis = _axis(axis)
        if not callable(render_view):
            raise QNetError("The turntable needs a render_view(camera) function that returns the two tau images.")
        self.render_view = render_view
        self.slack_for_image = _finite_number("slack_for_image", slack_for_image, positive=True)
        self.error_vmax = None if error_vmax is None else _finite_number("error_vmax", error_vmax, positive=True)
        self.write_images = bool(write_images)
        self.plot_size = plot_size
        self.views = orbit_cameras(base, centre, distance, axis, step_deg, start_deg, stop_deg)
        self.centre = _centre(centre)
        out_dir = os.fspath(out_dir)
        os.makedirs(out_dir, exist_ok=True)
        self.img_dir = os.path.join(out_dir, f"views_{axis}")
        self._decimals = _decimals([a for a, _ in self.views])
        self.result = TurntableResult(
            axis=axis, distance=float(distance), centre=tuple(float(v) for v in self.centre),
            step_deg=float(step_deg), out_dir=out_dir, total_views=len(self.views),
            csv_path=os.path.join(out_dir, f"turntable_{axis}.csv"), error_vmax=self.error_vmax)
        self.next_index = 0
        self._t0 = time.perf_counter()
        self._finished = False
        _write_csv(self.result.csv_path, self.result.records)

    @property
    def done(self):
        return self.next_index >= len(self.views)

    def step(self):
        """Render, score and write the next view; returns its record, or None when all are done."""
        if self._finished:
            raise QNetError("This turntable run has finished; start a new one to render more views.")
        if self.done:
            return None
        res = self.result
        i = self.next_index
        ang, cam = self.views[i]
        w, h = cam.image_size()
        dda, qnet, q_s, d_s = _check_view(self.render_view(cam), (h, w), ang)
        m = metrics_summary(qnet, dda)
        pos = cam.matrix_world[:3, 3]
        off = pos - self.centre
        el = math.degrees(math.asin(max(-1.0, min(1.0, float(off[2] / np.linalg.norm(off))))))
        rec = {"view": i, "angle_deg": float(ang), "elevation_deg": el,
               "camera_x": float(pos[0]), "camera_y": float(pos[1]), "camera_z": float(pos[2]),
               "qnet_s": q_s, "dda_s": d_s, "speedup": d_s / q_s if q_s > 0 else math.inf}
        for k in CSV_COLUMNS[9:]:
            rec[k] = m[k]
        if self.write_images:
            from .io.imageio import write_exr, write_png
            stem = os.path.join(self.img_dir, view_stem(ang, self._decimals))
            paths = {"angle_deg": float(ang), "dda": stem + "_dda.exr", "qnet": stem + "_qnet.exr",
                     "error": stem + "_error.png"}
            write_exr(paths["dda"], dda.astype(np.float32))
            write_exr(paths["qnet"], qnet.astype(np.float32))
            if self.error_vmax is None:
                self.error_vmax = res.error_vmax = _auto_vmax(dda, qnet, self.slack_for_image)
            write_png(paths["error"], _error_image(dda, qnet, self.slack_for_image, self.error_vmax))
            res.image_paths.append(paths)
        res.records.append(rec)
        self.next_index += 1
        _write_csv(res.csv_path, res.records)
        return rec

    def finish(self, cancelled=False, _raise=True):
        """Write the plots of the finished views (none if no view finished) and return the result.

        ``cancelled`` marks a run stopped before its last view.  Calling it
        again returns the same result.
        """
        res = self.result
        if self._finished:
            return res
        self._finished = True
        res.cancelled = bool(cancelled) and not self.done
        res.elapsed_s = time.perf_counter() - self._t0
        if res.records:
            try:
                res.plot_paths = _write_plots(res.out_dir, res.axis, res.records, self.plot_size)
            except Exception:
                if _raise:
                    raise
        return res


def run_turntable(base, centre, distance, axis, render_view, out_dir, step_deg=2.5, slack_for_image=0.1,
                  write_images=True, cancel=None, progress=None, start_deg=0.0, stop_deg=360.0,
                  error_vmax=None, plot_size=(800, 480)):
    """Render every orbit view with ``render_view`` and score Q-Net against the DDA.

    ``render_view(camera) -> {"dda": tau (H, W), "qnet": tau (H, W), "dda_s":
    seconds, "qnet_s": seconds}`` renders one :class:`CameraSpec` (at its own
    resolution).  For each view the record has the :data:`CSV_COLUMNS`
    (angle, elevation, camera position, both times, ``speedup`` = dda_s /
    qnet_s (inf when qnet_s is 0), MRE and its std at each slack of
    :data:`~qnet_addon.metrics.SLACKS`, transmittance error mean/p99/max, ...).

    Writes into ``out_dir`` (created):

    * ``turntable_<axis>.csv``: header and one row per finished view, written
      atomically and rewritten after every view;
    * ``views_<axis>/view_<angle>deg_{dda,qnet}.exr`` (tau, channel Y) and
      ``..._error.png`` (relative error at ``slack_for_image`` over the DDA's
      transmittance, colour scale 0..``error_vmax``, with a colour bar when the
      image is at least 120 px tall) when ``write_images``.  ``error_vmax=None``
      fixes the scale for the whole run from the first view (its 99th
      percentile error rounded up to 1, 2 or 5 x 10^k; reported as
      ``result.error_vmax``), so the views share one scale;
    * ``error_vs_angle_<axis>.png`` (MRE +- std per slack) and
      ``time_vs_angle_<axis>.png`` (Q-Net and DDA) once the run ends, also
      when it is cancelled or ``render_view`` raises (for the views that
      finished; no plots when none did).

    ``cancel``: a callable returning True, or an object with ``is_set()``
    (``threading.Event``), checked before each view; when set the run stops
    and returns with ``cancelled = True``.  ``progress(done, total, record)``
    is called after each view.  Errors from ``render_view`` propagate after
    the CSV and plots of the finished views are written.  For one view per
    call (a modal operator) use :class:`TurntableRun`.
    """
    run = TurntableRun(base, centre, distance, axis, render_view, out_dir, step_deg=step_deg,
                       slack_for_image=slack_for_image, write_images=write_images, start_deg=start_deg,
                       stop_deg=stop_deg, error_vmax=error_vmax, plot_size=plot_size)
    cancelled = False
    is_cancelled = cancel_test(cancel)
    try:
        while not run.done:
            if is_cancelled():
                cancelled = True
                break
            rec = run.step()
            if progress is not None:
                progress(len(run.result.records), run.result.total_views, rec)
    except BaseException:
        run.finish(_raise=False)      # keep the error that stopped the run
        raise
    return run.finish(cancelled=cancelled)


def fit_distance(corners, camera, margin=1.1):
    """``(centre, distance)`` at which ``camera`` sees the whole box from every orbit angle.

    ``corners``: world points of the volume (e.g. ``Volume.world_corners()``,
    (N, 3)).  The box's bounding sphere (about the corners' mean) must fit in
    the narrower half field of view, times ``margin``; for an orthographic
    camera the distance is just outside the sphere (its ortho_scale, not the
    distance, sets the framing).
    """
    if not isinstance(camera, CameraSpec):
        raise QNetError(f"The fit_distance function needs a CameraSpec, got {type(camera).__name__}.")
    try:
        p = np.asarray(corners, dtype=np.float64).reshape(-1, 3)
    except (TypeError, ValueError):
        raise QNetError("The volume corners are not an (N, 3) array of points.") from None
    if p.shape[0] == 0 or not np.all(np.isfinite(p)):
        raise QNetError("The volume corners are empty or not finite; give the volume's world corners.")
    m = _finite_number("margin", margin, positive=True)
    centre = p.mean(axis=0)
    r = float(np.max(np.linalg.norm(p - centre, axis=1)))
    r = max(r, 1e-9)
    if camera.type == "ORTHO":
        return centre, max(r * m, r) + camera.clip_start
    xmin, xmax, ymin, ymax = camera.view_plane()
    half = min(math.atan(min(abs(xmin), abs(xmax))), math.atan(min(abs(ymin), abs(ymax))))
    if not half > 0:
        raise QNetError("The camera's lens shift leaves the image centre outside the image; reset shift_x/shift_y.")
    return centre, max(r * m / math.sin(half), r + camera.clip_start)


def read_csv(path):
    """Read a ``turntable_<axis>.csv`` back as a list of dicts of floats (``view``/``n_pixels`` as int)."""
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    out = []
    for r in rows:
        out.append({k: (int(v) if k in ("view", "n_pixels") else float(v)) for k, v in r.items()})
    return out
