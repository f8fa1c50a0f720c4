"""The Q-Net proxy: sigmoid MLPs over index-space boxes, and its ``.npz`` file.

A :class:`Proxy` stands in for a density grid.  It holds one or more
:class:`Net` bricks; each is a one-hidden-layer sigmoid MLP acting on the
normalised coordinate ``u = 2 (x_idx - lo) / (hi - lo) - 1`` of an axis-aligned
box ``[lo, hi]`` in INDEX coordinates::

    density(x) = y_shift + y_scale * (w2 . sigmoid(W1 u + b1) + b2)   inside [lo, hi]
    density(x) = 0                                                     outside every box

Optical depth along world rays is computed in closed form (see :mod:`.qnet`).

File format (one ``.npz``, no pickle): ``qnet_format`` = "qnet-proxy",
``qnet_format_version`` = 3, ``index_to_world`` (4,4), ``shape`` (3,),
``brick_grid`` (3,) or (0,), per-net packed arrays ``hidden`` (n,) (the unit
counts, in the smallest unsigned integer type that holds the largest),
``W1`` (sum H, 3), ``b1`` / ``w2`` (sum H,), ``b2`` (n,), ``meta_json`` (a JSON
string), and the nets' boxes in one of two layouts (``layout``):

* ``"lattice"``, when every net fills one cell of a rectilinear lattice and
  all nets share their scales (what the fitter writes): ``edges_x``,
  ``edges_y``, ``edges_z`` (the lattice planes, index coordinates),
  ``occupied`` (one bit per lattice cell in C order, ``np.packbits``: the
  cells that hold a net, whose nets the file lists in that order),
  ``y_scale`` / ``y_shift`` (1,);
* ``"boxes"``, any other proxy: ``lo`` / ``hi`` (n, 3), ``y_scale`` /
  ``y_shift`` (n,).

Version 2 files (``hidden`` as int64, and in the lattice layout a ``cell``
(n,) int64 index per net instead of ``occupied``) and version 1 files
(always per-net ``lo``/``hi``/``y_scale``/``y_shift``, no ``layout``) still
load.  :meth:`Proxy.n_floats` counts what the file stores for the nets, in
8-byte words: a float64 is one, the integer arrays count their bytes / 8.
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import math
import os
from dataclasses import dataclass, field

import numpy as np

from .._version import __version__
from ..errors import ProxyError, QNetError
from ..io.volume import atomic_write
from .closed_form import sigmoid

FORMAT_MARKER = "qnet-proxy"
FORMAT_VERSION = 3
READ_VERSIONS = (1, 2, 3)
_ARRAY_KEYS_V1 = ("index_to_world", "shape", "brick_grid", "hidden", "W1", "b1", "w2",
                  "b2", "lo", "hi", "y_scale", "y_shift", "meta_json")
_ARRAY_KEYS_COMMON = ("index_to_world", "shape", "brick_grid", "hidden", "W1", "b1", "w2", "b2",
                      "y_scale", "y_shift", "meta_json", "layout")
_ARRAY_KEYS_LAYOUT = {"lattice": ("edges_x", "edges_y", "edges_z", "occupied"), "boxes": ("lo", "hi")}
_ARRAY_KEYS_LAYOUT_V2 = {"lattice": ("edges_x", "edges_y", "edges_z", "cell"), "boxes": ("lo", "hi")}
_ARRAY_KEYS = tuple(dict.fromkeys(_ARRAY_KEYS_V1 + _ARRAY_KEYS_COMMON + sum(_ARRAY_KEYS_LAYOUT.values(), ())
                                  + sum(_ARRAY_KEYS_LAYOUT_V2.values(), ())))


def units_dtype(largest):
    """The unsigned integer type a file stores the nets' unit counts in: the smallest that holds ``largest``."""
    for t in (np.uint8, np.uint16, np.uint32):
        if largest <= np.iinfo(t).max:
            return np.dtype(t)
    return np.dtype(np.uint64)


def layout_words(nets, largest, cells=None):
    """8-byte words of a file's integer layout arrays: the ``nets`` unit counts (in
    :func:`units_dtype` of ``largest``) and, in the lattice layout, one bit for each of
    ``cells`` lattice cells.  (The fitter's float accounting uses the same count.)"""
    words = _ceil_div(int(nets) * units_dtype(largest).itemsize, 8)
    if cells is not None:
        words += _ceil_div(_ceil_div(int(cells), 8), 8)
    return words


