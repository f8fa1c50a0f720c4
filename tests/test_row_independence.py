"""A ray's optical depth does not depend on the batch it is computed in.

Renders split the image into chunks of any size (static or dynamic schedules,
a single pixel, the whole frame); the images must agree bit for bit, so the
per-ray arithmetic may not depend on the ray's position or the batch size.
"""
import numpy as np
import pytest

from qnet_addon import Volume, march
from qnet_addon.integrators.dda import available_backends
from qnet_addon.proxy import Net, Proxy


def rays(rng, n=300):
    o = np.array([-6.0, 4.5, 4.5]) + rng.normal(size=(n, 3)) * 0.3
    d = rng.normal(size=(n, 3))
    d[:, 0] = np.abs(d[:, 0]) + 1.0
    return o, d


def batches(f, o, d):
    whole = f(o, d)
    singles = np.array([f(o[i:i + 1], d[i:i + 1])[0] for i in range(len(o))])
    shifted = np.concatenate([f(o[:7], d[:7]), f(o[7:], d[7:])])
    return whole, singles, shifted


@pytest.mark.parametrize("backend", available_backends())
@pytest.mark.parametrize("interpolation", ["nearest", "trilinear"])
def test_march_is_row_independent(backend, interpolation):
    rng = np.random.default_rng(3)
    m = np.eye(4)
    m[:3, :3] = np.diag([0.3, 0.7, 1.1]) @ np.linalg.qr(rng.normal(size=(3, 3)))[0]
    vol = Volume(rng.random((9, 10, 11)).astype(np.float32), m)
    o, d = rays(rng)
    o, d = o @ m[:3, :3].T, d @ m[:3, :3].T
    whole, singles, shifted = batches(lambda a, b: march(vol, a, b, interpolation, backend=backend), o, d)
    assert np.count_nonzero(whole) > 100
    assert np.array_equal(whole, singles) and np.array_equal(whole, shifted)


def test_qnet_closed_form_is_row_independent():
    rng = np.random.default_rng(4)
    nets = [Net(W1=rng.normal(size=(24, 3)) * 3, b1=rng.normal(size=24), w2=rng.normal(size=24), b2=0.1,
                lo=np.array([lo, -0.5, -0.5]), hi=np.array([lo + 5, 9.5, 9.5])) for lo in (-0.5, 4.5)]
    proxy = Proxy(index_to_world=np.diag([0.5, 0.5, 0.5, 1.0]), shape=(10, 10, 10), nets=nets, brick_grid=None, meta={})
    o, d = rays(rng)
    o, d = o * 0.5, d * 0.5
    whole, singles, shifted = batches(proxy.optical_depth, o, d)
    assert np.count_nonzero(whole) > 100
    assert np.array_equal(whole, singles) and np.array_equal(whole, shifted)
