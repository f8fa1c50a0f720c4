"""Small, dependency-free image writers: float OpenEXR (uncompressed) and 8-bit PNG.

Row 0 of every array is the TOP of the image a user sees, which is also
OpenEXR's and PNG's first scanline.  Writes are atomic.
"""
from __future__ import annotations

import struct
import zlib

import numpy as np

from ..errors import QNetError
from .volume import atomic_write


def _attr(name, type_name, payload):
    return name.encode() + b"\0" + type_name.encode() + b"\0" + struct.pack("<i", len(payload)) + payload


def exr_bytes(channels):
    """Encode ``{name: (H, W) array}`` as a single-part scanline OpenEXR, FLOAT pixels, no compression."""
    if not channels:
        raise QNetError("An EXR needs at least one channel.")
    names = sorted(channels)
    arrays = [np.ascontiguousarray(np.asarray(channels[n], dtype="<f4")) for n in names]
    h, w = arrays[0].shape
    if h < 1 or w < 1 or any(a.shape != (h, w) for a in arrays):
        raise QNetError(f"EXR channels must share one non-empty (H, W) shape, got {[a.shape for a in arrays]}.")
    chlist = b"".join(n.encode() + b"\0" + struct.pack("<iB3xii", 2, 0, 1, 1) for n in names) + b"\0"
    box = struct.pack("<iiii", 0, 0, w - 1, h - 1)
    header = (b"\x76\x2f\x31\x01" + struct.pack("<i", 2)
              + _attr("channels", "chlist", chlist)
              + _attr("compression", "compression", b"\0")
              + _attr("dataWindow", "box2i", box)
              + _attr("displayWindow", "box2i", box)
              + _attr("lineOrder", "lineOrder", b"\0")
              + _attr("pixelAspectRatio", "float", struct.pack("<f", 1.0))
              + _attr("screenWindowCenter", "v2f", struct.pack("<ff", 0.0, 0.0))
              + _attr("screenWindowWidth", "float", struct.pack("<f", 1.0))
              + b"\0")
    line_bytes = 4 * w * len(names)
    block = 8 + line_bytes
    start = len(header) + 8 * h
    offsets = struct.pack(f"<{h}Q", *(start + y * block for y in range(h)))
    rows = np.stack(arrays, axis=1)  # (H, C, W): per scanline, channel after channel
    body = bytearray()
    for y in range(h):
        body += struct.pack("<ii", y, line_bytes)
        body += rows[y].tobytes()
    return header + offsets + bytes(body)


def write_exr(path, channels):
    """Write ``{name: (H, W)}`` (or one (H, W) array, stored as channel ``Y``) to ``path``."""
    if isinstance(channels, np.ndarray):
        channels = {"Y": channels}
    data = exr_bytes(channels)
    atomic_write(path, lambda f: f.write(data))


def png_bytes(image):
    """Encode an (H, W) or (H, W, 3|4) array of floats in [0, 1] (or uint8) as PNG."""
    a = np.asarray(image)
    if a.dtype != np.uint8:
        a = np.clip(np.nan_to_num(a.astype(np.float64)), 0.0, 1.0)
        a = (a * 255.0 + 0.5).astype(np.uint8)
    if a.ndim == 2:
        color_type, ch = 0, 1
    elif a.ndim == 3 and a.shape[2] in (3, 4):
        color_type, ch = (2 if a.shape[2] == 3 else 6), a.shape[2]
    else:
        raise QNetError(f"A PNG needs an (H, W) or (H, W, 3/4) array, got shape {a.shape}.")
    h, w = a.shape[:2]
    if h < 1 or w < 1:
        raise QNetError("A PNG needs at least 1x1 pixels.")
    raw = _filtered_rows(a.reshape(h, w * ch), ch).tobytes()

    def chunk(kind, payload):
        return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, color_type, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def _filtered_rows(rows, bpp):
    """PNG scanlines (H, 1 + W*bpp), each with the filter (None, Sub, Up, Average, Paeth) that
    makes it smallest by the usual heuristic (least sum of |signed bytes|): smooth images such as
    colour-mapped optical depth shrink several times over unfiltered rows."""
    x = rows.astype(np.int16)
    left = np.zeros_like(x)
    left[:, bpp:] = x[:, :-bpp]
    up = np.zeros_like(x)
    up[1:] = x[:-1]
    upleft = np.zeros_like(x)
    upleft[1:, bpp:] = x[:-1, :-bpp]
    p = left + up - upleft
    pa, pb, pc = np.abs(p - left), np.abs(p - up), np.abs(p - upleft)
    paeth = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, upleft))
    cand = np.stack([x, x - left, x - up, x - (left + up) // 2, x - paeth]) & 0xFF     # (5, H, W*bpp)
    cost = np.abs(cand.astype(np.uint8).view(np.int8).astype(np.int32)).sum(axis=2)   # (5, H)
    kind = np.argmin(cost, axis=0)
    best = cand[kind, np.arange(x.shape[0])].astype(np.uint8)
    return np.concatenate([kind.astype(np.uint8)[:, None], best], axis=1)


def write_png(path, image):
    data = png_bytes(image)
    atomic_write(path, lambda f: f.write(data))


def srgb_encode(linear):
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def transmittance_preview(tau):
    """What a user would see: transmittance exp(-tau) of a white background, display-encoded."""
    return srgb_encode(np.exp(-np.asarray(tau, dtype=np.float64)))
