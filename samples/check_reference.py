"""Independent check of the Cycles reference renders (numpy only; no bpy, no qnet_addon).

    python samples/check_reference.py [plume/cycles_T_f0038.npy ...]

For every cycles_T_fFFFF.npy (default: all under samples/) it rebuilds the camera rays from
blender_truth.json (Blender's perspective camera: sensor fit, lens, shift, pixel centres),
maps them into the domain's texture space exactly as Cycles 3.4 does for a smoke domain
(object space -> (p - (texspace_location - texspace_size)) / (2 texspace_size) in [0, 1];
voxel i's centre at (i + 0.5) / n), integrates Blender's own density_grid
(blender_density_fFFFF.npz) with trilinear interpolation on a fine regular step, and compares
exp(-tau) with the render.  It prints the error statistics; it is a sanity check of the
committed references, not a test of the add-on.
"""

import glob
import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def camera_rays(cam, render):
    """World-space origins (3,) and unit directions (H, W, 3) through the pixel centres
    (row 0 = top).  Perspective cameras only (the samples use perspective)."""
    W = int(render["resolution_x"] * render["resolution_percentage"] / 100)
    H = int(render["resolution_y"] * render["resolution_percentage"] / 100)
    ax, ay = render["pixel_aspect_x"], render["pixel_aspect_y"]
    if cam["type"] != "PERSP":
        raise NotImplementedError(cam["type"])
    fit = cam["sensor_fit"]
    if fit == "AUTO":
        fit = "HORIZONTAL" if W * ax >= H * ay else "VERTICAL"
        sensor = cam["sensor_width"]
    else:
        sensor = cam["sensor_width"] if fit == "HORIZONTAL" else cam["sensor_height"]
    # view plane at distance 1: half extents
    if fit == "HORIZONTAL":
        hx = 0.5 * sensor / cam["lens"]
        hy = hx * (H * ay) / (W * ax)
    else:
        hy = 0.5 * sensor / cam["lens"]
        hx = hy * (W * ax) / (H * ay)
    big = 2.0 * max(hx, hy)
    sx, sy = cam["shift_x"] * big, cam["shift_y"] * big
    cols = (np.arange(W) + 0.5) / W * 2.0 - 1.0
    rows = 1.0 - (np.arange(H) + 0.5) / H * 2.0
    X, Y = np.meshgrid(cols * hx + sx, rows * hy + sy)
    d = np.stack([X, Y, -np.ones_like(X)], axis=-1)
    M = np.array(cam["matrix_world"], dtype=np.float64)
    R = M[:3, :3]
    dw = d @ R.T
    dw /= np.linalg.norm(dw, axis=-1, keepdims=True)
    return M[:3, 3], dw


def trilinear(grid, idx):
    """Sample grid (nx, ny, nz) at continuous voxel-centre indices idx (N, 3), zero outside."""
    n = np.array(grid.shape)
    i0 = np.floor(idx).astype(np.int64)
    f = idx - i0
    out = np.zeros(len(idx))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                ii = i0 + np.array([dx, dy, dz])
                w = ((f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1])
                     * (f[:, 2] if dz else 1 - f[:, 2]))
                ok = np.all((ii >= 0) & (ii < n), axis=1)
                v = np.zeros(len(idx))
                v[ok] = grid[ii[ok, 0], ii[ok, 1], ii[ok, 2]]
                out += w * v
    return out


def tau_image(npz, cam, render, steps_per_voxel=8, pixels=None):
    """tau for every pixel (H, W), or for the (row, col) pairs in ``pixels`` (N,)."""
    g = npz["density"].astype(np.float64)
    n = np.array(g.shape, dtype=np.float64)
    tl = npz["texspace_location"].astype(np.float64)
    ts = npz["texspace_size"].astype(np.float64)
    Mw = npz["matrix_world"].astype(np.float64)
    Minv = np.linalg.inv(Mw)
    o_w, d_w = camera_rays(cam, render)
    H, W = d_w.shape[:2]
    if pixels is not None:
        pixels = np.asarray(pixels)
        d_w = d_w[pixels[:, 0], pixels[:, 1]]
    # object-space rays (t stays the WORLD distance because d_w is unit length)
    o = Minv[:3, :3] @ o_w + Minv[:3, 3]
    d = d_w.reshape(-1, 3) @ Minv[:3, :3].T
    lo, hi = tl - ts, tl + ts
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - o) / d
        t2 = (hi - o) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=1).clip(0)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    tau = np.zeros(len(d))
    voxel_obj = (2 * ts / n).min()
    hit = np.nonzero(tmax > tmin)[0]
    for r in hit:
        seg_obj = (tmax[r] - tmin[r]) * np.linalg.norm(d[r])
        m = max(16, int(np.ceil(seg_obj / voxel_obj * steps_per_voxel)))
        t = tmin[r] + (np.arange(m) + 0.5) / m * (tmax[r] - tmin[r])  # midpoint rule
        p = o + t[:, None] * d[r]
        u = (p - lo) / (2 * ts)
        tau[r] = trilinear(g, u * n - 0.5).sum() * (tmax[r] - tmin[r]) / m
    return tau if pixels is not None else tau.reshape(H, W)


def check(path):
    d = os.path.dirname(path)
    stem = os.path.basename(path)[: -len(".npy")]
    frame = int(stem.split("_f")[1][:4])
    truth = json.load(open(os.path.join(d, "blender_truth.json")))
    npz = np.load(os.path.join(d, "blender_density_f%04d.npz" % frame))
    T_cycles = np.load(path).astype(np.float64)
    tau = tau_image(npz, truth["camera"], truth["render"])
    T = np.exp(-tau)
    err = T - T_cycles
    smoke = tau > 1e-3
    rep = {
        "file": os.path.relpath(path, HERE),
        "pixels": int(T.size),
        "smoke_pixels": int(smoke.sum()),
        "max_abs_err_T": float(np.abs(err).max()),
        "mean_abs_err_T_smoke": float(np.abs(err[smoke]).mean()) if smoke.any() else 0.0,
        "rel_err_tau_p50": float(np.median(np.abs(err[smoke]) / np.maximum(tau[smoke] * T[smoke], 1e-12)))
        if smoke.any() else 0.0,
        "tau_max": float(tau.max()),
    }
    print(json.dumps(rep))
    return rep


def main():
    files = sys.argv[1:] or sorted(glob.glob(os.path.join(HERE, "*", "cycles_T_f*.npy")))
    for f in files:
        check(os.path.abspath(f))


if __name__ == "__main__":
    main()
