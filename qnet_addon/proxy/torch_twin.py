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


# breakpoints x rays and units x segments per chunk of the lattice path
_LATTICE_CHUNK = {"cpu": 1 << 20, "gpu": 1 << 25}


class _LatticePlan:
    """A lattice proxy (:meth:`.model.Proxy.lattice`: one net per cell, shared scales) on a device, laid
    out for :func:`_lattice_tau`: the lattice planes, the net of every cell (-1: none) and the nets
    grouped by hidden count, each group's weights stacked, so a group is one batched product."""

    def __init__(self, proxy, edges, cell, device, dtype):
        torch = _torch()
        kw = dict(device=device, dtype=dtype)
        nets = proxy.nets
        self.planes = [torch.as_tensor(e, **kw) for e in edges]
        self.shape = tuple(len(e) - 1 for e in edges)
        cell_net = np.full(int(np.prod(self.shape)), -1, dtype=np.int64)
        cell_net[cell] = np.arange(len(nets))
        self.cell_net = torch.as_tensor(cell_net, device=device)
        hidden = np.array([n.hidden for n in nets])
        group = np.zeros(len(nets), dtype=np.int64)
        slot = np.zeros(len(nets), dtype=np.int64)
        self.groups = []
        for g, h in enumerate(np.unique(hidden)):
            ids = np.flatnonzero(hidden == h)
            group[ids], slot[ids] = g, np.arange(len(ids))
            pick = [nets[i] for i in ids]
            lo = np.array([n.lo for n in pick])
            hi = np.array([n.hi for n in pick])
            self.groups.append(dict(
                W1=torch.as_tensor(np.stack([n.W1 for n in pick]), **kw),
                b1=torch.as_tensor(np.stack([n.b1 for n in pick]), **kw),
                w2=torch.as_tensor(np.stack([n.w2 for n in pick]), **kw),
                b2=torch.as_tensor(np.array([n.b2 for n in pick]), **kw),
                lo=torch.as_tensor(lo, **kw), scale=torch.as_tensor(2.0 / (hi - lo), **kw), hidden=int(h)))
        self.group = torch.as_tensor(group, device=device)
        self.slot = torch.as_tensor(slot, device=device)
        self.y_scale, self.y_shift = nets[0].y_scale, nets[0].y_shift


