"""Dependency-free PNG charts for engineering reports (NumPy only, no matplotlib).

Works inside Blender (which ships no matplotlib) and in worker processes.  Two
entry points:

:func:`line_chart`
    Lines and/or markers per series, optional vertical error bars (e.g. MRE
    with its standard deviation against the camera angle).
:func:`scatter_chart`
    Markers with per-point text labels on (by default) log-log axes, with an
    optional Pareto front: the time-vs-error plots.

Both return an ``(H, W, 3)`` float64 image in [0, 1] (row 0 at the top) and,
when ``path`` is given, write it as an 8-bit PNG with
:func:`qnet_addon.io.imageio.write_png` (atomically).  With ``return_axes=True``
they return ``(image, axes)`` where :class:`Axes` maps data coordinates to
pixel coordinates (what the tests use to find the data in the image).

Drawing: axes with nice ticks (1/2/2.5/5 x 10^k, or decades on log axes, with
minor ticks at 2..9), light grid lines, numeric tick labels, title, axis labels
and a legend placed in the plot corner that covers the fewest data points.
Text uses the built-in 5x7 bitmap font :data:`FONT` (ASCII 32-126 plus the
degree and plus-minus signs; other characters draw as ``?``), scaled by whole
pixels.  Lines are continuous (each segment is stepped one pixel at a time
along its major axis, as in Bresenham/DDA) and 2 px thick; there is no
anti-aliasing.  Colours default to the Okabe-Ito colour-blind-safe
:data:`PALETTE`.  NaN (and, on log axes, non-positive) values are skipped: a
line breaks there.
"""
from __future__ import annotations

import math
import numbers

import numpy as np

from .errors import QNetError

__all__ = ["line_chart", "scatter_chart", "colorbar", "image_row", "text_mask", "Axes", "PALETTE", "MARKERS",
           "FONT", "parse_color", "nice_ticks", "log_ticks"]

