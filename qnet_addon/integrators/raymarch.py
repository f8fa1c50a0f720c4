"""The baselines a user would otherwise pick: fixed-step ray marching and coarser grids.

Both approximate the exact trilinear optical depth of :func:`qnet_addon.integrators.dda.march`
and are what the speed-against-error report (:mod:`qnet_addon.report`) puts
beside the Q-Net proxy.

``march_fixed``
    N samples of the trilinearly interpolated field per ray, spread over the
    ray's interval inside the trilinear field's box ([-1, n] in index
    coordinates, where the field is non-zero), clipped to ``t >= 0`` and to
    the optional ``t_min``/``t_max``.  ``method="midpoint"`` puts sample k at
    the centre of stratum k (the midpoint rule: error ~ 1/N^2 on a smooth
    field); ``method="jitter"`` puts it uniformly at random inside stratum k
    (stratified sampling, seeded: an unbiased estimate whose noise falls like
    N^-1.5 on a smooth field).  This is what a renderer's volume step rate
    does.  NumPy, vectorised over chunks of rays (``backend="numpy"``), or
    the same sampling in torch (``backend="torch"``, any device, e.g. CUDA).

``downsample``
    Average-pool a Volume by 2x or 4x (any integer factor): the coarse voxel
    is the mean of the f^3 fine voxels it covers, and its centre sits at their
    centroid, so both the nearest-field box and the total mass (sum of values
    x voxel volume, which is also the integral of the trilinear field) are
    unchanged.  Shapes that are not multiples of f are padded with zero
    voxels (the background) first.

``upsample``
    Resample the trilinear field on a grid f times finer (for the report's
    cost-against-voxel-count scaling); the fine voxels tile the same
    nearest-field box.

Conventions are the library's: index coordinates put voxel (i, j, k)'s centre at
(i, j, k), the density is 0 outside the array, tau = integral of density *
|direction| dt for t >= 0, in world units.
"""
from __future__ import annotations

import numpy as np

from .dda import _as_rays, _lengths, clip_to_box
from ..errors import QNetError
from ..io.volume import Volume
from ..linalg import clip_range, density_multiplier_value

__all__ = ["march_fixed", "downsample", "upsample", "METHODS", "sample_trilinear"]

METHODS = ("midpoint", "jitter")

#: samples (rays x N) evaluated per NumPy chunk: keeps the temporaries cache-sized.
CHUNK_SAMPLES = 1 << 18


def _padded(volume):
    """float64 copy of the density with one zero voxel on every side, so that
    index -1 .. n of the trilinear field maps to 0 .. n + 1."""
    g = np.asarray(volume.density, dtype=np.float64)
    return np.pad(g, 1)


def sample_trilinear(gp, p):
    """Trilinear field at index points ``p`` (M, 3) from a padded grid ``gp``
    (``_padded``): 0 outside [-1, n] per axis."""
    q = p + 1.0
    hi = np.array(gp.shape, dtype=np.float64) - 1.0
    inside = np.all((q >= 0.0) & (q <= hi), axis=1)
    q = np.clip(q, 0.0, hi)
    i0 = np.minimum(np.floor(q).astype(np.int64), np.array(gp.shape) - 2)
    f = q - i0
    x, y, z = i0[:, 0], i0[:, 1], i0[:, 2]
    fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
    gx, gy, gz = 1.0 - fx, 1.0 - fy, 1.0 - fz
    c00 = gp[x, y, z] * gx + gp[x + 1, y, z] * fx
    c10 = gp[x, y + 1, z] * gx + gp[x + 1, y + 1, z] * fx
    c01 = gp[x, y, z + 1] * gx + gp[x + 1, y, z + 1] * fx
    c11 = gp[x, y + 1, z + 1] * gx + gp[x + 1, y + 1, z + 1] * fx
    v = (c00 * gy + c10 * fy) * gz + (c01 * gy + c11 * fy) * fz
    return np.where(inside, v, 0.0)


def _intervals(volume, origins, directions, t_min, t_max):
    o_w, d_w, shape = _as_rays(origins, directions)
    t_min = clip_range(t_min, shape, "t_min")
    t_max = clip_range(t_max, shape, "t_max")
    w2i = np.linalg.inv(volume.index_to_world)
    o = o_w @ w2i[:3, :3].T + w2i[:3, 3]
    d = d_w @ w2i[:3, :3].T
    n = np.array(volume.density.shape, dtype=np.float64)
    t0, t1 = clip_to_box(o, d, np.full(3, -1.0), n, t_min, t_max)
    hit = np.flatnonzero((t1 > t0) & np.any(d != 0.0, axis=1))
    return o, d, t0, t1, hit, _lengths(d_w), shape