def nets_words(hidden):
    """8-byte words a file stores for nets of these unit counts: their 5H + 1 weights each
    (W1, b1, w2, b2) and their unit counts (:func:`layout_words`), not their boxes."""
    hidden = [int(h) for h in hidden]
    if not hidden:
        return 0
    return sum(5 * h + 1 for h in hidden) + layout_words(len(hidden), max(hidden))


def _ceil_div(a, b):
    return -(-a // b)


# Rays x hidden units processed at once (bounds temporaries to ~ a few MB each).
_CHUNK_ELEMENTS = 1 << 20

#: How far (in voxels of the model) a volume's index-to-world placement may differ from the model's and
#: still be the volume the model was fitted to (see :meth:`Proxy.check_matches`).
PLACEMENT_TOLERANCE = 1e-9


def density_fingerprint(density) -> str:
    """A short hash of a density grid (shape and float32 values): the model's record of what it was
    fitted to, for :meth:`Proxy.check_matches`."""
    a = np.ascontiguousarray(np.asarray(density, dtype=np.float32))
    h = hashlib.sha1(repr(a.shape).encode())
    h.update(a.tobytes())
    return h.hexdigest()[:16]


def _grid(shape):
    return "×".join(str(int(v)) for v in shape)


def _describe(meta, frame):
    """What a volume or a model's meta says it is, in words: "frame 38 of 'Domain'", "'v.npz'"."""
    name = meta.get("domain") or (os.path.basename(str(meta["source"])) if meta.get("source") else None)
    what = f"'{name}'" if name else "a volume with no name"
    return what if frame is None else f"frame {int(frame)} of {what}"


@dataclass
class Net:
    """One sigmoid MLP over the index-space box ``[lo, hi]``."""

    #: Attribute assignments on any Net so far (not a field): lets caches of packed nets (the
    #: compiled kernel's) notice new weights in O(1) per net instead of comparing every array.
    _edits = 0

    W1: np.ndarray
    b1: np.ndarray
    w2: np.ndarray
    b2: float
    lo: np.ndarray
    hi: np.ndarray
    y_scale: float = 1.0
    y_shift: float = 0.0

    def __setattr__(self, name, value):
        object.__setattr__(self, name, value)
        Net._edits += 1

    def __post_init__(self):
        # Checked and converted once, then set without the edit count (the dataclass __init__
        # counted these fields already): a fit's 31,292 nets took 3.2 s here, most of it in
        # np.all's wrapper and the counting __setattr__, past the fit's budget.
        W1 = np.ascontiguousarray(self.W1, dtype=np.float64)
        if W1.ndim != 2 or W1.shape[1] != 3:
            raise ProxyError(f"A net's W1 must have shape (H, 3), got {W1.shape}.")
        h = W1.shape[0]
        b1 = np.ascontiguousarray(self.b1, dtype=np.float64).reshape(-1)
        w2 = np.ascontiguousarray(self.w2, dtype=np.float64).reshape(-1)
        if b1.shape != (h,) or w2.shape != (h,):
            raise ProxyError(f"A net with {h} hidden units needs b1 and w2 of shape ({h},), got {b1.shape} and {w2.shape}.")
        b2, y_scale, y_shift = float(self.b2), float(self.y_scale), float(self.y_shift)
        lo = np.array(self.lo, dtype=np.float64).reshape(3)
        hi = np.array(self.hi, dtype=np.float64).reshape(3)
        if not ((hi > lo).all() and np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise ProxyError(f"A net's box must satisfy lo < hi on every axis, got lo={lo.tolist()} hi={hi.tolist()}.")
        if not (np.isfinite(W1).all() and np.isfinite(b1).all() and np.isfinite(w2).all()
                and math.isfinite(b2) and math.isfinite(y_scale) and math.isfinite(y_shift)):
            raise ProxyError("A net has NaN or infinite weights; retrain it (lower the learning rate).")
        for name, value in (("W1", W1), ("b1", b1), ("w2", w2), ("b2", b2), ("lo", lo), ("hi", hi),
                            ("y_scale", y_scale), ("y_shift", y_shift)):
            object.__setattr__(self, name, value)

    @property
    def hidden(self) -> int:
        return int(self.W1.shape[0])

    def n_floats(self) -> int:
        """Numbers a net stores on its own (the "boxes" layout): W1 (3H) + b1 (H)
        + w2 (H) + b2 (1) + box (6) + y_scale, y_shift (2).  In a proxy whose
        nets fill a lattice the box and scales are shared: see Proxy.n_floats."""
        return 5 * self.hidden + 1 + 6 + 2

    def to_unit(self, points_index):
        """Index coordinates -> the net's normalised input u in [-1, 1]^3."""
        return (np.asarray(points_index, dtype=np.float64) - self.lo) * (2.0 / (self.hi - self.lo)) - 1.0

    def raw(self, u):
        """The network output on normalised coordinates (no box mask): (N,3) -> (N,)."""
        u = np.asarray(u, dtype=np.float64)
        out = np.empty(u.shape[0])
        step = max(1, _CHUNK_ELEMENTS // max(1, self.hidden))
        for s in range(0, u.shape[0], step):
            z = u[s:s + step] @ self.W1.T
            z += self.b1
            out[s:s + step] = sigmoid(z) @ self.w2
        out += self.b2
        return self.y_shift + self.y_scale * out

    def contains(self, points_index, closed_hi=True):
        """lo <= x <= hi per axis; where ``closed_hi`` (bool or (3,) bools) is
        False the upper face is open (x < hi), so that bricks sharing a face
        own each point exactly once."""
        p = np.asarray(points_index, dtype=np.float64)
        closed = np.broadcast_to(np.asarray(closed_hi, dtype=bool), (3,))
        upper = np.where(closed, p <= self.hi, p < self.hi)
        return np.all((p >= self.lo) & upper, axis=-1)


class _NpzWritable:
    """``save`` / ``to_bytes`` of a model whose ``_arrays()`` is its ``.npz``."""

    def save(self, path):
        """Write the model as one ``.npz`` (atomic: temp file + rename)."""
        arrays = self._arrays()

        def write(f):
            np.savez(f, **arrays)
        atomic_write(path, write)

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        np.savez(buf, **self._arrays())
        return buf.getvalue()


_CACHES = ("_kernel_pack", "_floats_memo", "_torch_cache", "_torch_lattice")   # kept on a Proxy, computed from its nets


@dataclass
class Proxy(_NpzWritable):
    """A Q-Net proxy of a volume: bricks of sigmoid MLPs in index space."""

    index_to_world: np.ndarray
    shape: tuple
    nets: list
    brick_grid: tuple | None = None
    meta: dict = field(default_factory=dict)

    def nets_key(self):
        """What a value computed from the nets depends on (the kernel's packed arrays, the float
        count): the nets by identity and the count of attribute assignments on any Net (a new net,
        a reordered list or a new weight array change it)."""
        return tuple(map(id, self.nets)), Net._edits

    def __getstate__(self):
        # pickled (to render workers) without the caches kept on it (_CACHES: the kernel's pack, the
        # float count, the torch twin's tensors, maybe on a GPU): they are keyed by object identities
        # of this process, and a pack is as big as the weights
        return {k: v for k, v in self.__dict__.items() if k not in _CACHES}

    def __post_init__(self):
        m = np.asarray(self.index_to_world, dtype=np.float64)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)) or not np.allclose(m[3], [0, 0, 0, 1]):
            raise ProxyError("A proxy's index_to_world must be a finite affine 4x4 matrix with last row (0, 0, 0, 1).")
        if abs(np.linalg.det(m[:3, :3])) < 1e-300:
            raise ProxyError("A proxy's index_to_world is singular; give every axis a non-zero voxel size.")
        self.index_to_world = m
        self.shape = tuple(int(v) for v in self.shape)
        if len(self.shape) != 3:
            raise ProxyError(f"A proxy's shape must be (nx, ny, nz), got {self.shape}.")
        self.nets = list(self.nets)
        if not self.nets or not all(isinstance(n, Net) for n in self.nets):
            raise ProxyError("A proxy needs at least one Net.")
        if self.brick_grid is not None:
            self.brick_grid = tuple(int(v) for v in self.brick_grid)
            # Empty bricks are stored as nothing: at most one net per brick.
            if len(self.brick_grid) != 3 or min(self.brick_grid) < 1 or int(np.prod(self.brick_grid)) < len(self.nets):
                raise ProxyError(f"brick_grid {self.brick_grid} does not match the {len(self.nets)} nets of the proxy.")
        # meta is kept JSON-pure (tuples -> lists, numpy scalars -> Python) so
        # that a saved and re-loaded proxy has an equal meta.
        try:
            self.meta = json.loads(json.dumps(dict(self.meta or {}), sort_keys=True, default=_json_default))
        except (TypeError, ValueError) as exc:
            raise ProxyError(f"A proxy's meta must be JSON-serialisable ({exc}); store plain numbers, strings and lists.") from None
        self._w2i = np.linalg.inv(m)

    # ------------------------------------------------------------------ info
    @property
    def world_to_index(self):
        return self._w2i

    def bounds_index(self):
        """The union box of all nets' boxes, in index coordinates."""
        lo = np.min([n.lo for n in self.nets], axis=0)
        hi = np.max([n.hi for n in self.nets], axis=0)
        return lo, hi

    def closed_hi(self, net):
        """Per axis: is this net's upper face closed?  Only where it lies on the
        proxy's outer boundary; faces shared with a neighbouring brick are open."""
        return np.asarray(net.hi >= self.bounds_index()[1])

    def lattice(self):
        """The rectilinear lattice the nets fill one cell each, with one shared
        y_scale / y_shift: ``(edges (3 arrays), cell (n,) C-order indices)``,
        or None where the nets are not laid out that way (see the file format)."""
        nets = self.nets
        if any(n.y_scale != nets[0].y_scale or n.y_shift != nets[0].y_shift for n in nets):
            return None
        lo = np.array([n.lo for n in nets])
        hi = np.array([n.hi for n in nets])
        edges, idx = [], []
        for a in range(3):
            e = np.unique(np.concatenate([lo[:, a], hi[:, a]]))
            i = np.searchsorted(e, lo[:, a])
            if not (np.array_equal(e[i], lo[:, a]) and np.all(i + 1 < len(e))
                    and np.array_equal(e[np.minimum(i + 1, len(e) - 1)], hi[:, a])):
                return None               # a box spans more than one lattice cell
            edges.append(e)
            idx.append(i)
        cell = np.ravel_multi_index(idx, tuple(len(e) - 1 for e in edges))
        if len(np.unique(cell)) != len(nets):
            return None                   # two nets in one cell
        return edges, cell.astype(np.int64)

    def n_floats(self) -> int:
        """What the file stores for the nets, in 8-byte words (see the file
        format): per net 5H + 1 weights; the unit counts (one byte each while
        no net has more than 255 units); and the boxes: in the lattice layout
        one bit per lattice cell, the lattice planes and the two shared
        scales, otherwise 6 box bounds and 2 scales per net."""
        key = self.nets_key()
        memo = getattr(self, "_floats_memo", None)
        if memo is not None and memo[0] == key:
            return memo[1]        # every render reports it: 73 ms per frame for 40,905 nets, uncached
        n = self._count_floats()
        self._floats_memo = (key, n)
        return n

    def _count_floats(self) -> int:
        nets = nets_words(n.hidden for n in self.nets)
        lat = self.lattice()
        if lat is None:
            return nets + 8 * len(self.nets)
        cells = int(np.prod([len(e) - 1 for e in lat[0]]))
        return nets + layout_words(0, 0, cells) + int(sum(len(e) for e in lat[0])) + 2

    def check_matches(self, volume, frame=None):
        """Raise :class:`ProxyError` unless this proxy stands for ``volume`` (of ``frame``).

        The one rule, for the CLI and for Blender alike: the same grid shape,
        the same index-to-world placement (every voxel of the volume on the
        model's voxel to within ``PLACEMENT_TOLERANCE`` of a voxel), and the
        same frame wherever both the model's meta and the caller know one
        (``frame``, else ``volume.meta["frame"]``), and the same densities where the
        model recorded them (``meta["density_fingerprint"]``, set by every fit,
        since a volume ``.npz`` carries no frame).  The domain's *name* is not
        compared: a renamed or duplicated domain keeps its model; the message
        names both so the user sees which is which.
        """
        here_frame = frame if frame is not None else volume.meta.get("frame")
        fitted_frame = self.meta.get("frame")
        theirs = f"{_describe(self.meta, fitted_frame)} (grid {_grid(self.shape)})"
        here = _describe(volume.meta, here_frame)
        if fitted_frame is not None and here_frame is not None and int(fitted_frame) != int(here_frame):
            raise ProxyError(f"The model was fitted to {theirs}; this is {here} — fit again for this frame, "
                             f"or render frame {int(fitted_frame)}.")
        if tuple(self.shape) != tuple(volume.density.shape):
            raise ProxyError(f"The model was fitted to {theirs}, but {here} is a {_grid(volume.density.shape)} grid "
                             "— fit again for this volume (its resolution, bake or smoke extent differs).")
        in_model_voxels = self._w2i @ np.asarray(volume.index_to_world, dtype=np.float64)
        if not np.allclose(in_model_voxels, np.eye(4), rtol=0.0, atol=PLACEMENT_TOLERANCE):
            raise ProxyError(f"The model was fitted to {theirs} placed elsewhere; {here} has been moved, rotated "
                             "or scaled since — fit again for this volume, or put the domain back.")
        known = self.meta.get("density_fingerprint")
        if known and known != density_fingerprint(volume.density):
            raise ProxyError(f"The model was fitted to {theirs}, but {here} holds other densities (another frame "
                             "or bake of the same grid) — fit again for this volume, or render the one it was "
                             "fitted to.")

    @property
    def hidden(self):
        return [n.hidden for n in self.nets]

    # -------------------------------------------------------------- density
    def density_index(self, points_index) -> np.ndarray:
        """Density at index-space points (..., 3) -> (...); 0 outside every box.

        Boxes are closed on the proxy's outer boundary; a point on a face shared
        by two bricks belongs to the brick above it (half-open [lo, hi))."""
        p = np.asarray(points_index, dtype=np.float64)
        if p.shape[-1] != 3:
            raise ProxyError(f"Points must have a last axis of size 3, got shape {p.shape}.")
        flat = p.reshape(-1, 3)
        out = np.zeros(flat.shape[0])
        todo = np.ones(flat.shape[0], dtype=bool)
        for net in self.nets:
            sel = np.flatnonzero(todo & net.contains(flat, self.closed_hi(net)))
            if sel.size:
                out[sel] = net.raw(net.to_unit(flat[sel]))
                todo[sel] = False
        return out.reshape(p.shape[:-1])

    def density(self, points_world) -> np.ndarray:
        """Density at world-space points (..., 3) -> (...); 0 outside every box."""
        p = np.asarray(points_world, dtype=np.float64)
        if p.shape[-1] != 3:
            raise ProxyError(f"Points must have a last axis of size 3, got shape {p.shape}.")
        m = self._w2i
        return self.density_index(p @ m[:3, :3].T + m[:3, 3])

    # ------------------------------------------------------- closed forms
    def optical_depth(self, origins, directions, density_multiplier=1.0, backend="numpy", device=None,
                      dtype=None, t_min=None, t_max=None) -> np.ndarray:
        """Optical depth tau = integral of density ds (world units) along
        ``origins + t * directions`` for t >= 0, in closed form.

        ``origins``/``directions``: (..., 3) world space, any direction length
        (broadcast against each other).  Returns float64 (...).
        ``t_min``/``t_max`` (broadcast to the rays, in units of t like
        ``march``) clip the range further.  ``backend="torch"`` runs the same
        math batched in torch (``device`` e.g. "cuda"; ``dtype`` torch.float32
        or torch.float64, default float64).  ``backend="numba"`` runs the
        compiled kernel (:mod:`.kernel_numba`, one pass per ray over the bricks
        it crosses); ``None`` picks it when numba is available, else NumPy.
        """
        # As march: a NaN or infinite ray, or multiplier, is an error, not a tau of 0.  (A NaN clip value is
        # the kernels' own documented case, tests/test_qnet_kernel.py; the registry's integrate refuses it.)
        from ..linalg import as_rays, density_multiplier_value
        as_rays(origins, directions)
        density_multiplier = density_multiplier_value(density_multiplier)
        if backend is None:
            from .kernel_numba import available
            backend = "numba" if available() else "numpy"
        if backend == "numba":
            from .kernel_numba import available, proxy_optical_depth_numba
            if not available():
                raise ProxyError("The 'numba' optical-depth backend needs numba, which does not import here; "
                                 "install numba or use backend='numpy'.")
            return proxy_optical_depth_numba(self, origins, directions, density_multiplier, t_min=t_min, t_max=t_max)
        if backend == "numpy":
            from .closed_form import proxy_optical_depth
            return proxy_optical_depth(self, origins, directions, density_multiplier, t_min=t_min, t_max=t_max)
        if backend == "torch":
            from .torch_twin import proxy_optical_depth_torch
            return proxy_optical_depth_torch(self, origins, directions, density_multiplier,
                                             device=device, dtype=dtype, t_min=t_min, t_max=t_max)
        raise ProxyError(f"Unknown optical-depth backend {backend!r}; use 'numpy', 'numba' or 'torch'.")

    def total_mass(self) -> float:
        """Exact integral of the density over all boxes, in world units (volume x density)."""
        from .closed_form import proxy_total_mass
        return proxy_total_mass(self)

    def cell_averages(self, shape=None) -> np.ndarray:
        """Exact averages of the density over voxel cells [i-0.5, i+0.5]^3 of
        a grid of ``shape`` (default: the source shape) in index coordinates."""
        from .closed_form import proxy_cell_averages
        return proxy_cell_averages(self, self.shape if shape is None else shape)

    # ------------------------------------------------------------------ I/O
    def _arrays(self):
        nets = self.nets
        lat = self.lattice()
        if lat is not None:
            edges, cell = lat
            order = np.argsort(cell, kind="stable")      # the file lists a lattice's nets in cell order
            nets, cell = [nets[i] for i in order], cell[order]
        meta_json = json.dumps(self.meta, sort_keys=True, default=_json_default)
        hidden = [n.hidden for n in nets]
        out = {
            "qnet_format": np.array(FORMAT_MARKER),
            "qnet_format_version": np.array(FORMAT_VERSION, dtype=np.int64),
            "library_version": np.array(__version__),
            "index_to_world": self.index_to_world,
            "shape": np.array(self.shape, dtype=np.int64),
            "brick_grid": np.array(self.brick_grid if self.brick_grid is not None else [], dtype=np.int64),
            "hidden": np.array(hidden, dtype=units_dtype(max(hidden))),
            "W1": np.concatenate([n.W1 for n in nets], axis=0),
            "b1": np.concatenate([n.b1 for n in nets]),
            "w2": np.concatenate([n.w2 for n in nets]),
            "b2": np.array([n.b2 for n in nets], dtype=np.float64),
            "meta_json": np.array(meta_json),
        }
        if lat is not None:
            occupied = np.zeros(int(np.prod([len(e) - 1 for e in edges])), dtype=bool)
            occupied[cell] = True
            out.update(layout=np.array("lattice"), edges_x=edges[0], edges_y=edges[1], edges_z=edges[2],
                       occupied=np.packbits(occupied),
                       y_scale=np.array([nets[0].y_scale]), y_shift=np.array([nets[0].y_shift]))
        else:
            out.update(layout=np.array("boxes"),
                       lo=np.array([n.lo for n in nets], dtype=np.float64).reshape(-1, 3),
                       hi=np.array([n.hi for n in nets], dtype=np.float64).reshape(-1, 3),
                       y_scale=np.array([n.y_scale for n in nets], dtype=np.float64),
                       y_shift=np.array([n.y_shift for n in nets], dtype=np.float64))
        return out


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


_FIT_HINT = "fit a model first with `python -m qnet_addon fit`."


def load_proxy(path) -> Proxy:
    """Read a proxy ``.npz`` written by :meth:`Proxy.save`.

    Raises :class:`ProxyError` (one sentence) for missing, corrupt, truncated or
    foreign files, and for a proxy sequence (use :func:`load_model`)."""
    model = load_model(path)
    if isinstance(model, ProxySequence):
        name = _model_name(path)
        raise ProxyError(f"{name!r} is a proxy sequence of frames {model.frame_range_text()}; "
                         "pick a frame with ProxySequence.proxy_for(frame) (load it with load_model).")
    return model


def _model_name(path):
    """How messages name ``path`` (a file path or "<stream>"); one sentence for anything else, which never
    quotes the object itself (the bytes of a file would fill the message)."""
    if isinstance(path, io.IOBase):
        return "<stream>"
    if isinstance(path, (bytes, bytearray, memoryview)):
        raw = bytes(path[:4096 + 1])
        if len(raw) <= 4096 and b"\0" not in raw and not raw.startswith(b"PK"):
            return os.fsdecode(raw)
        raise ProxyError(f"The proxy was given as {len(path)} bytes of data, not a file name; pass a path, or "
                         "io.BytesIO(data) for a file's contents.")
    if isinstance(path, (str, os.PathLike)):
        return os.fspath(path)
    raise ProxyError(f"The proxy file is {type(path).__name__ if path is not None else 'None'}; pass the path of "
                     f"a model .npz (or a binary file object); {_FIT_HINT}")


def load_model(path):
    """Read a proxy file: a :class:`Proxy` (format ``qnet-proxy``, version
    FORMAT_VERSION) or a :class:`ProxySequence` (``qnet-proxy-sequence``,
    SEQUENCE_VERSION).  Raises :class:`ProxyError` (one sentence) for missing,
    corrupt, truncated or foreign files."""
    name = _model_name(path)
    if not isinstance(path, io.IOBase) and not os.path.exists(name):
        raise ProxyError(f"Proxy file {name!r} does not exist; {_FIT_HINT}")
    try:
        with contextlib.ExitStack() as stack:
            f = path if isinstance(path, io.IOBase) else stack.enter_context(open(name, "rb"))
            z = np.load(f, allow_pickle=False)
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ProxyError(f"{name!r} is not a Q-Net proxy file (not an .npz archive); {_FIT_HINT}")
            stack.enter_context(z)
            files = set(z.files)
            if "qnet_format" not in files:
                raise ProxyError(f"{name!r} is not a Q-Net proxy file (missing 'qnet_format'); {_FIT_HINT}")
            marker = str(z["qnet_format"][()])
            if marker not in (FORMAT_MARKER, SEQUENCE_MARKER):
                raise ProxyError(f"{name!r} is not a Q-Net proxy file (qnet_format is {marker!r}); {_FIT_HINT}")
            want = READ_VERSIONS if marker == FORMAT_MARKER else SEQUENCE_READ_VERSIONS
            version = int(z["qnet_format_version"][()]) if "qnet_format_version" in files else -1
            if version not in want:
                kind = "Q-Net proxy" if marker == FORMAT_MARKER else "Q-Net proxy sequence"
                vtext = ", ".join(str(v) for v in want[:-1]) + f" and {want[-1]}"
                raise ProxyError(f"{name!r} is a {kind} of format version {version}, but this library "
                                 f"({__version__}) reads versions {vtext}; refit it with `python -m qnet_addon fit`.")
            # a sequence of version v holds proxies in the layout of proxy version v
            if marker == FORMAT_MARKER:
                return _proxy_from_arrays({k: z[k] for k in _ARRAY_KEYS if k in files}, name, version)
            if "frames" not in files or "meta_json" not in files:
                raise ProxyError(f"{name!r} is a damaged Q-Net proxy sequence (missing frames or meta_json); {_FIT_HINT}")
            frames = [int(v) for v in z["frames"].reshape(-1)]
            out = {}
            for fr in frames:
                pre = f"frame{fr}/"
                out[fr] = _proxy_from_arrays({k: z[pre + k] for k in _ARRAY_KEYS if pre + k in files}, name, version)
            meta = json.loads(str(z["meta_json"][()]))
        return ProxySequence(out, meta=meta)
    except ProxyError:
        raise
    except Exception as exc:  # BadZipFile, EOFError, ValueError (pickled object arrays), OSError, JSON ...
        raise ProxyError(f"{name!r} is not a readable Q-Net proxy file ({type(exc).__name__}: {exc}); {_FIT_HINT}") from None


def _proxy_from_arrays(a, name, version=FORMAT_VERSION) -> Proxy:
    """One proxy from its arrays (the keys of Proxy._arrays, or of a version 1 file), checked."""
    layout = "boxes"
    if version >= 2:
        layout = str(a["layout"][()]) if "layout" in a else "?"
        keys = _ARRAY_KEYS_LAYOUT if version >= 3 else _ARRAY_KEYS_LAYOUT_V2
        if layout not in keys:
            raise ProxyError(f"{name!r} is a damaged Q-Net proxy file (unknown box layout {layout!r}); {_FIT_HINT}")
        want = _ARRAY_KEYS_COMMON + keys[layout]
    else:
        want = _ARRAY_KEYS_V1
    missing = [k for k in want if k not in a]
    if missing:
        raise ProxyError(f"{name!r} is a damaged Q-Net proxy file (missing {', '.join(missing)}); {_FIT_HINT}")
    if not np.issubdtype(a["hidden"].dtype, np.integer):
        raise ProxyError(f"{name!r} is a damaged Q-Net proxy file (unit counts are not integers); {_FIT_HINT}")
    hidden = a["hidden"].astype(np.int64).reshape(-1)
    n = hidden.size
    total = int(hidden.sum())
    ok = (n > 0 and np.all(hidden > 0) and a["W1"].shape == (total, 3) and a["b1"].shape == (total,)
          and a["w2"].shape == (total,) and a["b2"].shape == (n,)
          and a["shape"].shape == (3,) and a["brick_grid"].shape in ((0,), (3,)))
    if ok and layout == "boxes":
        ok = (a["lo"].shape == (n, 3) and a["hi"].shape == (n, 3) and a["y_scale"].shape == (n,)
              and a["y_shift"].shape == (n,))
    elif ok:
        edges = [np.asarray(a[k], dtype=np.float64).reshape(-1) for k in ("edges_x", "edges_y", "edges_z")]
        cells = tuple(len(e) - 1 for e in edges)
        if version >= 3:
            cell = _occupied_cells(a["occupied"], int(np.prod(cells)) if min(cells) >= 1 else 0)
            ok = cell is not None
        else:
            cell = a["cell"]
        ok = ok and (a["y_scale"].shape == (1,) and a["y_shift"].shape == (1,) and min(cells) >= 1
                     and cell.shape == (n,) and np.issubdtype(cell.dtype, np.integer)
                     and bool(np.all((cell >= 0) & (cell < int(np.prod(cells)))))
                     and all(bool(np.all(np.diff(e) > 0)) for e in edges))
        if ok:
            ijk = np.unravel_index(cell.astype(np.int64), cells)
            a = dict(a, lo=np.stack([e[i] for e, i in zip(edges, ijk)], axis=1),
                     hi=np.stack([e[i + 1] for e, i in zip(edges, ijk)], axis=1),
                     y_scale=np.repeat(a["y_scale"], n), y_shift=np.repeat(a["y_shift"], n))
    if not ok:
        raise ProxyError(f"{name!r} is a damaged Q-Net proxy file (inconsistent array shapes); {_FIT_HINT}")
    meta = json.loads(str(a["meta_json"][()]))
    if not isinstance(meta, dict):
        raise ProxyError(f"{name!r} is a damaged Q-Net proxy file (metadata is not a JSON object); {_FIT_HINT}")
    nets = []
    offsets = np.concatenate([[0], np.cumsum(hidden)])
    for i in range(n):
        s, e = offsets[i], offsets[i + 1]
        nets.append(Net(W1=a["W1"][s:e], b1=a["b1"][s:e], w2=a["w2"][s:e], b2=a["b2"][i],
                        lo=a["lo"][i], hi=a["hi"][i], y_scale=a["y_scale"][i], y_shift=a["y_shift"][i]))
    brick_grid = tuple(int(v) for v in a["brick_grid"]) if a["brick_grid"].size else None
    return Proxy(index_to_world=a["index_to_world"], shape=tuple(int(v) for v in a["shape"]),
                 nets=nets, brick_grid=brick_grid, meta=meta)


def _occupied_cells(bits, cells):
    """The C-order indices of the set bits of a lattice's ``occupied`` array, or None where it is
    not ``cells`` bits packed by ``np.packbits`` (the wrong length or type, or bits set past the end)."""
    bits = np.asarray(bits)
    if bits.dtype != np.uint8 or bits.shape != (_ceil_div(cells, 8),):
        return None
    flags = np.unpackbits(bits)
    if flags[cells:].any():
        return None
    return np.flatnonzero(flags[:cells]).astype(np.int64)


# ------------------------------------------------------------ sequences
SEQUENCE_MARKER = "qnet-proxy-sequence"
SEQUENCE_VERSION = 3
SEQUENCE_READ_VERSIONS = (1, 2, 3)


class ProxySequence(_NpzWritable):
    """Per-frame proxies of an animated volume, one file.

    Each frame keeps its own proxy (bounds, matrix, bricks, metadata).  File
    format (one ``.npz``, no pickle): ``qnet_format`` = "qnet-proxy-sequence",
    ``qnet_format_version`` = 2, ``frames`` (n,) int64, ``meta_json`` (the
    sequence's JSON metadata), and for each frame F every array of the
    single-proxy format of the same version under the key ``frame{F}/<key>``.
    Version 1 sequences (their frames in the proxy format version 1) and
    single-proxy files still load (:func:`load_model`)."""

    def __init__(self, proxies, meta=None):
        try:
            self.proxies = {int(f): p for f, p in dict(proxies).items()}
        except (TypeError, ValueError):
            raise ProxyError("A proxy sequence maps integer frames to proxies.") from None
        if not self.proxies or not all(isinstance(p, Proxy) for p in self.proxies.values()):
            raise ProxyError("A proxy sequence needs at least one frame with a Proxy.")
        self.meta = json.loads(json.dumps(dict(meta or {}), sort_keys=True, default=_json_default))

    @property
    def frames(self):
        return sorted(self.proxies)

    def frame_range_text(self):
        """The fitted frames as runs: '36-40', or '36-38, 40' where a frame is missing."""
        from ..io.mantaflow import frames_text

        return frames_text(self.frames)

    def proxy_for(self, frame, advice=None):
        """The proxy fitted to ``frame``; ProxyError naming the fitted frames otherwise, with
        ``advice`` (how to fit the frame where the caller is; default: the CLI's words)."""
        p = self.proxies.get(int(frame))
        if p is None:
            advice = advice or (f"fit a range that includes frame {int(frame)} (`fit --frames FIRST-LAST`), "
                                "or render one of those frames")
            raise ProxyError(f"Frame {int(frame)} was not fitted; this proxy sequence holds frames "
                             f"{self.frame_range_text()} — {advice}.")
        return p

    def _arrays(self):
        out = {"qnet_format": np.array(SEQUENCE_MARKER),
               "qnet_format_version": np.array(SEQUENCE_VERSION, dtype=np.int64),
               "library_version": np.array(__version__),
               "frames": np.array(self.frames, dtype=np.int64),
               "meta_json": np.array(json.dumps(self.meta, sort_keys=True, default=_json_default))}
        for f in self.frames:
            for k, v in self.proxies[f]._arrays().items():
                if k in _ARRAY_KEYS:
                    out[f"frame{f}/{k}"] = v
        return out

