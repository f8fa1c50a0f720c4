"""bench/bench_auto_edges.py: the kernel cost model's fit and its ordering check, on frame times
built from known coefficients, and the work count of a fitted lattice."""
import numpy as np
import pytest

from bench import bench_auto_edges
from qnet_addon.fitting import train
from qnet_addon.proxy.model import Net, Proxy


def _rows(seg, per_unit=0.5, base=(10.0, 20.0)):
    rng = np.random.default_rng(3)
    runs = []
    for s, b in zip(("a", "b"), base):
        fits = []
        for _ in range(4):
            u, g, c = rng.uniform(5, 60), rng.uniform(2, 20), rng.uniform(5, 60)
            ms = b + per_unit * (u + train.CELL_UNITS * c + seg * g)
            fits.append(dict(sample=s, units=u, segments=g, cells=c, frame_ms=ms,
                             kernel_cost=u + train.SEGMENT_UNITS * g + train.CELL_UNITS * c))
        runs.append(dict(fits=fits))
    return runs


def test_the_cost_model_recovers_the_segment_cost_and_checks_the_order():
    m = bench_auto_edges.cost_model(_rows(seg=train.SEGMENT_UNITS))
    assert m["segment_units_fitted"] == pytest.approx(train.SEGMENT_UNITS) and m["ms_per_unit"] == pytest.approx(0.5)
    assert m["rms_residual_ms"] < 1e-9 and m["kernel_cost_orders_frame_time"] == {"a": True, "b": True}
    # frame times that segments do not drive: the fitted cost says so
    m = bench_auto_edges.cost_model(_rows(seg=0.0))
    assert m["segment_units_fitted"] == pytest.approx(0.0, abs=1e-9)


def test_lattice_work_counts_the_proxys_own_lattice():
    # two nets side by side along x (2 and 3 units), a 2 x 1 x 1 lattice of unit cells
    def net(h, x0):
        return Net(W1=np.ones((h, 3)), b1=np.zeros(h), w2=np.ones(h), b2=0.0,
                   lo=np.array([x0, 0.0, 0.0]), hi=np.array([x0 + 1.0, 1.0, 1.0]))
    w = bench_auto_edges.lattice_work(Proxy(np.eye(4), (2, 1, 1), [net(2, 0.0), net(3, 1.0)]))
    assert w["units"] == pytest.approx((5 + 2.5 + 2.5) / 3) and w["segments"] == pytest.approx((2 + 1 + 1) / 3)
    assert w["cells"] == pytest.approx((2 + 1 + 1) / 3)
    assert w["kernel_cost"] == pytest.approx(w["units"] + train.SEGMENT_UNITS * w["segments"]
                                             + train.CELL_UNITS * w["cells"])
