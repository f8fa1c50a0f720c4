"""One slab test, one sigmoid, one JSON rule: every integrator and both array libraries share them.

There were six slab tests (DDA, fixed-step baselines, the proxy's union box and its brick planes, each again in
torch) and three sigmoids; copies drift (a parallel-ray threshold here, a face convention there).  These tests
pin the shared conventions and check that the callers agree bit for bit where their conventions coincide.
"""
import ast
import glob
import os

import numpy as np
import pytest

from conftest import ROOT
from qnet_addon import slab
from qnet_addon.integrators import dda
from qnet_addon.proxy import Net, Proxy, closed_form

torch = pytest.importorskip("torch")

LO, HI = np.array([-1.0, 0.0, 2.0]), np.array([3.0, 5.0, 4.0])


def rays(n=4000, seed=3):
    """Origins inside, outside and exactly on the faces; components 0, -0, 1e-30, 1e-300 and ordinary ones."""
    rng = np.random.default_rng(seed)
    o = rng.uniform(LO - 2, HI + 2, size=(n, 3))
    faces = np.stack([LO, HI])
    for a in range(3):
        on = rng.uniform(size=n) < 0.3
        o[on, a] = faces[rng.integers(0, 2, on.sum()), a]
    d = rng.normal(size=(n, 3))
    for value, frac in ((0.0, 0.2), (-0.0, 0.1), (1e-30, 0.05), (-1e-300, 0.05)):
        d[rng.uniform(size=(n, 3)) < frac] = value
    return o, d


def expected_parallel_inside(o, closed_hi):
    """Where each ray's origin lies in the box, by the face convention alone."""
    upper = o <= HI if closed_hi else o < HI
    return (o >= LO) & upper


@pytest.mark.parametrize("closed_hi,parallel_below", [(False, slab.EXACT_ZERO), (True, slab.PARALLEL_BELOW["float64"])])
def test_parallel_rays_keep_the_box_iff_their_origin_is_inside_by_the_face_convention(closed_hi, parallel_below):
    o, _ = rays()
    d = np.zeros_like(o)
    d[:, 0] = 1.0                     # moving along x only: y and z decide by the convention
    t0, t1 = slab.clip_to_box(o, d, LO, HI, np.zeros(len(o)), None, closed_hi=closed_hi, parallel_below=parallel_below)
    inside_yz = expected_parallel_inside(o, closed_hi)[:, 1:].all(axis=1)
    ahead = o[:, 0] < HI[0]           # the x slab lies ahead of (or around) the origin
    assert np.array_equal(t1 > t0, inside_yz & ahead)


def test_dda_and_proxy_slabs_agree_bit_for_bit_where_their_conventions_coincide():
    """Rays with no component near 0: the DDA's (exact-zero, half-open) and the proxy's (1e-300, closed) clips
    are the same formula, so the same numbers."""
    o, d = rays()
    moving = np.all(np.abs(d) >= 1e-300, axis=1)
    o, d = o[moving], d[moving]
    a0, a1 = dda.clip_to_box(o, d, LO, HI)
    b0, b1, hit = closed_form.clip_rays_to_box(o, d, LO, HI)
    assert hit.sum() > 100 and np.array_equal(a1 > a0, hit)
    assert np.array_equal(a0[hit], b0[hit]) and np.array_equal(a1[hit], b1[hit])


def test_torch_runs_the_same_slab_code_bit_for_bit():
    o, d = rays()
    t0, t1, hit = closed_form.clip_rays_to_box(o, d, LO, HI, closed_hi=[True, False, True])
    from qnet_addon.proxy.torch_twin import clip_rays_to_box_torch
    to = dict(dtype=torch.float64)
    g0, g1, ghit = clip_rays_to_box_torch(torch.as_tensor(o, **to), torch.as_tensor(d, **to),
                                          torch.as_tensor(LO, **to), torch.as_tensor(HI, **to),
                                          closed_hi=torch.tensor([True, False, True]))
    assert np.array_equal(ghit.numpy(), hit)
    assert np.array_equal(g0.numpy()[hit], t0[hit]) and np.array_equal(g1.numpy()[hit], t1[hit])