#: Okabe & Ito (2008) colour-blind-safe palette, as RGB in [0, 1].  Yellow last:
#: it is the hardest to see on white.
PALETTE = tuple(
    tuple(int(h[i:i + 2], 16) / 255.0 for i in (1, 3, 5))
    for h in ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#000000", "#F0E442"))

#: Marker shapes, used in this order for successive series.
MARKERS = ("circle", "square", "triangle", "diamond", "down", "plus", "cross", "circle")

_STYLES = ("line", "points", "both")
_MAX_BARS = 36          # error bars drawn per series before they are thinned out
_BG = (1.0, 1.0, 1.0)
_FG = (0.0, 0.0, 0.0)
_GRID = (0.88, 0.88, 0.88)
_FRAME = (0.25, 0.25, 0.25)

# --------------------------------------------------------------------------
# 5x7 bitmap font: seven rows per glyph, bit 4 is the leftmost column.
# --------------------------------------------------------------------------
_GLYPHS = {
    " ": "00 00 00 00 00 00 00", "!": "04 04 04 04 04 00 04", '"': "0A 0A 0A 00 00 00 00",
    "#": "0A 0A 1F 0A 1F 0A 0A", "$": "04 0F 14 0E 05 1E 04", "%": "18 19 02 04 08 13 03",
    "&": "0C 12 14 08 15 12 0D", "'": "0C 04 08 00 00 00 00", "(": "02 04 08 08 08 04 02",
    ")": "08 04 02 02 02 04 08", "*": "00 04 15 0E 15 04 00", "+": "00 04 04 1F 04 04 00",
    ",": "00 00 00 00 0C 04 08", "-": "00 00 00 1F 00 00 00", ".": "00 00 00 00 00 0C 0C",
    "/": "00 01 02 04 08 10 00", "0": "0E 11 13 15 19 11 0E", "1": "04 0C 04 04 04 04 0E",
    "2": "0E 11 01 02 04 08 1F", "3": "1F 02 04 02 01 11 0E", "4": "02 06 0A 12 1F 02 02",
    "5": "1F 10 1E 01 01 11 0E", "6": "06 08 10 1E 11 11 0E", "7": "1F 01 02 04 08 08 08",
    "8": "0E 11 11 0E 11 11 0E", "9": "0E 11 11 0F 01 02 0C", ":": "00 0C 0C 00 0C 0C 00",
    ";": "00 0C 0C 00 0C 04 08", "<": "02 04 08 10 08 04 02", "=": "00 00 1F 00 1F 00 00",
    ">": "08 04 02 01 02 04 08", "?": "0E 11 01 02 04 00 04", "@": "0E 11 01 0D 15 15 0E",
    "A": "0E 11 11 11 1F 11 11", "B": "1E 11 11 1E 11 11 1E", "C": "0E 11 10 10 10 11 0E",
    "D": "1C 12 11 11 11 12 1C", "E": "1F 10 10 1E 10 10 1F", "F": "1F 10 10 1E 10 10 10",
    "G": "0E 11 10 17 11 11 0F", "H": "11 11 11 1F 11 11 11", "I": "0E 04 04 04 04 04 0E",
    "J": "07 02 02 02 02 12 0C", "K": "11 12 14 18 14 12 11", "L": "10 10 10 10 10 10 1F",
    "M": "11 1B 15 15 11 11 11", "N": "11 11 19 15 13 11 11", "O": "0E 11 11 11 11 11 0E",
    "P": "1E 11 11 1E 10 10 10", "Q": "0E 11 11 11 15 12 0D", "R": "1E 11 11 1E 14 12 11",
    "S": "0F 10 10 0E 01 01 1E", "T": "1F 04 04 04 04 04 04", "U": "11 11 11 11 11 11 0E",
    "V": "11 11 11 11 11 0A 04", "W": "11 11 11 15 15 15 0A", "X": "11 11 0A 04 0A 11 11",
    "Y": "11 11 11 0A 04 04 04", "Z": "1F 01 02 04 08 10 1F", "[": "0E 08 08 08 08 08 0E",
    "\\": "00 10 08 04 02 01 00", "]": "0E 02 02 02 02 02 0E", "^": "04 0A 11 00 00 00 00",
    "_": "00 00 00 00 00 00 1F", "`": "08 04 02 00 00 00 00", "a": "00 00 0E 01 0F 11 0F",
    "b": "10 10 16 19 11 11 1E", "c": "00 00 0E 10 10 11 0E", "d": "01 01 0D 13 11 11 0F",
    "e": "00 00 0E 11 1F 10 0E", "f": "06 09 08 1C 08 08 08", "g": "00 0F 11 11 0F 01 0E",
    "h": "10 10 16 19 11 11 11", "i": "04 00 0C 04 04 04 0E", "j": "02 00 06 02 02 12 0C",
    "k": "10 10 12 14 18 14 12", "l": "0C 04 04 04 04 04 0E", "m": "00 00 1A 15 15 11 11",
    "n": "00 00 16 19 11 11 11", "o": "00 00 0E 11 11 11 0E", "p": "00 00 1E 11 1E 10 10",
    "q": "00 00 0D 13 0F 01 01", "r": "00 00 16 19 10 10 10", "s": "00 00 0E 10 0E 01 1E",
    "t": "08 08 1C 08 08 09 06", "u": "00 00 11 11 11 13 0D", "v": "00 00 11 11 11 0A 04",
    "w": "00 00 11 11 15 15 0A", "x": "00 00 11 0A 04 0A 11", "y": "00 00 11 11 0F 01 0E",
    "z": "00 00 1F 02 04 08 1F", "{": "02 04 04 08 04 04 02", "|": "04 04 04 04 04 04 04",
    "}": "08 04 04 02 04 04 08", "~": "00 00 08 15 02 00 00",
    "\u00b0": "0C 12 12 0C 00 00 00", "\u00b1": "04 04 1F 04 04 00 1F",
}


def _glyph(rows):
    bits = [int(r, 16) for r in rows.split()]
    return np.array([[(b >> (4 - c)) & 1 for c in range(5)] for b in bits], dtype=bool)


#: ``{character: (7, 5) bool array}``.
FONT = {ch: _glyph(rows) for ch, rows in _GLYPHS.items()}
_GW, _GH = 5, 7


def text_mask(text, scale=1):
    """The pixels of ``text`` in the built-in font: a bool array (7*scale, (6*len-1)*scale).

    Each glyph is 5 columns wide with one blank column between glyphs.
    Characters outside the font draw as ``?``.  Empty text gives a (7*scale, 0) array.
    """
    text = str(text)
    scale = max(1, int(scale))
    if not text:
        return np.zeros((_GH * scale, 0), dtype=bool)
    w = 6 * len(text) - 1
    m = np.zeros((_GH, w), dtype=bool)
    for i, ch in enumerate(text):
        m[:, 6 * i:6 * i + 5] = FONT.get(ch, FONT["?"])
    if scale > 1:
        m = np.kron(m, np.ones((scale, scale), dtype=bool))
    return m


def _text_size(text, scale):
    n = len(str(text))
    return (max(0, 6 * n - 1) * scale, _GH * scale)


# --------------------------------------------------------------------------
# colours and inputs
# --------------------------------------------------------------------------

def parse_color(c):
    """``'#rrggbb'``, ``'#rgb'`` or an RGB triple (floats in [0, 1] or ints 0-255) -> RGB floats."""
    if isinstance(c, str):
        s = c.strip().lstrip("#")
        if len(s) == 3:
            s = "".join(ch * 2 for ch in s)
        if len(s) == 6:
            try:
                return tuple(int(s[i:i + 2], 16) / 255.0 for i in (0, 2, 4))
            except ValueError:
                pass
        raise QNetError(f"Colour {c!r} is not a '#rrggbb' hex string; give e.g. '#0072B2' or an RGB triple.")
    try:
        a = np.asarray(c, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.size not in (3, 4) or not np.all(np.isfinite(a)) or np.any(a < 0):
        raise QNetError(f"Colour {c!r} is not an RGB triple; give three numbers in [0, 1] or a '#rrggbb' string.")
    a = a[:3]
    if np.any(a > 1.0):
        if np.any(a > 255.0):
            raise QNetError(f"Colour {c!r} has components above 255; give floats in [0, 1] or ints 0-255.")
        a = a / 255.0
    return tuple(float(v) for v in a)


def _array(name, v, label):
    if isinstance(v, (str, bytes)) or v is None:
        raise QNetError(f"Series {label!r}: {name} must be a sequence of numbers, got {type(v).__name__}.")
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise QNetError(f"Series {label!r}: {name} is not numeric; give a sequence of numbers.") from None
    if a.ndim == 0:
        a = a.reshape(1)
    if a.ndim != 1:
        raise QNetError(f"Series {label!r}: {name} has shape {a.shape}; give a 1-D sequence.")
    return a


def _check_series(series, default_style, what):
    if isinstance(series, dict):
        series = [series]
    if not isinstance(series, (list, tuple)) or len(series) == 0:
        raise QNetError(f"The {what} needs at least one series; pass a list of dicts with 'x' and 'y'.")
    out = []
    for i, s in enumerate(series):
        if not isinstance(s, dict):
            raise QNetError(f"Series {i + 1} is a {type(s).__name__}, not a dict; give {{'label', 'x', 'y'}}.")
        label = str(s.get("label", f"series {i + 1}"))
        for key in ("x", "y"):
            if key not in s:
                raise QNetError(f"Series {label!r} has no {key!r} values; give both 'x' and 'y'.")
        x = _array("x", s["x"], label)
        y = _array("y", s["y"], label)
        if x.size != y.size:
            raise QNetError(f"Series {label!r} has {x.size} x values but {y.size} y values; give one y per x.")
        if x.size == 0:
            raise QNetError(f"Series {label!r} is empty; give at least one (x, y) point.")
        yerr = s.get("yerr")
        if yerr is not None:
            yerr = _array("yerr", yerr, label)
            if yerr.size == 1 and y.size != 1:
                yerr = np.full(y.size, yerr[0])
            if yerr.size != y.size:
                raise QNetError(f"Series {label!r} has {yerr.size} yerr values for {y.size} points; give one per point.")
            if np.any(yerr[np.isfinite(yerr)] < 0):
                raise QNetError(f"Series {label!r} has negative yerr values; error bars must be >= 0.")
        style = s.get("style", default_style)
        if style not in _STYLES:
            raise QNetError(f"Series {label!r} has style {style!r}; use 'line', 'points' or 'both'.")
        color = parse_color(s["color"]) if s.get("color") is not None else PALETTE[i % len(PALETTE)]
        marker = s.get("marker", MARKERS[i % len(MARKERS)])
        if marker not in MARKERS:
            raise QNetError(f"Series {label!r} has marker {marker!r}; use one of {sorted(set(MARKERS))}.")
        labels = s.get("labels")
        if labels is not None:
            labels = [str(t) for t in labels]
            if len(labels) != x.size:
                raise QNetError(f"Series {label!r} has {len(labels)} point labels for {x.size} points; give one per point.")
        out.append(dict(label=label, x=x, y=y, yerr=yerr, style=style, color=np.array(color),
                        marker=marker, labels=labels))
    return out


def _check_size(size):
    try:
        w, h = size
    except (TypeError, ValueError):
        raise QNetError(f"Chart size {size!r} is not a (width, height) pair; give e.g. (800, 480).") from None
    for v in (w, h):
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or v != int(v):
            raise QNetError(f"Chart size {size!r} must be whole numbers of pixels, e.g. (800, 480).")
    w, h = int(w), int(h)
    if w < 200 or h < 150 or w > 10000 or h > 10000:
        raise QNetError(f"Chart size {w}x{h} is outside 200x150 .. 10000x10000 pixels; pick e.g. (800, 480).")
    return w, h


# --------------------------------------------------------------------------
# ticks
# --------------------------------------------------------------------------

def nice_ticks(lo, hi, target=6):
    """Ticks at multiples of 1, 2, 2.5 or 5 x 10^k inside [lo, hi], about ``target`` of them."""
    lo, hi = float(lo), float(hi)
    if not hi > lo:
        return np.array([lo])
    raw = (hi - lo) / max(1, target)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = mag * 10
    for m in (1.0, 2.0, 2.5, 5.0, 10.0):
        if m * mag >= raw * 0.999:
            step = m * mag
            break
    k0 = math.ceil(lo / step - 1e-9)
    k1 = math.floor(hi / step + 1e-9)
    ticks = np.arange(k0, k1 + 1) * step
    ticks[np.abs(ticks) < step * 1e-9] = 0.0
    return ticks


def log_ticks(lo, hi, target=6):
    """(major, minor) ticks for a log axis over the positive range [lo, hi].

    Majors are decades (every n-th decade when there are many); with less than
    two decades in range they are 1, 2, 5 x 10^k, or nice linear ticks as a last
    resort.  Minors are 2..9 x 10^k when majors are every decade.
    """
    l0, l1 = math.log10(lo), math.log10(hi)
    e0, e1 = math.ceil(l0 - 1e-9), math.floor(l1 + 1e-9)
    nd = e1 - e0 + 1
    inside = lambda v: v[(v >= lo * (1 - 1e-9)) & (v <= hi * (1 + 1e-9))]  # noqa: E731
    decades = np.arange(math.floor(l0) - 1, math.ceil(l1) + 2)
    minor_all = np.array([m * 10.0 ** e for e in decades for m in range(2, 10)])
    if nd >= 2:
        stride = max(1, math.ceil(nd / max(1, target)))
        major = 10.0 ** np.arange(e0, e1 + 1, stride)
        minor = inside(minor_all) if stride == 1 else np.zeros(0)
        return major, minor
    cand = inside(np.array([m * 10.0 ** e for e in decades for m in (1, 2, 5)]))
    if cand.size >= 2:
        return cand, inside(minor_all)
    return nice_ticks(lo, hi, max(3, target // 2)), np.zeros(0)


def _fmt_linear(ticks):
    ticks = np.asarray(ticks, dtype=np.float64)
    big = float(np.max(np.abs(ticks))) if ticks.size else 0.0
    if big >= 1e6 or (0 < big < 1e-3):
        return [_fmt_exp(v) for v in ticks]
    step = float(np.min(np.diff(ticks))) if ticks.size > 1 else max(big, 1.0)
    for d in range(0, 12):
        if np.all(np.abs(np.round(ticks, d) - ticks) <= step * 1e-6):
            break
    return [("%.*f" % (d, 0.0 if abs(v) < step * 1e-9 else v)) for v in ticks]


def _fmt_exp(v):
    if v == 0:
        return "0"
    s = "%.3g" % v
    if "e" not in s:
        s = "%.2e" % v
    mant, exp = s.split("e")
    if "." in mant:
        mant = mant.rstrip("0").rstrip(".")
    return f"{mant}e{int(exp)}"


def _fmt_log(v):
    e = math.floor(math.log10(v) + 1e-9)
    m = v / 10.0 ** e
    if -3 <= e <= 4:
        return "%.*f" % (max(0, -e), v) if e < 0 else "%d" % round(v)
    return f"1e{e}" if abs(m - 1) < 1e-6 else _fmt_exp(v)


# --------------------------------------------------------------------------
# raster canvas
# --------------------------------------------------------------------------

class _Canvas:
    def __init__(self, w, h):
        self.w, self.h = w, h
        self.img = np.empty((h, w, 3), dtype=np.float64)
        self.img[:] = _BG
        self.clip = (0, 0, w, h)

    def put(self, xs, ys, color):
        x0, y0, x1, y1 = self.clip
        xs = np.asarray(xs, dtype=np.int64)
        ys = np.asarray(ys, dtype=np.int64)
        m = (xs >= x0) & (xs < x1) & (ys >= y0) & (ys < y1)
        self.img[ys[m], xs[m]] = color

    def fill_rect(self, x0, y0, x1, y1, color):
        x0, y0 = max(int(x0), self.clip[0]), max(int(y0), self.clip[1])
        x1, y1 = min(int(x1), self.clip[2]), min(int(y1), self.clip[3])
        if x1 > x0 and y1 > y0:
            self.img[y0:y1, x0:x1] = color

    def line(self, x0, y0, x1, y1, color, width=2, dash=None):
        """Continuous line from (x0, y0) to (x1, y1) (pixel centres), ``width`` px thick."""
        seg = self._clip_segment(x0, y0, x1, y1, pad=width + 1)
        if seg is None:
            return
        x0, y0, x1, y1 = seg
        n = int(math.ceil(max(abs(x1 - x0), abs(y1 - y0)))) + 1
        t = np.linspace(0.0, 1.0, n)
        xs = np.rint(x0 + t * (x1 - x0)).astype(np.int64)
        ys = np.rint(y0 + t * (y1 - y0)).astype(np.int64)
        if dash:
            on, off = dash
            keep = (np.arange(n) % (on + off)) < on
            xs, ys = xs[keep], ys[keep]
        lo = -(width // 2)
        offs = range(lo, lo + width)
        for dy in offs:
            for dx in offs:
                self.put(xs + dx, ys + dy, color)

    def _clip_segment(self, x0, y0, x1, y1, pad):
        # Liang-Barsky against the clip rectangle grown by ``pad``.
        cx0, cy0, cx1, cy1 = self.clip
        cx0, cy0, cx1, cy1 = cx0 - pad, cy0 - pad, cx1 + pad, cy1 + pad
        dx, dy = x1 - x0, y1 - y0
        t0, t1 = 0.0, 1.0
        for p, q in ((-dx, x0 - cx0), (dx, cx1 - x0), (-dy, y0 - cy0), (dy, cy1 - y0)):
            if p == 0:
                if q < 0:
                    return None
                continue
            r = q / p
            if p < 0:
                t0 = max(t0, r)
            else:
                t1 = min(t1, r)
            if t0 > t1:
                return None
        return x0 + t0 * dx, y0 + t0 * dy, x0 + t1 * dx, y0 + t1 * dy

    def marker(self, x, y, kind, color, r=4):
        if not (np.isfinite(x) and np.isfinite(y)):
            return
        cx, cy = int(round(x)), int(round(y))
        yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
        if kind == "circle":
            m = xx * xx + yy * yy <= r * r + r * 0.5
        elif kind == "square":
            m = (np.abs(xx) <= r - 1) & (np.abs(yy) <= r - 1)
        elif kind == "diamond":
            m = np.abs(xx) + np.abs(yy) <= r
        elif kind == "triangle":      # pointing up
            m = (yy >= -r) & (yy <= r - 1) & (2 * np.abs(xx) <= (yy + r) * 1.0 + 1)
        elif kind == "down":
            m = (yy <= r) & (yy >= -r + 1) & (2 * np.abs(xx) <= (r - yy) * 1.0 + 1)
        elif kind == "plus":
            m = (np.abs(xx) <= 1) | (np.abs(yy) <= 1)
        else:                          # cross
            m = (np.abs(xx - yy) <= 1) | (np.abs(xx + yy) <= 1)
        self.put(cx + xx[m], cy + yy[m], color)

    def text(self, x, y, s, color=_FG, scale=1, anchor="lt", rotate=False):
        """Draw ``s`` with its anchor at (x, y); anchor = horizontal (l/c/r) + vertical (t/m/b)."""
        m = text_mask(s, scale)
        if rotate:
            m = np.rot90(m)           # reads bottom to top
        h, w = m.shape
        ha, va = anchor[0], anchor[1]
        x0 = int(round(x - {"l": 0, "c": w / 2, "r": w}[ha]))
        y0 = int(round(y - {"t": 0, "m": h / 2, "b": h}[va]))
        ys, xs = np.nonzero(m)
        self.put(xs + x0, ys + y0, color)
        return x0, y0, x0 + w, y0 + h


class Axes:
    """Data -> pixel mapping of a drawn chart.

    ``box = (left, top, right, bottom)`` is the plot area in pixels (inclusive
    pixel-centre coordinates of its edges); ``xlim``/``ylim`` the data range
    it spans; ``xticks``/``yticks`` the labelled ticks and ``xlog``/``ylog``.
    """

    def __init__(self, box, xlim, ylim, xlog, ylog):
        self.box = tuple(int(v) for v in box)
        self.xlim, self.ylim = tuple(xlim), tuple(ylim)
        self.xlog, self.ylog = bool(xlog), bool(ylog)
        self.xticks = self.yticks = np.zeros(0)
        self.legend_box = None

    def _t(self, v, lim, log):
        v = np.asarray(v, dtype=np.float64)
        if log:
            with np.errstate(divide="ignore", invalid="ignore"):
                v = np.where(v > 0, np.log10(np.where(v > 0, v, 1.0)), np.nan)
            lo, hi = math.log10(lim[0]), math.log10(lim[1])
        else:
            lo, hi = lim
        return (v - lo) / (hi - lo)

    def x_to_px(self, x):
        """Pixel column (float) of data x (NaN where x cannot be shown)."""
        l, _, r, _ = self.box
        return l + self._t(x, self.xlim, self.xlog) * (r - l)

    def y_to_px(self, y):
        """Pixel row (float, rows grow downwards) of data y."""
        _, t, _, b = self.box
        return b - self._t(y, self.ylim, self.ylog) * (b - t)

    def to_px(self, x, y):
        return self.x_to_px(x), self.y_to_px(y)


# --------------------------------------------------------------------------
# the chart
# --------------------------------------------------------------------------

def _valid(v, log):
    v = np.asarray(v, dtype=np.float64)
    ok = np.isfinite(v)
    if log:
        ok &= v > 0
    return ok


def _limits(values, log, pad=0.04, name="x"):
    v = np.concatenate([np.asarray(a, dtype=np.float64).reshape(-1) for a in values]) if values else np.zeros(0)
    v = v[_valid(v, log)]
    if v.size == 0:
        return None
    lo, hi = float(v.min()), float(v.max())
    if log:
        l0, l1 = math.log10(lo), math.log10(hi)
        if l1 - l0 < 1e-9:
            l0, l1 = l0 - 0.5, l1 + 0.5
        d = (l1 - l0) * pad
        return 10.0 ** (l0 - d), 10.0 ** (l1 + d)
    if hi - lo <= 1e-12 * max(1.0, abs(lo), abs(hi)):
        half = max(abs(lo) * 0.1, 1e-9 if lo != 0 else 1.0)
        return lo - half, hi + half
    d = (hi - lo) * pad
    return lo - d, hi + d


def _check_lim(lim, log, name):
    if lim is None:
        return None
    try:
        lo, hi = (float(v) for v in lim)
    except (TypeError, ValueError):
        raise QNetError(f"The {name} {lim!r} is not a (low, high) pair of numbers.") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo) or (log and lo <= 0):
        raise QNetError(f"The {name} {lim!r} must be finite with low < high{' and low > 0 on a log axis' if log else ''}.")
    return lo, hi


def _draw_chart(series, title, xlabel, ylabel, size, xlog, ylog, markers, error_bars, legend,
                point_labels, pareto, xlim, ylim, marker_r, what):
    W, H = _check_size(size)
    xlog, ylog = bool(xlog), bool(ylog)
    xlim = _check_lim(xlim, xlog, "xlim")
    ylim = _check_lim(ylim, ylog, "ylim")

    # ----- data ranges (error bars included)
    xs_all, ys_all = [], []
    for s in series:
        ok = _valid(s["x"], xlog) & _valid(s["y"], ylog)
        s["ok"] = ok
        xs_all.append(s["x"][ok])
        ys_all.append(s["y"][ok])
        if s["yerr"] is not None and error_bars is not False:
            e = np.where(np.isfinite(s["yerr"][ok]), s["yerr"][ok], 0.0)
            ys_all.append(s["y"][ok] + e)
            lower = s["y"][ok] - e
            ys_all.append(lower[lower > 0] if ylog else lower)
    if not any(a.size for a in xs_all):
        extra = " (log axes need values > 0)" if (xlog or ylog) else ""
        raise QNetError(f"The {what} has no finite points to plot{extra}; check the data for NaN.")
    xlim = xlim or _limits(xs_all, xlog)
    ylim = ylim or _limits(ys_all, ylog)

    fs = max(1, int(min(W, H) // 320))         # small text (ticks, legend)
    ls = fs + 1 if min(W, H) >= 400 else fs     # axis labels
    ts = fs + 1 if min(W, H) < 400 else fs * 2  # title
    pad = 6 * fs
    tick = 5 * fs
    c = _Canvas(W, H)

    # ----- vertical layout
    top = pad + (_GH * ts + pad if title else 0) + pad
    bottom = H - 1 - (pad + (_GH * ls + pad if xlabel else 0) + _GH * fs + tick + 4)
    plot_h = bottom - top
    if plot_h < 40:
        raise QNetError(f"Chart size {W}x{H} leaves no room for the plot; make it taller.")

    # ----- y ticks and the left margin they need
    def yt():
        if ylog:
            major, minor = log_ticks(*ylim, target=max(3, plot_h // (14 * _GH * fs // 2)))
            return major, minor, [_fmt_log(v) if v > 0 else "%g" % v for v in major]
        major = nice_ticks(*ylim, target=max(3, plot_h // (10 * _GH * fs // 2)))
        return major, np.zeros(0), _fmt_linear(major)

    ymaj, ymin_, ylab = yt()
    ytw = max((_text_size(t, fs)[0] for t in ylab), default=0)
    left = pad + (_GH * ls + pad if ylabel else 0) + ytw + tick + 4
    right = W - 1 - pad - 3 * 6 * fs
    plot_w = right - left
    if plot_w < 40:
        raise QNetError(f"Chart size {W}x{H} leaves no room for the plot; make it wider.")

    # ----- x ticks, fewer until their labels do not collide
    target = max(2, plot_w // 90)
    while True:
        if xlog:
            xmaj, xmin_ = log_ticks(*xlim, target=target)
            xlab = [_fmt_log(v) if v > 0 else "%g" % v for v in xmaj]
        else:
            xmaj, xmin_ = nice_ticks(*xlim, target=target), np.zeros(0)
            xlab = _fmt_linear(xmaj)
        ax = Axes((left, top, right, bottom), xlim, ylim, xlog, ylog)
        px = ax.x_to_px(xmaj)
        widest = max((_text_size(t, fs)[0] for t in xlab), default=0)
        if len(xmaj) < 2 or target <= 2 or np.min(np.diff(px)) > widest + 4 * 6 * fs // 2:
            break
        target -= 1
    ax.xticks, ax.yticks = np.asarray(xmaj), np.asarray(ymaj)

    # ----- grid, ticks, frame
    c.clip = (left, top, right + 1, bottom + 1)
    for v in xmaj:
        x = ax.x_to_px(v)
        c.line(x, top, x, bottom, _GRID, width=1)
    for v in ymaj:
        y = ax.y_to_px(v)
        c.line(left, y, right, y, _GRID, width=1)
    c.clip = (0, 0, W, H)
    for v, lab in zip(xmaj, xlab):
        x = ax.x_to_px(v)
        if left - 0.5 <= x <= right + 0.5:
            c.line(x, bottom, x, bottom + tick, _FRAME, width=1)
            c.text(x, bottom + tick + 3, lab, _FG, fs, "ct")
    for v in xmin_:
        x = ax.x_to_px(v)
        if left - 0.5 <= x <= right + 0.5:
            c.line(x, bottom, x, bottom + tick // 2, _FRAME, width=1)
    for v, lab in zip(ymaj, ylab):
        y = ax.y_to_px(v)
        if top - 0.5 <= y <= bottom + 0.5:
            c.line(left - tick, y, left, y, _FRAME, width=1)
            c.text(left - tick - 3, y, lab, _FG, fs, "rm")
    for v in ymin_:
        y = ax.y_to_px(v)
        if top - 0.5 <= y <= bottom + 0.5:
            c.line(left - tick // 2, y, left, y, _FRAME, width=1)

    # ----- title and axis labels
    if title:
        c.text((left + right) / 2, pad, _fit(title, W - 2 * pad, ts), _FG, ts, "ct")
    if xlabel:
        c.text((left + right) / 2, H - 1 - pad, _fit(xlabel, W - 2 * pad, ls), _FG, ls, "cb")
    if ylabel:
        c.text(pad, (top + bottom) / 2, _fit(ylabel, H - 2 * pad, ls), _FG, ls, "lm", rotate=True)

    # ----- data
    c.clip = (left, top, right + 1, bottom + 1)
    if pareto:
        _draw_pareto(c, ax, series)
    n_bars = [s for s in series if s["yerr"] is not None]
    for s in series:
        ok = s["ok"]
        x, y = ax.to_px(np.where(ok, s["x"], np.nan), np.where(ok, s["y"], np.nan))
        col = s["color"]
        if s["yerr"] is not None and error_bars is not False:
            e = s["yerr"]
            cap = max(2, marker_r)
            idx = np.nonzero(ok & np.isfinite(e))[0]
            k = next(j for j, t in enumerate(n_bars) if t is s)
            if error_bars != "all" and idx.size > _MAX_BARS:
                # thin dense bars out, staggered between series so they do not overlap
                every = int(math.ceil(idx.size / _MAX_BARS))
                idx = idx[(np.arange(idx.size) + every - (k * every) // len(n_bars)) % every == 0]
            dodge = (k - (len(n_bars) - 1) / 2.0) * 3.0     # side by side, not on top of each other
            for i in idx:
                yl = s["y"][i] - e[i]
                y_hi = ax.y_to_px(s["y"][i] + e[i])
                y_lo = ax.y_to_px(yl) if (yl > 0 or not ylog) else bottom + 2
                xb = x[i] + dodge
                c.line(xb, y_lo, xb, y_hi, col, width=1)
                for yy in (y_lo, y_hi):
                    if yy <= bottom + 1:
                        c.line(xb - cap, yy, xb + cap, yy, col, width=1)
        if s["style"] in ("line", "both"):
            for i in range(len(x) - 1):
                if ok[i] and ok[i + 1]:
                    c.line(x[i], y[i], x[i + 1], y[i + 1], col, width=2)
            if s["style"] == "line":
                # a point with no finite neighbour has no segment: still show it
                for i in np.nonzero(ok)[0]:
                    if not ((i > 0 and ok[i - 1]) or (i + 1 < len(x) and ok[i + 1])):
                        c.marker(x[i], y[i], "square", col, r=2)
        if s["style"] in ("points", "both"):
            for i in np.nonzero(ok)[0]:
                c.marker(x[i], y[i], s["marker"], col, r=marker_r)
    if point_labels:
        for s in series:
            if s["labels"]:
                x, y = ax.to_px(s["x"], s["y"])
                dark = tuple(0.6 * v for v in s["color"])
                for i in np.nonzero(s["ok"])[0]:
                    if s["labels"][i]:
                        tw, th = _text_size(s["labels"][i], fs)
                        if x[i] + marker_r + 3 + tw <= right:
                            tx, ha = x[i] + marker_r + 3, "l"
                        else:
                            tx, ha = x[i] - marker_r - 3, "r"
                        if y[i] - marker_r - 1 - th >= top:
                            ty, va = y[i] - marker_r - 1, "b"
                        else:
                            ty, va = y[i] + marker_r + 1, "t"
                        c.text(tx, ty, s["labels"][i], dark, fs, ha + va)

    # ----- frame on top of the data
    c.clip = (0, 0, W, H)
    for (xa, ya, xb, yb) in ((left, top, right, top), (left, bottom, right, bottom),
                             (left, top, left, bottom), (right, top, right, bottom)):
        c.line(xa, ya, xb, yb, _FRAME, width=1)

    # ----- legend
    if legend and any(s["label"] for s in series):
        ax.legend_box = _draw_legend(c, ax, series, fs, markers, marker_r)
    return c.img, ax


def _fit(text, width, scale):
    text = str(text)
    n = max(1, (width // scale + 1) // 6)
    return text if len(text) <= n else text[:max(1, n - 3)] + "..."


def _draw_pareto(c, ax, series):
    pts = []
    for s in series:
        ok = s["ok"]
        pts += list(zip(s["x"][ok], s["y"][ok]))
    pts.sort()
    front, best = [], math.inf
    for x, y in pts:
        if y < best:
            front.append((x, y))
            best = y
    if len(front) < 2:
        return
    for (xa, ya), (xb, yb) in zip(front[:-1], front[1:]):
        # staircase: the region dominated by the front
        pa, pb = ax.to_px([xa, xb], [ya, yb])
        c.line(pa[0], pb[0], pa[1], pb[0], (0.55, 0.55, 0.55), width=1, dash=(4, 3))
        c.line(pa[1], pb[0], pa[1], pb[1], (0.55, 0.55, 0.55), width=1, dash=(4, 3))


def _draw_legend(c, ax, series, fs, markers, marker_r):
    left, top, right, bottom = ax.box
    entries = [s for s in series if s["label"]]
    sample = 26 * fs
    row_h = max(_GH * fs, 2 * marker_r + 1) + 4 * fs
    labels = [_fit(s["label"], (right - left) // 2, fs) for s in entries]
    text_w = max(_text_size(t, fs)[0] for t in labels)
    bw = 6 * fs + sample + 6 * fs + text_w + 6 * fs
    bh = 4 * fs + row_h * len(entries) + 2 * fs
    inset = 6 * fs
    if bw > right - left - 2 * inset or bh > bottom - top - 2 * inset:
        return None
    # the corner that hides the fewest data points (and line samples)
    px, py = [], []
    for s in series:
        ok = s["ok"]
        x, y = ax.to_px(s["x"][ok], s["y"][ok])
        px.append(x), py.append(y)
        if s["style"] != "points" and x.size > 1:
            t = np.linspace(0, 1, 9)[1:-1, None]
            px.append((x[:-1] + t * (x[1:] - x[:-1])).reshape(-1))
            py.append((y[:-1] + t * (y[1:] - y[:-1])).reshape(-1))
    px, py = np.concatenate(px), np.concatenate(py)
    corners = [(right - inset - bw, top + inset), (left + inset, top + inset),
               (right - inset - bw, bottom - inset - bh), (left + inset, bottom - inset - bh)]
    hits = [np.count_nonzero((px >= x0 - 4) & (px <= x0 + bw + 4) & (py >= y0 - 4) & (py <= y0 + bh + 4))
            for x0, y0 in corners]
    x0, y0 = corners[int(np.argmin(hits))]
    c.fill_rect(x0, y0, x0 + bw, y0 + bh, _BG)
    for (xa, ya, xb, yb) in ((x0, y0, x0 + bw, y0), (x0, y0 + bh, x0 + bw, y0 + bh),
                             (x0, y0, x0, y0 + bh), (x0 + bw, y0, x0 + bw, y0 + bh)):
        c.line(xa, ya, xb, yb, (0.6, 0.6, 0.6), width=1)
    for k, (s, lab) in enumerate(zip(entries, labels)):
        cy = y0 + 4 * fs + k * row_h + row_h // 2
        sx0, sx1 = x0 + 6 * fs, x0 + 6 * fs + sample
        if s["style"] in ("line", "both"):
            c.line(sx0, cy, sx1, cy, s["color"], width=2)
        if s["style"] in ("points", "both"):
            c.marker((sx0 + sx1) / 2, cy, s["marker"], s["color"], r=marker_r)
        c.text(sx1 + 6 * fs, cy, lab, _FG, fs, "lm")
    return (x0, y0, x0 + bw, y0 + bh)


def _finish(img, ax, path, return_axes):
    if path is not None:
        from .io.imageio import write_png
        write_png(path, img)
    return (img, ax) if return_axes else img


def line_chart(series, title="", xlabel="", ylabel="", path=None, size=(800, 480), xlog=False, ylog=False,
               markers=True, error_bars=None, legend=True, xlim=None, ylim=None, return_axes=False):
    """Draw a line chart; returns an (H, W, 3) float image in [0, 1] (``size = (W, H)``).

    ``series``: a list of dicts ``{"label": str, "x": [...], "y": [...],
    "yerr": [...] (optional, symmetric vertical error bars), "color": '#rrggbb'
    or RGB (optional, default from :data:`PALETTE`), "style": "line" | "points"
    | "both" (default "both" when ``markers`` else "line"), "marker": one of
    :data:`MARKERS` (optional)}``.  ``error_bars``: None draws them for the
    series that give ``yerr`` (thinned to about 36 per series, staggered
    between series, when there are more points), "all" draws every one,
    False none.  ``xlim``/``ylim``: optional
    (low, high) to fix a range.  ``path``: also write a PNG there.
    ``return_axes``: return ``(image, Axes)``.

    Raises :class:`QNetError` (one sentence) for no series, mismatched x/y,
    non-numeric data, a bad style or colour, or nothing finite to plot.
    """
    s = _check_series(series, "both" if markers else "line", "line chart")
    img, ax = _draw_chart(s, title, xlabel, ylabel, size, xlog, ylog, bool(markers), error_bars, legend,
                          point_labels=False, pareto=False, xlim=xlim, ylim=ylim, marker_r=3,
                          what="line chart")
    return _finish(img, ax, path, return_axes)


def scatter_chart(series, title="", xlabel="", ylabel="", path=None, size=(800, 480), xlog=True, ylog=True,
                  point_labels=True, pareto=False, legend=True, xlim=None, ylim=None, return_axes=False):
    """Draw a scatter chart (e.g. a Pareto plot of time vs error); same return as :func:`line_chart`.

    ``series``: dicts ``{"label", "x", "y", "labels": [str per point]
    (optional text beside each point), "color", "marker", "yerr"
    (optional)}``.  Log axes by default; points with values <= 0 on a log axis
    are skipped like NaN.  ``pareto=True`` draws the lower-left (minimise both)
    Pareto front over all series as a dashed staircase.
    """
    s = _check_series(series, "points", "scatter chart")
    img, ax = _draw_chart(s, title, xlabel, ylabel, size, xlog, ylog, True, None, legend,
                          point_labels=point_labels, pareto=pareto, xlim=xlim, ylim=ylim, marker_r=4,
                          what="scatter chart")
    return _finish(img, ax, path, return_axes)


def colorbar(height, vmin, vmax, label="", cmap="viridis", width=None, ticks=5):
    """A vertical colour bar panel (H, w, 3) to put beside a heat map of height ``height``.

    Top is ``vmax``, bottom ``vmin``; ``ticks`` labelled values; ``label`` is
    written vertically.  Uses :func:`qnet_addon.metrics.colormap`.
    """
    from .metrics import colormap
    h = int(height)
    fs = 1 if h < 500 else 2
    if h < 40:
        raise QNetError(f"A colour bar needs at least 40 pixels of height, got {h}.")
    vmin, vmax = float(vmin), float(vmax)
    if not (math.isfinite(vmin) and math.isfinite(vmax) and vmax > vmin):
        raise QNetError(f"Colour bar range [{vmin!r}, {vmax!r}] must be finite with vmin < vmax.")
    tv = nice_ticks(vmin, vmax, ticks)
    labs = _fmt_linear(tv)
    tw = max((_text_size(t, fs)[0] for t in labs), default=0)
    bar_w = 14 * fs
    pad = 4 * fs
    w = width or (pad + bar_w + 4 * fs + tw + pad + (_GH * fs + pad if label else 0))
    c = _Canvas(int(w), h)
    y0, y1 = pad + _GH * fs // 2, h - 1 - pad - _GH * fs // 2
    vals = vmax - (np.arange(y0, y1 + 1) - y0) / max(1, y1 - y0) * (vmax - vmin)
    c.img[y0:y1 + 1, pad:pad + bar_w] = colormap(vals, vmin, vmax, cmap)[:, None, :]
    for v, lab in zip(tv, labs):
        y = y1 - (v - vmin) / (vmax - vmin) * (y1 - y0)
        c.line(pad + bar_w, y, pad + bar_w + 3 * fs, y, _FG, width=1)
        c.text(pad + bar_w + 4 * fs, y, lab, _FG, fs, "lm")
    if label:
        c.text(w - pad - _GH * fs, h / 2, _fit(label, h - 2 * pad, fs), _FG, fs, "lm", rotate=True)
    return c.img


def image_row(images, captions=(), title="", footer="", gap=8, scale=2):
    """Images side by side on white, one caption above each, a title above all and a footer below:
    an (H, W, 3) image in [0, 1] (e.g. DDA | Q-Net | error map, with their colour bars).

    ``images``: (h, w, 3) arrays in [0, 1] of any heights (top-aligned); ``captions``: one text per
    image ("" for none), centred over it and cut to its width; text in the built-in font at ``scale``."""
    imgs = [np.clip(np.asarray(a, dtype=np.float64), 0.0, 1.0) for a in images]
    if not imgs or any(a.ndim != 3 or a.shape[2] != 3 or min(a.shape[:2]) < 1 for a in imgs):
        raise QNetError("image_row needs one or more (H, W, 3) images.")
    caps = list(captions) + [""] * (len(imgs) - len(captions))
    line = _GH * scale + 2 * gap
    w = gap + sum(a.shape[1] + gap for a in imgs)
    top = (line if title else gap) + (line if any(caps) else 0)
    h = top + max(a.shape[0] for a in imgs) + (line if footer else gap)
    c = _Canvas(w, h)
    if title:
        c.text(gap, gap, _fit(title, w - 2 * gap, scale), _FG, scale, "lt")
    x = gap
    for a, cap in zip(imgs, caps):
        c.img[top:top + a.shape[0], x:x + a.shape[1]] = a
        if cap:
            c.text(x + a.shape[1] / 2, top - gap, _fit(cap, a.shape[1], scale), _FG, scale, "cb")
        x += a.shape[1] + gap
    if footer:
        c.text(gap, h - gap, _fit(footer, w - 2 * gap, scale), _FG, scale, "lb")
    return c.img
