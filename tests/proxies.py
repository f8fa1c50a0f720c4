"""Proxies for tests that need a Q-Net proxy without fitting one."""
import numpy as np

from qnet_addon.proxy import Net, Proxy


def two_brick_proxy(volume, hidden=12, seed=3):
    """Two bricks (split along x) of random sigmoid MLPs over ``volume``'s voxel cells
    [-1/2, n - 1/2], where a fitted proxy's bricks lie."""
    rng = np.random.default_rng(seed)
    n = np.array(volume.shape, float)
    lo, hi = np.full(3, -0.5), n - 0.5
    mid = 0.5 * (lo[0] + hi[0])
    nets = [Net(rng.normal(size=(hidden, 3)) * 2.0, rng.normal(size=hidden), rng.normal(size=hidden) * 0.3, 0.4,
                [a, lo[1], lo[2]], [b, hi[1], hi[2]]) for a, b in ((lo[0], mid), (mid, hi[0]))]
    return Proxy(volume.index_to_world, volume.shape, nets, brick_grid=(2, 1, 1))
