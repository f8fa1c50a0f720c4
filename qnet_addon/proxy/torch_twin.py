"""The closed-form ray integral of :mod:`.qnet`, batched in torch (CPU or CUDA).

Same math as :func:`qnet.proxy_optical_depth` (see that module's docstring for
the stability formulas): every ray goes to the device once, all of them are
processed in chunks of rays x hidden units, and only the final tau comes back.
torch is imported lazily so that the rest of the library works without it.
"""
from __future__ import annotations

import numpy as np

from .. import slab
from .closed_form import _BrickPlanes, _HUGE_DELTA, _TINY_DELTA, _rays_to_index, _series_mean_sigmoid

# rays x hidden units per chunk: large on a GPU, cache-sized on a CPU
_CHUNK_GPU = 1 << 22
_CHUNK_CPU = 1 << 16

# |delta| above which expm1 would overflow, per float type (float64: the NumPy code's own bound)
_HUGE = {"float64": _HUGE_DELTA, "float32": 80.0}


def _torch():
    try:
        import torch
    except Exception as exc:  # ImportError, or a broken CUDA build
        from ..errors import ProxyError
        raise ProxyError(f"The torch backend needs PyTorch, which could not be imported ({exc}); "
                         "use backend='numpy' or install torch.") from None
    return torch


def mean_sigmoid_torch(a0, delta):
    """(softplus(a0 + delta) - softplus(a0)) / delta for torch tensors, stable for every delta."""
    torch = _torch()
    low = a0.dtype in (torch.float32, torch.float16, torch.bfloat16)
    huge_lim = _HUGE["float32" if low else "float64"]
    ad = delta.abs()
    alo = a0 + torch.clamp(delta, max=0.0)
    ad_c = torch.clamp(ad, min=_TINY_DELTA, max=huge_lim)
    den = 1.0 + torch.exp(-alo)                      # inf for very negative a_lo: g -> 0
    g = torch.log1p(torch.expm1(ad_c) / den) / ad_c
    tiny = ad < _TINY_DELTA
    if bool(tiny.any()):                             # only the (rare) tiny-slope lanes
        m = a0[tiny] + 0.5 * delta[tiny]
        d2 = delta[tiny] ** 2
        s = torch.sigmoid(m)
        g[tiny] = _series_mean_sigmoid(s, s * torch.sigmoid(-m), torch.tanh(0.5 * m), d2)
    huge = (ad > huge_lim) | ((den > (1e30 if low else 1e290)) & ~tiny)
    if bool(huge.any()):
        a, dl, dd = a0[huge], delta[huge], ad[huge]
        lo_ = a + torch.clamp(dl, max=0.0)
        hi_ = a + torch.clamp(dl, min=0.0)
        relu_diff = torch.where(lo_ >= 0, dd, torch.clamp(hi_, min=0.0))
        g[huge] = (relu_diff + torch.log1p(torch.exp(-hi_.abs())) - torch.log1p(torch.exp(-lo_.abs()))) / dd
    return g


def _parallel_below(dtype):
    torch = _torch()
    return slab.PARALLEL_BELOW["float64" if dtype == torch.float64 else "float32"]


def clip_rays_to_box_torch(xo, xd, lo, hi, closed_hi=True):
    """:func:`.closed_form.clip_rays_to_box` on torch tensors: the same slab code (:mod:`...slab`, ``xp=torch``)."""
    torch = _torch()
    if isinstance(closed_hi, torch.Tensor):
        closed_hi = closed_hi.tolist()
    t0, t1 = slab.clip_to_box(xo, xd, lo, hi, closed_hi=closed_hi, parallel_below=_parallel_below(xd.dtype),
                              xp=torch)
    t0 = torch.clamp(t0, min=0.0)
    return t0, t1, t1 > t0


