"""Error measures between an approximate optical-depth image and its reference.

NumPy only (no bpy, no matplotlib).  All functions take ``tau`` (the proxy's
optical depth) and ``tau_ref`` (the exact DDA's) as arrays of the same shape,
usually (H, W) images, and reject NaN or infinite values with a
:class:`QNetError`.

Measures
--------
relative error (dissertation section 4.3)
    ``|tau - tau_ref| / (tau_ref + slack)`` per pixel.  The slack keeps the
    measure finite where the reference is 0 (empty pixels): there it is
    ``|tau| / slack``.  ``mre`` is its mean (and standard deviation) over the
    pixels; the reports use the slacks in :data:`SLACKS`.
transmittance error
    ``|exp(-tau) - exp(-tau_ref)|`` per pixel: what the renderer shows.

Statistics are over all pixels, or over ``mask`` (a boolean array of the same
shape) when one is given.  Standard deviations are population ones
(``ddof=0``); the 99th percentile is NumPy's default (linear interpolation
between order statistics: position ``0.99 * (n - 1)`` in the sorted values).
"""
from __future__ import annotations

import numpy as np

from .errors import QNetError

__all__ = ["SLACKS", "relative_error_map", "mre", "transmittance_error_map", "summary", "error_maps",
           "colormap", "overlay", "COLORMAPS"]

SLACKS = (0.01, 0.05, 0.1, 0.15)


# --------------------------------------------------------------------------
# input checks
# --------------------------------------------------------------------------

