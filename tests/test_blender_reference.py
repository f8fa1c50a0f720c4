"""Placement and values against Blender's own renderer.

samples/render_reference.py rendered each sample with Cycles (Blender 3.4.1,
absorption-only volume whose coefficient is the density grid, white
background): every pixel is exp(-tau).  The exact trilinear optical depth from
the same camera and frame must reproduce it to within Cycles' own sampling
noise, on a plain domain, a rotated non-uniformly scaled one and an adaptive,
noise-enabled, parented one.  The piecewise-constant (nearest) field is a
different function and must be visibly worse: that separates "placed right"
from "close enough".
"""
import glob
import json
import os

import numpy as np
import pytest

from conftest import SAMPLES
from qnet_addon.io.camera import CameraSpec
from qnet_addon.cli import load_input
from qnet_addon.render import render_dda

REFS = sorted(p for p in glob.glob(os.path.join(SAMPLES, "*", "cycles_T_f*.npy")) if "_test" not in p)


def compare(path):
    with open(path[:-4] + ".json") as f:
        meta = json.load(f)
    name = os.path.basename(os.path.dirname(path))
    T = np.load(path).astype(np.float64)
    vol, cam, _ = load_input(os.path.join(SAMPLES, name, f"{name}.blend"), meta["frame"])
    out = {}
    for interp in ("trilinear", "nearest"):
        tau, _ = render_dda(vol, CameraSpec.from_dict(cam), interp, resolution=(T.shape[1], T.shape[0]))
        e = np.abs(np.exp(-tau) - T)
        out[interp] = {"mean": e.mean(), "p99": np.percentile(e, 99), "max": e.max()}
    return meta, T, out


def test_reference_renders_exist_for_every_sample():
    names = {os.path.basename(os.path.dirname(p)) for p in REFS}
    assert {"plume", "cloud", "adaptive", "smoke64", "smoke128", "smoke256"} <= names, REFS


@pytest.mark.parametrize("path", REFS, ids=[os.path.relpath(p, SAMPLES) for p in REFS])
def test_trilinear_matches_cycles_absorption_render(path):
    meta, T, err = compare(path)
    assert T.min() < 0.9, "the reference must show real absorption"
    tri, near = err["trilinear"], err["nearest"]
    # Cycles' ray-marching noise at the rendered sample count bounds the agreement.
    assert tri["mean"] < 1e-3 and tri["p99"] < 6e-3 and tri["max"] < 2e-2, tri
    # The voxelised field differs visibly at the smoke's edges: placement and
    # interpolation are both what Blender does.
    assert near["mean"] > 2.5 * tri["mean"], (near, tri)
