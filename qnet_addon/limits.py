"""Sizes a user can type, checked against the memory they need before anything is allocated.

Every image size (the CLI's ``--resolution`` and ``--percentage``, a camera JSON, the
render operators' width and height, :func:`qnet_addon.pool.render`) goes through
:func:`check_image_size`: at most :data:`MAX_IMAGE_SIDE` pixels a side, and no more
bytes than this machine has available (``/proc/meminfo``'s MemAvailable, or the free
space of ``/dev/shm`` for the pool's shared image).  The fit checks its network size
the same way (:func:`check_memory`).  Each refusal is one sentence that names the size,
what it needs and the limit.
"""
from __future__ import annotations

import os

from .errors import QNetError

#: The largest image side rendered (pixels); Blender itself stops at 65536.
MAX_IMAGE_SIDE = 16384
#: Share of the available memory one job may plan to use.
MEMORY_SHARE = 0.8


def gib(n) -> str:
    """``n`` bytes in words: "3.2 GiB", "512 MiB"."""
    n = float(n)
    if n >= 1 << 40:
        return f"{n / (1 << 40):,.0f} TiB"
    if n >= 1 << 30:
        return f"{n / (1 << 30):.1f} GiB"
    return f"{max(n, 0) / (1 << 20):.0f} MiB"


def available_memory():
    """Bytes of memory available to a new allocation here, or None when unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, OSError, ValueError):
        return None


def shared_memory_free(path="/dev/shm"):
    """Free bytes of the shared-memory file system (where the pool's images live), or None."""
    try:
        st = os.statvfs(path)
    except (AttributeError, OSError):
        return None
    return int(st.f_bavail) * int(st.f_frsize)


def check_memory(need, what, advice, error=QNetError, available=None, where="memory"):
    """Raise ``error`` when ``need`` bytes are more than :data:`MEMORY_SHARE` of what is available.

    ``what`` names the size ("The 20000x20000 image"); ``advice`` says what to do."""
    avail = available_memory() if available is None else available
    if avail is None:
        return
    limit = int(avail * MEMORY_SHARE)
    if need > limit:
        raise error(f"{what} needs about {gib(need)} of {where}, more than the {gib(limit)} this machine can "
                    f"spare ({gib(avail)} available); {advice}.")


def check_image_size(width, height, bytes_per_pixel, advice="render at a lower resolution", error=QNetError,
                     available=None):
    """One sentence unless a ``width`` x ``height`` image is at most :data:`MAX_IMAGE_SIDE` a side and its
    ``bytes_per_pixel`` (every array the render makes per pixel) fit in the available memory."""
    w, h = int(width), int(height)
    if w < 1 or h < 1:
        raise error(f"The render resolution is {w}x{h}; use at least 1x1 pixels.")
    if max(w, h) > MAX_IMAGE_SIDE:
        raise error(f"The render resolution {w}x{h} is larger than {MAX_IMAGE_SIDE} pixels a side, the most "
                    f"this renders; {advice}.")
    check_memory(w * h * bytes_per_pixel, f"The {w}x{h} image", advice, error, available)


def override_size(scene_size, width=0, height=0, error=QNetError):
    """The image size of a render asked for ``width`` x ``height`` pixels (0: not given) of a scene whose
    own size is ``scene_size``: both 0, the scene's; one given, the other follows the scene's aspect
    ratio; a negative or oversized side is one sentence (never clamped)."""
    sw, sh = (max(1, int(v)) for v in scene_size)
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v) or v < 0:
            raise error(f"The image {name} is {v!r}; give a whole number of pixels (0: the scene's size).")
    w, h = int(width), int(height)
    if w == 0 and h == 0:
        w, h = sw, sh
    elif h == 0:
        h = max(1, round(sh * w / sw))
    elif w == 0:
        w = max(1, round(sw * h / sh))
    if max(w, h) > MAX_IMAGE_SIDE:
        raise error(f"The image size {w}x{h} is larger than {MAX_IMAGE_SIDE} pixels a side, the most this "
                    "renders; give a smaller width and height.")
    return w, h
