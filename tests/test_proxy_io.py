"""Proxy container: density evaluation, n_floats, exact .npz round trip, clear errors."""
import os
import zipfile

import numpy as np
import pytest

import qnet_addon
from qnet_addon.errors import QNetError
from qnet_addon.proxy import Net, Proxy, ProxyError, load_proxy
from qnet_addon.io.volume import Volume


def _net(rng, h, lo, hi, scale=1.0, shift=0.0):
    return Net(W1=rng.normal(size=(h, 3)) * 3, b1=rng.normal(size=h), w2=rng.normal(size=h),
               b2=float(rng.normal()), lo=lo, hi=hi, y_scale=scale, y_shift=shift)


def _matrix():
    m = np.eye(4)
    m[:3, :3] = [[0.1, 0.02, 0.0], [0.0, 0.12, 0.01], [0.03, 0.0, 0.09]]
    m[:3, 3] = [-1.0, 0.5, 2.0]
    return m


def _bricked(rng):
    nets = []
    for i in range(2):
        for j in range(2):
            for k in range(2):
                lo = np.array([i, j, k]) * 4.0 - 0.5
                nets.append(_net(rng, 5 + i + j + k, lo, lo + 4.0, scale=0.7, shift=0.1))
    meta = {"source": "smoke/cache/fluid_data_0042.vdb", "frame": 42, "grid": "density",
            "bounds": [[-0.5, -0.5, -0.5], [7.5, 7.5, 7.5]], "sizes": [8, 8, 8],
            "training_error": {"rmse": 0.01, "mse": 1e-4, "max": 0.2}, "library_version": qnet_addon.__version__}
    return Proxy(index_to_world=_matrix(), shape=(8, 8, 8), nets=nets, brick_grid=(2, 2, 2), meta=meta)


def test_density_matches_the_formula_inside_and_is_zero_outside():
    rng = np.random.default_rng(1)
    net = _net(rng, 7, [-0.5, -0.5, -0.5], [9.5, 5.5, 3.5], scale=2.0, shift=-0.25)
    p = Proxy(index_to_world=_matrix(), shape=(10, 6, 4), nets=[net])
    x = rng.uniform(-0.5, [9.5, 5.5, 3.5], size=(50, 3))
    u = 2 * (x - net.lo) / (net.hi - net.lo) - 1
    want = -0.25 + 2.0 * (1 / (1 + np.exp(-(u @ net.W1.T + net.b1))) @ net.w2 + net.b2)
    np.testing.assert_allclose(p.density_index(x), want, rtol=1e-13, atol=1e-13)
    # world points map through index_to_world
    xw = x @ p.index_to_world[:3, :3].T + p.index_to_world[:3, 3]
    np.testing.assert_allclose(p.density(xw), want, rtol=1e-11, atol=1e-12)
    # shapes (...,3) -> (...)
    assert p.density_index(x.reshape(5, 10, 3)).shape == (5, 10)
    outside = np.array([[-0.6, 1, 1], [1, 5.6, 1], [1, 1, 3.51], [100, 100, 100]])
    assert np.all(p.density_index(outside) == 0)


def test_bricked_density_picks_the_brick_containing_the_point():
    rng = np.random.default_rng(2)
    p = _bricked(rng)
    x = rng.uniform(-0.5, 7.5, size=(200, 3))
    got = p.density_index(x)
    for n, (xi, g) in enumerate(zip(x, got)):
        owners = [net for net in p.nets if net.contains(xi)]
        assert len(owners) == 1
        assert g == pytest.approx(owners[0].raw(owners[0].to_unit(xi[None]))[0], rel=1e-14, abs=1e-14)