def _lattice_tau(plan, xo, xd, t0, t1):
    """tau of index-space rays over [t0, t1] (clipped to the union box) through a lattice proxy, in a
    fixed number of batched operations per chunk of rays, however many nets the proxy has.

    Per ray, every lattice plane's crossing time (the slab module's formula, as the reference's
    per-net slab tests use it), clamped to [t0, t1] and sorted: consecutive crossings bound the
    ray's segments, one per cell crossed; a segment's cell, per axis, from the count of that axis's
    planes crossed by its start (so each cell owns its lower faces, the union's outer upper faces
    are closed, and tiny direction components go where the reference sends them).  Then, per
    hidden count, all segments of all nets of that count at once: u0 = (xo - lo) scale - 1 + t0 ud,
    eq. 2.14's a0 and delta, the stable mean sigmoid, and tau += L (y_shift + y_scale (w2 . g + b2))."""
    torch = _torch()
    dev = xo.device
    budget = _LATTICE_CHUNK["cpu" if dev.type == "cpu" else "gpu"]
    tau = torch.zeros(xo.shape[0], dtype=xo.dtype, device=dev)
    pb = _parallel_below(xd.dtype)
    K = sum(int(p.numel()) for p in plan.planes) + 2
    n_ax = plan.shape
    rstep = max(1, budget // K)
    for r0 in range(0, xo.shape[0], rstep):
        o, d, a, b = xo[r0:r0 + rstep], xd[r0:r0 + rstep], t0[r0:r0 + rstep, None], t1[r0:r0 + rstep, None]
        T, down = [], []
        for j in range(3):
            zero, inv = slab.parallel(d[:, j:j + 1], pb, torch)
            Tj = slab.crossing(o[:, j:j + 1], plan.planes[j], zero, inv, True, torch)
            # ascending along the planes: as computed where d > 0 or parallel (-inf then +inf), reversed where d < 0
            down.append((d[:, j:j + 1] < 0) & ~zero)
            T.append(torch.where(down[j], Tj.flip(1), Tj))
        B = torch.sort(torch.minimum(torch.maximum(torch.cat([a, b] + T, dim=1), a), b), dim=1)[0]
        s0 = B[:, :-1].contiguous()
        L = B[:, 1:] - s0
        # the cell of segment [s0, s1] per axis from the count of planes crossed by s0 (nothing is crossed
        # strictly inside it): count - 1 going up (or parallel: the planes at or below the origin, the
        # last one closed), n - count going down; exactly the reference's slab tests, tiny components too
        flat = torch.zeros_like(s0, dtype=torch.int64)
        ok = L > 0
        for j in range(3):
            cnt = torch.searchsorted(T[j].contiguous(), s0, right=True)
            c = torch.where(down[j], n_ax[j] - cnt, cnt - 1)
            ok &= (c >= 0) & (c < n_ax[j])
            flat = flat * n_ax[j] + c.clamp(0, n_ax[j] - 1)
        ray, k = torch.nonzero(ok, as_tuple=True)
        s0, L, net = s0[ray, k], L[ray, k], plan.cell_net[flat[ray, k]]
        keep = torch.nonzero(net >= 0).reshape(-1)
        ray, s0, L, net = ray[keep] + r0, s0[keep], L[keep], net[keep]
        grp = plan.group[net]
        for g, G in enumerate(plan.groups):
            sel = torch.nonzero(grp == g).reshape(-1)
            H = G["hidden"]
            step = max(1, budget // (4 * H))
            for c0 in range(0, sel.numel(), step):
                ss = sel[c0:c0 + step]
                j = plan.slot[net[ss]]
                rr, tt, LL = ray[ss], s0[ss], L[ss]
                sc = G["scale"][j]
                ud = xd[rr] * sc
                u0 = ((xo[rr] - G["lo"][j]) * sc - 1.0) + tt[:, None] * ud
                W = G["W1"][j]
                a0 = torch.baddbmm(G["b1"][j][:, :, None], W, u0[:, :, None])[:, :, 0]
                delta = torch.bmm(W, ud[:, :, None])[:, :, 0] * LL[:, None]
                val = (mean_sigmoid_torch(a0, delta) * G["w2"][j]).sum(dim=1)
                tau.index_add_(0, rr, LL * (plan.y_shift + plan.y_scale * (val + G["b2"][j])))
    return tau


def _cached(proxy, name, device, dtype, build):
    """``build()`` kept on the proxy as ``name`` for (device, dtype) and its nets (:meth:`.model.Proxy.nets_key`:
    their identities and the count of edits to any net), so a render of many frames builds it once."""
    key = (str(device), str(dtype), proxy.nets_key())
    cache = getattr(proxy, name, None)
    if cache is not None and cache[0] == key:
        return cache[1]
    value = build()
    try:
        setattr(proxy, name, (key, value))
    except AttributeError:
        pass
    return value


def _lattice_plan(proxy, device, dtype):
    """The proxy's :class:`_LatticePlan` on (device, dtype), cached on the proxy; None for proxies that
    are not a lattice of several nets (one net, or boxes that do not tile a lattice)."""
    if len(proxy.nets) < 2:
        return None

    def build():
        lat = proxy.lattice()
        return None if lat is None else _LatticePlan(proxy, lat[0], lat[1], device, dtype)
    return _cached(proxy, "_torch_lattice", device, dtype, build)


def _torch_nets(proxy, device, dtype):
    """One :class:`TorchNet` per net, with its closed upper faces."""
    nets = [TorchNet(n, device, dtype) for n in proxy.nets]
    for tn, n in zip(nets, proxy.nets):
        tn.closed_hi = _torch().as_tensor(proxy.closed_hi(n), device=device)
    return nets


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
        plan = _lattice_plan(proxy, device, dtype)
        if plan is not None:
            tau[live] = _lattice_tau(plan, xo_l, xd_l, t0[live], t1[live])
            return _finish(tau, density_multiplier, return_tensor, shape)
        lo_l, hi_l = s_min[live], s_max[live]
        acc = torch.zeros(live.numel(), **kw)
        nets = _cached(proxy, "_torch_cache", device, dtype, lambda: _torch_nets(proxy, device, dtype))
        if len(nets) == 1 and np.array_equal(proxy.nets[0].lo, lo) and np.array_equal(proxy.nets[0].hi, hi):
            acc = nets[0].ray_integrals(xo_l, xd_l, t0[live], t1[live])
        else:
            for tn, b0, b1 in _brick_intervals_torch(proxy, nets, xo_l, xd_l, lo_l, hi_l):
                sel = torch.nonzero(b1 > b0).reshape(-1)
                if sel.numel():
                    acc.index_add_(0, sel, tn.ray_integrals(xo_l[sel], xd_l[sel], b0[sel], b1[sel]))
        tau[live] = acc
    return _finish(tau, density_multiplier, return_tensor, shape)


def _finish(tau, density_multiplier, return_tensor, shape):
    if density_multiplier != 1.0:
        tau = tau * float(density_multiplier)
    if return_tensor:
        return tau.reshape(shape)
    return tau.detach().cpu().numpy().astype(np.float64).reshape(shape)
