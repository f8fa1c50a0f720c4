"""What a generic transform codec reaches at the auto mode's float budget: a reference for
issue 9's "3 % of the peak at 10x fewer floats".

    python bench/bench_dct_floor.py SCENE.blend --frame 30 [--edges 4,8,16] [--ratios 10,25]
                                    [--out results.json]
    python bench/bench_dct_floor.py VOLUME.npz ...

The density grid (cropped to its smoke, as the fit sees it) is cut into cubic blocks of each
edge (zero-padded at the far faces), each block goes through the orthonormal 3-D DCT-II, and the
largest coefficients over the whole grid are kept: the density RMSE of the rest, as % of the
peak, is the error of the best such codec with that many numbers (the transform is orthonormal,
so the dropped coefficients' energy is the squared error).  Two budgets per ratio R (voxels / R
numbers, as the auto mode's float cap counts them):

* ``values``: voxels / R coefficient values, their positions free (a lower bound: a codec must
  also say which coefficients it kept);
* ``with_index``: voxels / (2 R) coefficients, each with one number for its position.

A proxy that reaches a figure between the two is as compact as this codec; it has what the codec
lacks, the ray integral in closed form.  This is no timing, so it may run beside other work.
"""
import argparse
import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from qnet_addon.io.volume import atomic_write  # noqa: E402


def dct_matrix(n):
    """The orthonormal DCT-II matrix C (n, n): coefficients = C @ x."""
    k = np.arange(n)[:, None]
    i = np.arange(n)[None, :]
    c = np.cos(np.pi * (2 * i + 1) * k / (2 * n)) * np.sqrt(2.0 / n)
    c[0] /= np.sqrt(2.0)
    return c


def block_coefficients(d, edge):
    """Every edge^3 block's DCT coefficients of ``d`` (zero-padded to whole blocks), flat."""
    shape = [-(-s // edge) * edge for s in d.shape]
    a = np.zeros(shape)
    a[:d.shape[0], :d.shape[1], :d.shape[2]] = d
    nb = [s // edge for s in shape]
    blocks = a.reshape(nb[0], edge, nb[1], edge, nb[2], edge).transpose(0, 2, 4, 1, 3, 5)
    c = dct_matrix(edge)
    return np.einsum("ai,bj,ck,xyzijk->xyzabc", c, c, c, blocks, optimize=True).reshape(-1)


def kept_rmse(coef, voxels, keep):
    """RMSE over ``voxels`` voxels after keeping the ``keep`` largest coefficients."""
    keep = int(max(0, min(keep, coef.size)))
    e2 = np.sort(coef * coef)      # ascending: the dropped ones are the smallest
    return float(np.sqrt(e2[:coef.size - keep].sum() / voxels))


def floor(d, edges, ratios):
    d = np.asarray(d, dtype=np.float64)
    peak = float(np.max(np.abs(d)))
    n = int(d.size)
    rows = []
    for e in edges:
        coef = block_coefficients(d, e)
        for r in ratios:
            rows.append(dict(edge=int(e), ratio=float(r),
                             values_pct_peak=100 * kept_rmse(coef, n, n // r) / peak,
                             with_index_pct_peak=100 * kept_rmse(coef, n, n // (2 * r)) / peak))
    return dict(voxels=n, shape=list(d.shape), peak=peak, rows=rows)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("input")
    ap.add_argument("--frame", type=int)
    ap.add_argument("--edges", default="4,8,16")
    ap.add_argument("--ratios", default="10,25")
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    from qnet_addon.cli import load_input
    vol, _, _ = load_input(a.input, a.frame)
    vol = vol.cropped()
    doc = floor(vol.density, [int(v) for v in a.edges.split(",")], [float(v) for v in a.ratios.split(",")])
    doc.update(input=a.input, frame=a.frame)
    print(f"{a.input} frame {a.frame}: {doc['shape']} = {doc['voxels']} voxels, peak {doc['peak']:.3f}")
    for r in doc["rows"]:
        print(f"  blocks of {r['edge']:2d}, {r['ratio']:g}x fewer numbers: RMSE {r['values_pct_peak']:.2f} % of the peak "
              f"(values only), {r['with_index_pct_peak']:.2f} % (value + position each)")
    if a.out:
        text = json.dumps(doc, indent=1)
        atomic_write(a.out, lambda f: f.write(text.encode("utf-8")))
    return doc


if __name__ == "__main__":
    main()