def _file_words(a):
    """What a proxy's arrays store for its nets, in 8-byte words: every float64 one word, the integer
    layout arrays (unit counts, occupancy bits) their bytes / 8 rounded up."""
    floats = [k for k in ("W1", "b1", "w2", "b2", "lo", "hi", "y_scale", "y_shift", "edges_x", "edges_y", "edges_z")
              if k in a]
    assert all(np.asarray(a[k]).dtype == np.float64 for k in floats)
    ints = [k for k in ("hidden", "occupied", "cell") if k in a]
    return sum(int(np.asarray(a[k]).size) for k in floats) + sum(-(-np.asarray(a[k]).nbytes // 8) for k in ints)


def test_n_floats_counts_what_the_file_stores():
    rng = np.random.default_rng(3)
    p = _bricked(rng)
    # a lattice (2 x 2 x 2 cells, 3 planes an axis) with shared scales: weights, the 8 unit
    # counts (one byte each: one word), the 8 occupancy bits (one word), the 9 planes and the 2 scales
    assert p.lattice() is not None
    assert p.n_floats() == sum(5 * n.hidden + 1 for n in p.nets) + 1 + 1 + 9 + 2
    single = Proxy(np.eye(4), (4, 4, 4), [_net(rng, 128, [-0.5] * 3, [3.5] * 3)])
    assert single.n_floats() == 5 * 128 + 1 + 1 + 1 + 6 + 2
    # a net of more than 255 units: two bytes for each unit count
    wide = Proxy(np.eye(4), (8, 8, 8), [_net(rng, 300, [-0.5] * 3, [3.5, 7.5, 7.5]),
                                        _net(rng, 2, [3.5, -0.5, -0.5], [7.5, 7.5, 7.5])])
    assert wide._arrays()["hidden"].dtype == np.uint16
    assert wide.n_floats() == (1501 + 11) + 1 + 1 + (3 + 2 + 2) + 2
    # boxes that are not one lattice cell each (or scales that differ) store a box and scales per net
    loose = Proxy(np.eye(4), (8, 8, 8), [_net(rng, 3, [-0.5] * 3, [3.5] * 3), _net(rng, 4, [3.5, -0.5, -0.5], [7.5, 1.5, 7.5])])
    assert loose.lattice() is None and loose.n_floats() == (15 + 1 + 8) + (20 + 1 + 8) + 1
    scaled = Proxy(np.eye(4), (8, 8, 8), [_net(rng, 3, [-0.5] * 3, [3.5] * 3, scale=1.0),
                                          _net(rng, 3, [3.5, -0.5, -0.5], [7.5, 3.5, 3.5], scale=2.0)])
    assert scaled.lattice() is None and scaled.n_floats() == 2 * (15 + 1 + 8) + 1
    # files store exactly that many words for the nets
    for q in (p, single, wide, loose, scaled):
        assert _file_words(q._arrays()) == q.n_floats()


def test_the_fitters_float_accounting_is_the_files():
    """train's per-net and lattice counts (what the auto search holds under its float cap) add
    up to Proxy.n_floats for any mix of unit counts, on lattices of any size (empty cells included;
    a proxy's lattice is the planes its nets touch, so where the outer cells are empty it counts less)."""
    from qnet_addon.fitting import train
    rng = np.random.default_rng(5)
    for cells, units in (((2, 2, 2), [1, 2, 3, 4, 6, 8, 12, 16]), ((3, 1, 1), [300, 0, 2]), ((3, 1, 1), [2, 3, 0]),
                         ((4, 5, 7), list(rng.choice([0, 1, 2, 3, 4, 6, 8], size=140)))):
        edges = [np.arange(n + 1) * 4.0 - 0.5 for n in cells]
        nets = []
        for c, h in enumerate(units):
            if h == 0:
                continue
            i = np.unravel_index(c, cells)
            lo = [e[j] for e, j in zip(edges, i)]
            hi = [e[j + 1] for e, j in zip(edges, i)]
            nets.append(_net(rng, int(h), lo, hi))
        p = Proxy(np.eye(4), tuple(4 * n for n in cells), nets)
        lat = p.lattice()
        assert lat is not None and p.n_floats() == _file_words(p._arrays())
        fitter = train._nets_floats(units) + train._lattice_floats(cells)
        if tuple(len(e) - 1 for e in lat[0]) == cells:
            assert p.n_floats() == fitter
        else:
            assert units[-1] == 0 and p.n_floats() < fitter


def test_save_load_round_trips_exactly(tmp_path):
    rng = np.random.default_rng(4)
    p = _bricked(rng)
    path = tmp_path / "sub" / "proxy.npz"
    p.save(path)
    assert sorted(os.listdir(path.parent)) == ["proxy.npz"]  # no temp file left behind
    q = load_proxy(path)
    assert q.shape == p.shape and q.brick_grid == p.brick_grid and q.meta == p.meta
    assert q.index_to_world.tobytes() == p.index_to_world.tobytes()
    assert len(q.nets) == len(p.nets)
    for a, b in zip(p.nets, q.nets):
        for key in ("W1", "b1", "w2", "lo", "hi"):
            assert getattr(a, key).dtype == getattr(b, key).dtype == np.float64
            assert getattr(a, key).tobytes() == getattr(b, key).tobytes()
        for key in ("b2", "y_scale", "y_shift"):
            assert getattr(a, key) == getattr(b, key)
    x = rng.uniform(-1, 8, size=(100, 3))
    assert np.array_equal(p.density_index(x), q.density_index(x))
    # and the file has no pickled objects
    with np.load(path, allow_pickle=False) as z:
        assert str(z["qnet_format"]) == "qnet-proxy"
        assert int(z["qnet_format_version"]) == 3 and str(z["layout"]) == "lattice"
        assert z["hidden"].dtype == np.uint8 and z["occupied"].dtype == np.uint8
        assert str(z["library_version"]) == qnet_addon.__version__
        assert "lo" not in z.files and "hi" not in z.files


def _v1_arrays(p):
    """The arrays a version 1 file held for proxy ``p`` (per-net boxes and scales)."""
    a = {k: v for k, v in p._arrays().items()
         if k not in ("layout", "edges_x", "edges_y", "edges_z", "occupied", "y_scale", "y_shift")}
    a.update(qnet_format_version=np.array(1), hidden=a["hidden"].astype(np.int64), lo=np.array([n.lo for n in p.nets]), hi=np.array([n.hi for n in p.nets]),
             y_scale=np.array([n.y_scale for n in p.nets]), y_shift=np.array([n.y_shift for n in p.nets]))
    return a


def _one_frame_sequence(path, version, frame, arrays):
    """Write a proxy sequence file of format ``version`` holding ``frame``, whose proxy has ``arrays``."""
    seq = {"qnet_format": np.array("qnet-proxy-sequence"), "qnet_format_version": np.array(version),
           "frames": np.array([frame]), "meta_json": np.array("{}")}
    seq.update({f"frame{frame}/{k}": v for k, v in arrays.items() if not k.startswith("qnet_format")})
    np.savez(path, **seq)


def _v2_arrays(p):
    """The arrays a version 2 file held for the lattice proxy ``p``: int64 unit counts, one int64 cell per net."""
    a = {k: v for k, v in p._arrays().items() if k != "occupied"}
    nets = p.nets      # in the proxy's own order (version 3 files list them in cell order)
    a.update(qnet_format_version=np.array(2), hidden=np.array([n.hidden for n in nets], dtype=np.int64),
             cell=p.lattice()[1], W1=np.concatenate([n.W1 for n in nets]), b1=np.concatenate([n.b1 for n in nets]),
             w2=np.concatenate([n.w2 for n in nets]), b2=np.array([n.b2 for n in nets]))
    return a


def test_version_2_files_still_load(tmp_path):
    from qnet_addon.proxy import ProxySequence, load_model
    rng = np.random.default_rng(43)
    p = _bricked(rng)
    # nets listed out of cell order, as a version 2 file could hold them
    p = Proxy(p.index_to_world, p.shape, p.nets[::-1], brick_grid=p.brick_grid, meta=p.meta)
    np.savez(tmp_path / "v2.npz", **_v2_arrays(p))
    q = load_proxy(tmp_path / "v2.npz")
    x = rng.uniform(-1, 8, size=(300, 3))
    assert np.array_equal(p.density_index(x), q.density_index(x)) and q.meta == p.meta
    assert q.n_floats() == p.n_floats()
    _one_frame_sequence(tmp_path / "seq2.npz", 2, 3, _v2_arrays(p))
    s = load_model(tmp_path / "seq2.npz")
    assert isinstance(s, ProxySequence) and np.array_equal(s.proxy_for(3).density_index(x), p.density_index(x))
    # saved again, it is a version 3 file with its nets in cell order, the same density
    q.save(tmp_path / "v3.npz")
    r = load_proxy(tmp_path / "v3.npz")
    assert np.array_equal(r.lattice()[1], np.arange(8)) and np.array_equal(r.density_index(x), p.density_index(x))


def test_version_1_files_and_the_boxes_layout_still_load(tmp_path):
    from qnet_addon.proxy import ProxySequence, load_model
    rng = np.random.default_rng(41)
    p = _bricked(rng)
    np.savez(tmp_path / "v1.npz", **_v1_arrays(p))
    q = load_proxy(tmp_path / "v1.npz")
    x = rng.uniform(-1, 8, size=(300, 3))
    assert np.array_equal(p.density_index(x), q.density_index(x)) and q.meta == p.meta
    # a version 1 sequence: its frames in the version 1 layout
    _one_frame_sequence(tmp_path / "seq1.npz", 1, 7, _v1_arrays(p))
    s = load_model(tmp_path / "seq1.npz")
    assert isinstance(s, ProxySequence) and np.array_equal(s.proxy_for(7).density_index(x), p.density_index(x))
    # a proxy whose boxes are no lattice round-trips in the boxes layout
    loose = Proxy(np.eye(4), (8, 8, 8), [_net(rng, 3, [-0.5] * 3, [3.5] * 3), _net(rng, 4, [3.5, -0.5, -0.5], [7.5, 1.5, 7.5])])
    loose.save(tmp_path / "loose.npz")
    with np.load(tmp_path / "loose.npz") as z:
        assert str(z["layout"]) == "boxes"
    back = load_proxy(tmp_path / "loose.npz")
    assert np.array_equal(back.density_index(x), loose.density_index(x))


def test_a_damaged_lattice_is_refused(tmp_path):
    rng = np.random.default_rng(42)
    p = _bricked(rng)
    a = p._arrays()
    v2 = _v2_arrays(p)
    occ = a["occupied"]
    for name, bad in {"cell out of range (version 2)": dict(v2, cell=v2["cell"] + 100),
                      "a cell too few": dict(a, occupied=occ & np.uint8(0x7F)),
                      "bits past the lattice": dict(a, occupied=np.concatenate([occ, [np.uint8(1)]])),
                      "occupancy not bytes": dict(a, occupied=occ.astype(np.int64)),
                      "unit counts not integers": dict(a, hidden=a["hidden"].astype(np.float64)),
                      "unsorted planes": dict(a, edges_x=a["edges_x"][::-1]),
                      "layout": dict(a, layout=np.array("spiral")),
                      "no cells": {k: v for k, v in a.items() if k != "occupied"}}.items():
        np.savez(tmp_path / "bad.npz", **bad)
        with pytest.raises(ProxyError, match="damaged Q-Net proxy file") as e:
            load_proxy(tmp_path / "bad.npz")
        assert "\n" not in str(e.value), name


def test_single_net_round_trip_keeps_brick_grid_none(tmp_path):
    rng = np.random.default_rng(5)
    p = Proxy(_matrix(), (3, 4, 5), [_net(rng, 3, [-0.5] * 3, [2.5, 3.5, 4.5])], meta={"frame": 1})
    p.save(tmp_path / "p.npz")
    q = load_proxy(tmp_path / "p.npz")
    assert q.brick_grid is None and q.meta == {"frame": 1}


def test_meta_with_numpy_values_is_saved_as_json(tmp_path):
    rng = np.random.default_rng(6)
    p = Proxy(np.eye(4), (2, 2, 2), [_net(rng, 2, [-0.5] * 3, [1.5] * 3)],
              meta={"rmse": np.float32(0.5), "sizes": np.array([2, 2, 2])})
    p.save(tmp_path / "p.npz")
    assert load_proxy(tmp_path / "p.npz").meta == {"rmse": 0.5, "sizes": [2, 2, 2]}
    # tuples become lists at construction, so the in-memory meta equals the loaded one
    p = Proxy(np.eye(4), (2, 2, 2), [_net(rng, 2, [-0.5] * 3, [1.5] * 3)], meta={"grid": (4, 4, 4), "nested": {"a": (1,)}})
    p.save(tmp_path / "t.npz")
    assert p.meta == {"grid": [4, 4, 4], "nested": {"a": [1]}} == load_proxy(tmp_path / "t.npz").meta
    with pytest.raises(ProxyError, match="JSON"):
        Proxy(np.eye(4), (2, 2, 2), [_net(rng, 2, [-0.5] * 3, [1.5] * 3)], meta={"bad": object()})


def test_a_volume_npz_is_not_a_proxy(tmp_path):
    v = Volume(np.ones((2, 2, 2), np.float32), np.eye(4))
    v.save(tmp_path / "vol.npz")
    with pytest.raises(ProxyError, match=r"is not a Q-Net proxy file \(missing 'qnet_format'\); fit a model first with `python -m qnet_addon fit`"):
        load_proxy(tmp_path / "vol.npz")


def test_random_bytes_truncated_and_missing_files_give_proxy_error(tmp_path):
    rng = np.random.default_rng(7)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(rng.integers(0, 256, 4000, dtype=np.uint8).tobytes())
    with pytest.raises(ProxyError):
        load_proxy(junk)
    good = tmp_path / "good.npz"
    _bricked(rng).save(good)
    data = good.read_bytes()
    for cut in (10, len(data) // 2, len(data) - 30):
        bad = tmp_path / f"cut{cut}.npz"
        bad.write_bytes(data[:cut])
        with pytest.raises(ProxyError) as e:
            load_proxy(bad)
        assert isinstance(e.value, QNetError) and "\n" not in str(e.value)
    with pytest.raises(ProxyError, match="does not exist"):
        load_proxy(tmp_path / "nope.npz")


def test_foreign_marker_wrong_version_and_damaged_arrays(tmp_path):
    rng = np.random.default_rng(8)
    arrays = _bricked(rng)._arrays()
    cases = {
        "marker": dict(arrays, qnet_format=np.array("something-else")),
        "version": dict(arrays, qnet_format_version=np.array(99)),
        "missing": {k: v for k, v in arrays.items() if k != "W1"},
        "shapes": dict(arrays, W1=arrays["W1"][:-1]),
        "nan": dict(arrays, w2=np.full_like(arrays["w2"], np.nan)),
        "meta": dict(arrays, meta_json=np.array("{not json")),
    }
    for name, arr in cases.items():
        path = tmp_path / f"{name}.npz"
        np.savez(path, **arr)
        with pytest.raises(ProxyError):
            load_proxy(path)
    # a pickled object array is refused, not executed
    path = tmp_path / "pickle.npz"
    np.savez(path, **dict(arrays, meta_json=np.array([{"a": 1}], dtype=object)))
    with pytest.raises(ProxyError):
        load_proxy(path)
    assert zipfile.is_zipfile(path)


def test_invalid_nets_are_refused():
    with pytest.raises(ProxyError):
        Net(W1=np.zeros((3, 2)), b1=np.zeros(3), w2=np.zeros(3), b2=0, lo=[0] * 3, hi=[1] * 3)
    with pytest.raises(ProxyError):
        Net(W1=np.zeros((3, 3)), b1=np.zeros(3), w2=np.zeros(3), b2=0, lo=[0] * 3, hi=[1, 0, 1])
    rng = np.random.default_rng(9)
    two = [_net(rng, 2, [0] * 3, [1] * 3), _net(rng, 2, [1, 0, 0], [2, 1, 1])]
    with pytest.raises(ProxyError):  # more nets than bricks
        Proxy(np.eye(4), (2, 2, 2), two, brick_grid=(1, 1, 1))
    with pytest.raises(ProxyError):
        Proxy(np.eye(4), (2, 2, 2), two, brick_grid=(2, 0, 1))
    # Fewer nets than bricks: empty bricks are stored as nothing.
    assert Proxy(np.eye(4), (2, 2, 2), two[:1], brick_grid=(2, 1, 1)).brick_grid == (2, 1, 1)


# ------------------------------------------------------------ sequences
def test_proxy_sequence_round_trips_and_picks_each_frame(tmp_path):
    from qnet_addon.proxy import ProxySequence, load_model
    rng = np.random.default_rng(7)
    single = Proxy(index_to_world=np.eye(4), shape=(6, 6, 6), nets=[_net(rng, 4, [-0.5] * 3, [5.5] * 3)],
                   meta={"frame": 3})
    seq = ProxySequence({3: single, 4: _bricked(rng)}, meta={"frames": [3, 4]})
    path = tmp_path / "seq.npz"
    seq.save(path)
    back = load_model(path)
    assert isinstance(back, ProxySequence) and back.frames == [3, 4] and back.meta == {"frames": [3, 4]}
    pts = rng.uniform(-1, 8, (200, 3))
    for f in (3, 4):
        p, q = seq.proxy_for(f), back.proxy_for(f)
        np.testing.assert_array_equal(q.density_index(pts), p.density_index(pts))
        np.testing.assert_array_equal(q.index_to_world, p.index_to_world)
        assert q.meta == p.meta and q.brick_grid == p.brick_grid and q.hidden == p.hidden
    with pytest.raises(ProxyError, match=r"Frame 5 was not fitted; this proxy sequence holds frames 3-4"):
        back.proxy_for(5)
    # a single-frame file is still a single-frame file; load_proxy refuses a sequence in one sentence
    single.save(tmp_path / "one.npz")
    assert isinstance(load_model(tmp_path / "one.npz"), Proxy)
    with pytest.raises(ProxyError, match="proxy sequence of frames 3-4"):
        load_proxy(path)


def test_proxy_sequence_of_a_future_version_is_refused(tmp_path):
    from qnet_addon.proxy import ProxySequence, load_model
    rng = np.random.default_rng(8)
    seq = ProxySequence({1: _bricked(rng)})
    arrays = seq._arrays()
    arrays["qnet_format_version"] = np.array(99)
    np.savez(tmp_path / "future.npz", **arrays)
    with pytest.raises(ProxyError, match="proxy sequence of format version 99") as e:
        load_model(tmp_path / "future.npz")
    assert "reads versions 1, 2 and 3; refit it" in str(e.value)