def _check(n_samples, method):
    if method not in METHODS:
        raise QNetError(f"Unknown ray-marching method {method!r}; use 'midpoint' or 'jitter'.")
    if isinstance(n_samples, bool) or int(n_samples) != n_samples or n_samples < 1:
        raise QNetError(f"The number of samples per ray must be a positive whole number, got {n_samples!r}.")
    return int(n_samples)


def march_fixed(volume, origins, directions, n_samples, method="midpoint", seed=0, density_multiplier=1.0,
                t_min=None, t_max=None, chunk_samples=CHUNK_SAMPLES, backend="numpy", device=None):
    """Optical depth by N-sample fixed-step marching of the trilinear field.

    ``origins``/``directions``: world rays (..., 3), any direction length.
    ``n_samples``: samples per ray (N), spread over the ray's clipped interval.
    ``method``: "midpoint" (deterministic) or "jitter" (one uniform sample per
    stratum from ``numpy.random.default_rng(seed)``, drawn in ray order over
    the rays that hit the box, so the same inputs and seed give the same
    result whatever ``chunk_samples`` is).
    Returns tau (...) float64 in world units.
    """
    n_samples = _check(n_samples, method)
    density_multiplier = density_multiplier_value(density_multiplier)
    if backend == "torch":
        return _march_fixed_torch(volume, origins, directions, n_samples, method, seed, density_multiplier,
                                  t_min, t_max, device)
    if backend != "numpy":
        raise QNetError(f"Unknown ray-marching backend {backend!r}; use 'numpy' or 'torch'.")
    o, d, t0, t1, hit, dlen, shape = _intervals(volume, origins, directions, t_min, t_max)
    tau = np.zeros(o.shape[0])
    if hit.size == 0 or volume.density.size == 0:
        return tau.reshape(shape)
    gp = _padded(volume)
    rng = np.random.default_rng(seed) if method == "jitter" else None
    rays_per_chunk = max(1, int(chunk_samples) // n_samples)
    base = (np.arange(n_samples) + 0.5) / n_samples
    for s in range(0, hit.size, rays_per_chunk):
        h = hit[s:s + rays_per_chunk]
        m = h.size
        length = t1[h] - t0[h]
        if rng is None:
            u = np.broadcast_to(base, (m, n_samples))
        else:
            u = (np.arange(n_samples) + rng.random((m, n_samples))) / n_samples
        t = t0[h, None] + u * length[:, None]                         # (m, N)
        p = o[h, None, :] + t[..., None] * d[h, None, :]              # (m, N, 3)
        v = sample_trilinear(gp, p.reshape(-1, 3)).reshape(m, n_samples)
        tau[h] = v.mean(axis=1) * length * dlen[h]
    return (tau * float(density_multiplier)).reshape(shape)


def _march_fixed_torch(volume, origins, directions, n_samples, method, seed, density_multiplier, t_min, t_max,
                       device):
    """The same sampling in torch (grid_sample, trilinear, zero padding), all rays in one batch
    per chunk of rays; for a GPU."""
    import torch
    import torch.nn.functional as F

    dev = torch.device(device or "cpu")
    o, d, t0, t1, hit, dlen, shape = _intervals(volume, origins, directions, t_min, t_max)
    tau = np.zeros(o.shape[0])
    if hit.size == 0 or volume.density.size == 0:
        return tau.reshape(shape)
    g = torch.as_tensor(np.ascontiguousarray(volume.density, dtype=np.float32), device=dev)
    # grid_sample wants (N, C, D, H, W) indexed [z, y, x] with coordinates (x, y, z) in [-1, 1];
    # align_corners=True maps -1 / +1 to the first / last voxel centre.
    nx, ny, nz = volume.density.shape
    inp = g.permute(2, 1, 0)[None, None]                               # (1, 1, nz, ny, nx)
    gp = torch.Generator(device="cpu").manual_seed(int(seed))
    n = torch.tensor([nx, ny, nz], dtype=torch.float64, device=dev)
    oh = torch.as_tensor(o[hit], device=dev)
    dh = torch.as_tensor(d[hit], device=dev)
    th = torch.as_tensor(t0[hit], device=dev)
    ln = torch.as_tensor(t1[hit] - t0[hit], device=dev)
    out = torch.empty(hit.size, dtype=torch.float64, device=dev)
    step = max(1, (1 << 22) // n_samples)
    ks = torch.arange(n_samples, dtype=torch.float64, device=dev)
    for s in range(0, hit.size, step):
        m = min(step, hit.size - s)
        if method == "midpoint":
            u = ((ks + 0.5) / n_samples).expand(m, n_samples)
        else:
            u = (ks + torch.rand((m, n_samples), generator=gp, dtype=torch.float64).to(dev)) / n_samples
        t = th[s:s + m, None] + u * ln[s:s + m, None]
        p = oh[s:s + m, None, :] + t[..., None] * dh[s:s + m, None, :]
        # index x in [-1, n] -> normalised 2 x / (n - 1) - 1; outside [0, n-1] grid_sample's zero
        # padding blends with 0 exactly like the zero background of the trilinear field.
        q = 2.0 * p / torch.clamp(n - 1.0, min=1.0) - 1.0
        v = F.grid_sample(inp, q.to(torch.float32).reshape(1, 1, 1, -1, 3), mode="bilinear",
                          padding_mode="zeros", align_corners=True)
        out[s:s + m] = v.reshape(m, n_samples).to(torch.float64).mean(dim=1) * ln[s:s + m]
    tau[hit] = out.cpu().numpy() * dlen[hit]
    return (tau * float(density_multiplier)).reshape(shape)


# --------------------------------------------------------------------------
# grids
# --------------------------------------------------------------------------

def _factor(factor):
    if isinstance(factor, bool) or int(factor) != factor or factor < 1:
        raise QNetError(f"The resampling factor must be a positive whole number (2 or 4), got {factor!r}.")
    return int(factor)


def downsample(volume, factor=2):
    """Average-pool ``volume`` by ``factor`` per axis (mass and placement preserved)."""
    f = _factor(factor)
    d = np.asarray(volume.density, dtype=np.float64)
    n = np.array(d.shape)
    nc = -(-n // f)
    pad = nc * f - n
    if np.any(pad):
        d = np.pad(d, [(0, int(p)) for p in pad])
    coarse = d.reshape(nc[0], f, nc[1], f, nc[2], f).mean(axis=(1, 3, 5))
    # coarse voxel I covers fine voxels f I .. f I + f - 1: its centre is at fine index f I + (f - 1) / 2
    s = np.eye(4)
    s[:3, :3] *= f
    s[:3, 3] = (f - 1) / 2.0
    meta = dict(volume.meta)
    meta["downsampled"] = f
    return Volume(coarse.astype(np.float32), volume.index_to_world @ s, meta)


def _resample_axis(a, axis, x):
    """Linear interpolation of ``a`` along ``axis`` at positions ``x`` (zero outside)."""
    a = np.moveaxis(a, axis, 0)
    n = a.shape[0]
    ap = np.concatenate([np.zeros((1,) + a.shape[1:]), a, np.zeros((1,) + a.shape[1:])])
    q = np.clip(x + 1.0, 0.0, n + 1.0)
    i0 = np.minimum(np.floor(q).astype(np.int64), n)
    w = (q - i0).reshape((-1,) + (1,) * (a.ndim - 1))
    out = ap[i0] * (1.0 - w) + ap[i0 + 1] * w
    return np.moveaxis(out, 0, axis)


def upsample(volume, factor=2):
    """The trilinear field of ``volume`` sampled on a grid ``factor`` times finer per axis.

    Fine voxel i' has its centre at coarse index (i' + 1/2) / f - 1/2, so the
    fine voxels tile the same nearest-field box; the values are the trilinear
    field there (the field is slightly smoothed, not changed in placement)."""
    f = _factor(factor)
    d = np.asarray(volume.density, dtype=np.float64)
    for ax in range(3):
        x = (np.arange(d.shape[ax] * f) + 0.5) / f - 0.5
        d = _resample_axis(d, ax, x)
    s = np.eye(4)
    s[:3, :3] /= f
    s[:3, 3] = (1.0 / f - 1.0) / 2.0
    meta = dict(volume.meta)
    meta["upsampled"] = f
    return Volume(d.astype(np.float32), volume.index_to_world @ s, meta)