class TorchNet:
    """A net's parameters on a device (cache it to render many frames)."""

    def __init__(self, net, device, dtype):
        torch = _torch()
        kw = dict(device=device, dtype=dtype)
        self.W1T = torch.as_tensor(net.W1.T.copy(), **kw)
        self.b1 = torch.as_tensor(net.b1, **kw)
        self.w2 = torch.as_tensor(net.w2, **kw)
        self.lo = torch.as_tensor(net.lo, **kw)
        self.hi = torch.as_tensor(net.hi, **kw)
        self.scale = 2.0 / (self.hi - self.lo)
        self.b2, self.y_scale, self.y_shift = net.b2, net.y_scale, net.y_shift
        self.hidden = net.hidden
        self.closed_hi = None

    def ray_integrals(self, xo, xd, t0, t1):
        """integral_{t0}^{t1} density(xo + t xd) dt (index-space rays, clipped to the box)."""
        torch = _torch()
        uo = (xo - self.lo) * self.scale - 1.0
        ud = xd * self.scale
        L = t1 - t0
        u0 = uo + t0[:, None] * ud
        n = xo.shape[0]
        out = torch.empty(n, dtype=xo.dtype, device=xo.device)
        chunk = _CHUNK_CPU if xo.device.type == "cpu" else _CHUNK_GPU
        step = max(1, chunk // self.hidden)
        for s in range(0, n, step):
            e = min(n, s + step)
            slope = (ud[s:e] @ self.W1T) * L[s:e, None]       # eq 2.14: delta = (W1 u_d) L
            a0 = torch.addmm(self.b1, u0[s:e], self.W1T)        # eq 2.14: b1 + W1 u0
            out[s:e] = mean_sigmoid_torch(a0, slope) @ self.w2
        return L * (self.y_shift + self.y_scale * (out + self.b2))


def _brick_intervals_torch(proxy, tnets, xo, xd, s_lo, s_hi):
    """:class:`.closed_form._BrickPlanes` on torch tensors: the same code with the face planes on the device."""
    torch = _torch()
    bp = _BrickPlanes(proxy.nets)
    planes = [torch.as_tensor(p, dtype=xo.dtype, device=xo.device) for p in bp.planes]
    return bp.intervals(xo, xd, s_lo, s_hi, nets=tnets, xp=torch, planes=planes,
                        parallel_below=_parallel_below(xd.dtype))


def proxy_optical_depth_torch(proxy, origins, directions, density_multiplier=1.0, device=None, dtype=None,
                              return_tensor=False, t_min=None, t_max=None):
    """tau per ray like :meth:`Proxy.optical_depth`, computed in torch.

    ``origins``/``directions`` may be NumPy arrays or torch tensors (..., 3).
    Returns a float64 NumPy array (or the tensor on the device with
    ``return_tensor=True``)."""
    torch = _torch()
    dtype = torch.float64 if dtype is None else dtype
    if isinstance(dtype, str):
        dtype = getattr(torch, dtype)
    if device is None:
        device = "cpu"
    if isinstance(origins, torch.Tensor):
        origins = origins.detach().cpu().numpy()
    if isinstance(directions, torch.Tensor):
        directions = directions.detach().cpu().numpy()
    shape, xo_np, xd_np, ok_np, smin_np, smax_np = _rays_to_index(proxy, origins, directions, t_min, t_max)
    kw = dict(device=device, dtype=dtype)
    xo = torch.as_tensor(xo_np, **kw)
    xd = torch.as_tensor(xd_np, **kw)
    ok = torch.as_tensor(ok_np, device=device)
    s_min = torch.as_tensor(smin_np, **kw)
    s_max = torch.as_tensor(smax_np, **kw)
    lo, hi = proxy.bounds_index()
    t0, t1, hit = clip_rays_to_box_torch(xo, xd, torch.as_tensor(lo, **kw), torch.as_tensor(hi, **kw))
    t0 = torch.maximum(t0, s_min)
    t1 = torch.minimum(t1, s_max)
    live = torch.nonzero((t1 > t0) & torch.isfinite(t0) & torch.isfinite(t1) & ok).reshape(-1)
    tau = torch.zeros(xo.shape[0], **kw)
    if live.numel():
        xo_l, xd_l = xo[live], xd[live]
        lo_l, hi_l = s_min[live], s_max[live]
        acc = torch.zeros(live.numel(), **kw)
        cache = getattr(proxy, "_torch_cache", None)
        key = (str(device), str(dtype), tuple(id(n) for n in proxy.nets))
        if cache is None or cache[0] != key:
            cache = (key, [TorchNet(n, device, dtype) for n in proxy.nets])
            for tn, n in zip(cache[1], proxy.nets):
                tn.closed_hi = torch.as_tensor(proxy.closed_hi(n), device=device)
            try:
                proxy._torch_cache = cache
            except AttributeError:
                pass
        nets = cache[1]
        if len(nets) == 1 and np.array_equal(proxy.nets[0].lo, lo) and np.array_equal(proxy.nets[0].hi, hi):
            acc = nets[0].ray_integrals(xo_l, xd_l, t0[live], t1[live])
        else:
            for tn, b0, b1 in _brick_intervals_torch(proxy, nets, xo_l, xd_l, lo_l, hi_l):
                sel = torch.nonzero(b1 > b0).reshape(-1)
                if sel.numel():
                    acc.index_add_(0, sel, tn.ray_integrals(xo_l[sel], xd_l[sel], b0[sel], b1[sel]))
        tau[live] = acc
    if density_multiplier != 1.0:
        tau = tau * float(density_multiplier)
    if return_tensor:
        return tau.reshape(shape)
    return tau.detach().cpu().numpy().astype(np.float64).reshape(shape)