def test_brick_planes_in_numpy_and_torch_are_one_code():
    rng = np.random.default_rng(8)
    nets = [Net(rng.normal(size=(2, 3)), rng.normal(size=2), rng.normal(size=2), 0.0, lo, lo + [2.0, 2.5, 2.0])
            for lo in (np.array([i * 2.0, j * 2.5, 0.0]) - 0.5 for i in range(2) for j in range(2))]
    p = Proxy(np.eye(4), (4, 5, 2), nets, brick_grid=(2, 2, 1))
    o, d = rays(2000, seed=9)
    s_lo, s_hi = np.zeros(len(o)), np.full(len(o), np.inf)
    want = [(b0, b1) for _, b0, b1 in closed_form._BrickPlanes(nets).intervals(o, d, s_lo, s_hi)]
    from qnet_addon.proxy.torch_twin import _brick_intervals_torch
    to = dict(dtype=torch.float64)
    got = [(b0.numpy(), b1.numpy()) for _, b0, b1 in _brick_intervals_torch(
        p, list(range(len(nets))), torch.as_tensor(o, **to), torch.as_tensor(d, **to),
        torch.as_tensor(s_lo, **to), torch.as_tensor(s_hi, **to))]
    for (w0, w1), (g0, g1) in zip(want, got):
        hit = w1 > w0
        assert np.array_equal(g1 > g0, hit)
        assert np.array_equal(g0[hit], w0[hit]) and np.array_equal(g1[hit], w1[hit])


def test_the_nets_sigmoid_is_the_closed_forms():
    """Net.raw evaluates w2 . sigmoid(W1 u + b1) + b2 with the closed form's sigmoid, tails included."""
    z = np.array([[-700.0, -40.0, -1e-9, 0.0, 3.0, 30.0, 800.0]])
    net = Net(np.zeros((7, 3)), z[0], np.eye(7)[2], 0.0, [-1.0] * 3, [1.0] * 3)
    assert net.raw(np.zeros((1, 3)))[0] == closed_form.sigmoid(z)[0, 2]
    s = closed_form.sigmoid(z)[0]
    assert s[0] == pytest.approx(np.exp(-700.0), rel=1e-15)    # relative accuracy in the lower tail
    assert s[-1] == 1.0 and np.all(np.diff(s[:-1]) > 0) and s[3] == 0.5


# ------------------------------------------------------------ one place for each formula
def _core_sources():
    for path in sorted(glob.glob(os.path.join(ROOT, "qnet_addon", "**", "*.py"), recursive=True)):
        with open(path, encoding="utf-8") as f:
            yield os.path.relpath(path, ROOT), f.read()


def test_each_formula_is_written_once():
    """The sigmoid from exp(-|a|), the slab's min/max of two crossings and the JSON default of numpy values each
    stand in one place of the core.  The compiled kernels' scalar mirrors are the exceptions, each tested
    against its reference: the DDA's ``_slab`` (see dda.py) and the Q-Net kernel's ``_mean_sigmoid_ref``
    (tests/test_qnet_kernel.py)."""
    where = {"1.0 / (1.0 + ": [], "minimum(ta, tb)": [], "def _json_default": []}
    for rel, text in _core_sources():
        for needle in where:
            where[needle] += [rel] * text.count(needle)
    assert where == {"1.0 / (1.0 + ": ["qnet_addon/proxy/closed_form.py", "qnet_addon/proxy/kernel_numba.py"],
                     "minimum(ta, tb)": ["qnet_addon/slab.py"],
                     "def _json_default": ["qnet_addon/proxy/model.py"]}
    bench = open(os.path.join(ROOT, "bench", "report.py"), encoding="utf-8").read()
    assert "def _json_default" not in bench and "from qnet_addon.proxy.model import _json_default" in bench


def test_slab_module_imports_only_numpy():
    tree = ast.parse(open(os.path.join(ROOT, "qnet_addon", "slab.py"), encoding="utf-8").read())
    names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert names == {"numpy", "__future__"}