def _finite(name, a):
    a = np.asarray(a, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        bad = int(np.count_nonzero(~np.isfinite(a)))
        raise QNetError(f"{name} has {bad} NaN or infinite values; compute the optical depth again or mask those pixels out.")
    return a


def _pair(tau, tau_ref):
    t = np.asarray(tau)
    r = np.asarray(tau_ref)
    if t.shape != r.shape:
        raise QNetError(f"tau has shape {t.shape} but tau_ref has shape {r.shape}; compare images of the same size.")
    return _finite("tau", t), _finite("tau_ref", r)


def _slack(slack):
    s = float(slack)
    if not (np.isfinite(s) and s > 0.0):
        raise QNetError(f"The slack must be a positive number, got {slack!r}; use e.g. one of {SLACKS}.")
    return s


def _mask(mask, shape):
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape != shape:
        raise QNetError(f"The mask has shape {m.shape} but the images have shape {shape}; give a boolean mask of the image size.")
    if m.dtype != bool:
        raise QNetError(f"The mask must be a boolean array, got dtype {m.dtype}; pass e.g. tau_ref > 0.")
    return m


# --------------------------------------------------------------------------
# per-pixel maps
# --------------------------------------------------------------------------

def relative_error_map(tau, tau_ref, slack):
    """``|tau - tau_ref| / (tau_ref + slack)`` per pixel (float64, same shape)."""
    t, r = _pair(tau, tau_ref)
    s = _slack(slack)
    den = r + s
    if np.any(den <= 0.0):
        raise QNetError(f"tau_ref + slack is not positive for {int(np.count_nonzero(den <= 0))} pixels "
                        f"(tau_ref down to {float(r.min())!r}); the relative error needs tau_ref > -slack.")
    return np.abs(t - r) / den


def transmittance_error_map(tau, tau_ref):
    """``|exp(-tau) - exp(-tau_ref)|`` per pixel (float64, same shape)."""
    t, r = _pair(tau, tau_ref)
    with np.errstate(over="ignore"):
        return np.abs(np.exp(-t) - np.exp(-r))


def error_maps(tau, tau_ref, slack=0.1):
    """The three maps the reports show, as a dict of float64 arrays.

    ``relative_error`` (with ``slack``), ``tau_abs_error`` = |tau - tau_ref|,
    ``T_error`` = |exp(-tau) - exp(-tau_ref)|.
    """
    t, r = _pair(tau, tau_ref)
    return {
        "relative_error": relative_error_map(t, r, slack),
        "tau_abs_error": np.abs(t - r),
        "T_error": transmittance_error_map(t, r),
    }


# --------------------------------------------------------------------------
# statistics
# --------------------------------------------------------------------------

def mre(tau, tau_ref, slack, mask=None):
    """Mean relative error and its (population) standard deviation over the pixels."""
    e = relative_error_map(tau, tau_ref, slack)
    m = _mask(mask, e.shape)
    if m is not None:
        e = e[m]
    if e.size == 0:
        return 0.0, 0.0
    return float(np.mean(e)), float(np.std(e))


def _key(slack):
    return f"{slack:g}"


def summary(tau, tau_ref, mask=None, slacks=SLACKS):
    """All reported figures as a JSON-ready dict of Python floats (and int ``n_pixels``).

    Keys: ``mre_<slack>`` / ``mre_std_<slack>`` for each slack (``mre_0.01``,
    ``mre_0.05``, ``mre_0.1``, ``mre_0.15``), ``tau_rmse``,
    ``tau_max_abs_error``, ``tau_ref_max``, ``tau_max``, ``T_err_mean``,
    ``T_err_p99``, ``T_err_max``, ``n_pixels``.  With an empty selection every
    figure is 0.0 and ``n_pixels`` is 0.
    """
    t, r = _pair(tau, tau_ref)
    m = _mask(mask, t.shape)
    if m is not None:
        t, r = t[m], r[m]
    else:
        t, r = t.reshape(-1), r.reshape(-1)
    out = {}
    n = int(t.size)
    for s in slacks:
        mean, std = mre(t, r, s) if n else (0.0, 0.0)
        out[f"mre_{_key(s)}"] = mean
        out[f"mre_std_{_key(s)}"] = std
    if n:
        diff = t - r
        terr = transmittance_error_map(t, r)
        out.update(
            tau_rmse=float(np.sqrt(np.mean(diff * diff))),
            tau_max_abs_error=float(np.max(np.abs(diff))),
            tau_ref_max=float(np.max(r)),
            tau_max=float(np.max(t)),
            T_err_mean=float(np.mean(terr)),
            T_err_p99=float(np.percentile(terr, 99)),
            T_err_max=float(np.max(terr)),
        )
    else:
        out.update(tau_rmse=0.0, tau_max_abs_error=0.0, tau_ref_max=0.0, tau_max=0.0,
                   T_err_mean=0.0, T_err_p99=0.0, T_err_max=0.0)
    out["n_pixels"] = n
    return out


# --------------------------------------------------------------------------
# colour
# --------------------------------------------------------------------------

def _hex(colours):
    return np.array([[int(h[i:i + 2], 16) / 255.0 for i in (1, 3, 5)] for h in colours])


#: Perceptually uniform maps sampled at 11 evenly spaced points (matplotlib's
#: viridis and magma), linearly interpolated in between.
COLORMAPS = {
    "viridis": _hex(["#440154", "#482475", "#414487", "#355f8d", "#2a788e", "#21918c",
                     "#22a884", "#44bf70", "#7ad151", "#bddf26", "#fde725"]),
    "magma": _hex(["#000004", "#140e36", "#3b0f70", "#641a80", "#8c2981", "#b73779",
                   "#de4968", "#f7705c", "#fe9f6d", "#fecf92", "#fcfdbf"]),
}


def colormap(values, vmin, vmax, name="viridis"):
    """Map ``values`` (any shape, e.g. (H, W)) to RGB in [0, 1], shape ``values.shape + (3,)``.

    Values at or below ``vmin`` get the map's first colour, at or above
    ``vmax`` its last.  ``vmin == vmax`` is allowed (values above it get the
    last colour, the rest the first).
    """
    if name not in COLORMAPS:
        raise QNetError(f"Unknown colormap {name!r}; use one of {sorted(COLORMAPS)}.")
    v = _finite("values", values)
    lo, hi = float(vmin), float(vmax)
    if not (np.isfinite(lo) and np.isfinite(hi)) or hi < lo:
        raise QNetError(f"colormap range [{vmin!r}, {vmax!r}] is not a finite range with vmin <= vmax.")
    if hi > lo:
        x = np.clip((v - lo) / (hi - lo), 0.0, 1.0)
    else:
        x = (v > hi).astype(np.float64)
    table = COLORMAPS[name]
    k = table.shape[0] - 1
    pos = x * k
    i = np.minimum(np.floor(pos).astype(np.int64), k - 1)
    f = (pos - i)[..., None]
    rgb = table[i] * (1.0 - f) + table[i + 1] * f
    return np.clip(rgb, 0.0, 1.0)


def overlay(base_gray, err_rgb, alpha=0.6):
    """Blend an error colour image over a grey base image.

    ``base_gray``: (H, W), (H, W, 1) or (H, W, 3) in [0, 1] (e.g. the reference
    transmittance); ``err_rgb``: (H, W, 3); ``alpha``: scalar or (H, W) weight of
    the error colours.  Returns (H, W, 3) float64 in [0, 1].
    """
    g = _finite("base_gray", base_gray)
    e = _finite("err_rgb", err_rgb)
    if e.ndim != 3 or e.shape[-1] != 3:
        raise QNetError(f"err_rgb must be an (H, W, 3) image, got shape {e.shape}.")
    if g.ndim == 2:
        g = g[..., None]
    if g.ndim != 3 or g.shape[:2] != e.shape[:2] or g.shape[-1] not in (1, 3):
        raise QNetError(f"base_gray has shape {np.shape(base_gray)}; give an (H, W) image matching err_rgb's {e.shape[:2]}.")
    a = _finite("alpha", alpha)
    if a.ndim == 2:
        if a.shape != e.shape[:2]:
            raise QNetError(f"alpha has shape {a.shape}; give a scalar or an (H, W) array matching {e.shape[:2]}.")
        a = a[..., None]
    elif a.ndim != 0:
        raise QNetError(f"alpha has shape {a.shape}; give a scalar or an (H, W) array.")
    if np.any(a < 0) or np.any(a > 1):
        raise QNetError("alpha must lie in [0, 1].")
    g = np.clip(g, 0.0, 1.0)
    out = (1.0 - a) * np.broadcast_to(g, e.shape) + a * np.clip(e, 0.0, 1.0)
    return np.clip(out, 0.0, 1.0)
