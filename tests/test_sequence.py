"""The frame-range fit (qnet_addon.fitting.sequence.fit_frames): the one loop behind
``fit --frames``, the panel's range fit and a farm's chunks.

Most tests give it synthetic frames and a stand-in fit (instant, records what it was
given); the last ones run the real trainer on tiny grids with iteration caps.
"""
import threading

import numpy as np
import pytest

from qnet_addon import Volume
from qnet_addon.errors import CacheError, FitCancelled, FitError, VolumeError
from qnet_addon.fitting.sequence import ROW_KEYS, fit_frames
from qnet_addon.proxy import Net, Proxy, ProxySequence


def _volume(frame, n=10, empty=False):
    x = np.stack(np.meshgrid(*[np.arange(n, dtype=np.float64)] * 3, indexing="ij"), axis=-1)
    centre = np.array([4.0 + 0.3 * frame, 4.5, 5.0])
    d = 0.5 * np.exp(-((x - centre) ** 2).sum(-1) / 6.0) * (1 + 0.1 * frame)
    d[d < 1e-3] = 0.0
    if empty:
        d[:] = 0.0
    m = np.diag([0.1, 0.1, 0.1, 1.0])
    return Volume(d.astype(np.float32), m, {"frame": frame, "domain": "Dom", "source": f"f{frame}.vdb"})


class FakeFit:
    """Stands in for fitting.train.fit: reports progress twice, records its arguments."""

    def __init__(self, fail_at=None, on_progress=None):
        self.calls, self.fail_at, self.on_progress = [], fail_at, on_progress

    def __call__(self, vol, kwargs, progress, cancel, warm_start):
        frame = vol.meta["frame"]
        self.calls.append({"frame": frame, "kwargs": dict(kwargs), "warm": warm_start})
        if frame == self.fail_at:
            raise FitError("neurons must be at least 1; give --neurons 1 or more.")
        for it, (el, eta) in enumerate(((0.1, 0.9), (0.6, 0.4)), start=1):
            progress({"stage": "training", "iteration": it, "rmse": 0.1 / it, "elapsed": el, "eta": eta})
            if self.on_progress:
                self.on_progress(frame, it, cancel)
        shape = vol.density.shape
        peak = float(vol.density.max())
        net = Net(W1=np.zeros((2, 3)), b1=np.zeros(2), w2=np.zeros(2), b2=0.0, lo=[-0.5] * 3,
                  hi=np.array(shape) - 0.5)
        return Proxy(index_to_world=vol.index_to_world, shape=shape, nets=[net], meta={
            **vol.meta, "training": {"rmse": 0.01 * frame, "rmse_rel": 0.01 * frame / peak, "max_density": peak},
            "target_rmse": kwargs.get("target_rmse"), "target_met": frame != 3, "render_cost": 4.0,
            "seconds": 0.6, "seconds_budget": kwargs.get("seconds"),
            **({"auto_search": {"stopped": "float cap", "max_floats": 40}} if frame == 3 else {})})


def test_every_frame_fitted_in_order_each_from_the_previous_proxy():
    fake, reports = FakeFit(), []
    res = fit_frames(_volume, [5, 6, 7], {"seconds": 1.0, "target_fraction": 0.03, "neurons": 8},
                     progress=reports.append, fit=fake, meta={"source": "scene.blend"})
    seq = res.sequence
    assert isinstance(seq, ProxySequence) and seq.frames == [5, 6, 7] and res.fitted == [5, 6, 7]
    # the warm chain: none for the first frame, then each frame's own predecessor
    assert [c["warm"] for c in fake.calls] == [None, seq.proxy_for(5), seq.proxy_for(6)]
    assert [seq.proxy_for(f).meta["warm_started"] for f in (5, 6, 7)] == [False, True, True]
    # target_fraction: each frame's target from its own peak; the other settings passed as they are
    for c in fake.calls:
        peak = float(_volume(c["frame"]).density.max())
        assert c["kwargs"] == {"seconds": 1.0, "neurons": 8, "target_rmse": pytest.approx(0.03 * peak)}
    for f in (5, 6, 7):
        assert seq.proxy_for(f).meta["frame"] == f and seq.proxy_for(f).meta["source"] == "scene.blend"
    assert seq.meta["frames"] == [5, 6, 7] and seq.meta["domain"] == "Dom" and seq.meta["source"] == "scene.blend"
    assert seq.meta["frames_failed"] == [] and seq.meta["seconds_per_frame"] == 1.0
    # one row per frame, with the figures the panel, the CLI and a farm show
    assert [r["frame"] for r in res.rows] == [5, 6, 7]
    for r in res.rows:
        assert set(r) == set(ROW_KEYS)
        assert r["floats"] == seq.proxy_for(r["frame"]).n_floats() and r["voxels"] == 1000
        assert r["render_cost"] == 4.0 and r["rmse"] == pytest.approx(0.01 * r["frame"])
    assert [r["target_met"] for r in res.rows] == [True, True, True] and res.last is seq.proxy_for(7)


def test_progress_names_the_frame_and_runs_to_the_end_of_the_range():
    reports = []
    fit_frames(_volume, [1, 2, 3, 4], {"seconds": 1.0}, progress=reports.append, fit=FakeFit())
    assert all(r["frames"] == 4 for r in reports)
    by_frame = [[r for r in reports if r["frame"] == f] for f in (1, 2, 3, 4)]
    for k, rs in enumerate(by_frame, start=1):
        assert [r["stage"] for r in rs] == ["reading", "training", "training", "fitted"]
        assert all(r["frame_index"] == k for r in rs)
        assert rs[-1]["done"] == k and rs[-1]["row"]["frame"] == k
        assert [r["iteration"] for r in rs[1:3]] == [1, 2]          # the fit's own figures pass through
        assert rs[2]["frame_elapsed"] == pytest.approx(0.6, abs=0.05) and rs[2]["frame_eta"] == 0.4
    fractions = [r["fraction"] for r in reports]
    assert fractions == sorted(fractions) and fractions[0] == 0.0 and fractions[-1] == 1.0
    assert all(r["eta"] >= 0 for r in reports) and reports[-1]["eta"] == 0.0
    # the range's time left counts the frames still to come: more while frame 1 fits than while frame 4 does
    assert by_frame[0][2]["eta"] > by_frame[3][2]["eta"]
    elapsed = [r["elapsed"] for r in reports]
    assert elapsed == sorted(elapsed)


def test_a_chunk_continues_from_the_proxy_of_the_chunk_before():
    fake = FakeFit()
    first = fit_frames(_volume, [1, 2], {"seconds": 1.0}, fit=fake)
    second = fit_frames(_volume, [3, 4], {"seconds": 1.0}, warm=first.last, fit=fake)
    assert fake.calls[2]["warm"] is first.last and second.rows[0]["warm_started"] is True
    assert second.sequence.meta["warm_first"] is True and first.sequence.meta["warm_first"] is False
    joined = ProxySequence({**first.sequence.proxies, **second.sequence.proxies})
    assert joined.frames == [1, 2, 3, 4]


def test_a_frame_that_cannot_be_read_is_reported_and_the_range_goes_on():
    def load(f):
        if f == 2:
            raise CacheError("Frame 2 is not in the cache of 'Dom' (cached frames: 1, 3-4); bake it or pick a cached frame.")
        return _volume(f, empty=(f == 3))

    fake, reports, seen = FakeFit(), [], []
    res = fit_frames(load, [1, 2, 3, 4], {"seconds": 1.0}, progress=reports.append, fit=fake,
                     on_frame=lambda row, proxy, vol: seen.append((row["frame"], proxy is None)))
    assert res.fitted == [1, 4] and res.sequence.frames == [1, 4]
    assert seen == [(1, False), (2, True), (3, True), (4, False)]
    failed = {r["frame"]: r for r in res.failed}
    assert failed[2]["error"].startswith("Frame 2 is not in the cache of 'Dom'") and failed[2]["error_type"] == "CacheError"
    assert "is empty (no smoke)" in failed[3]["error"] and "frame 3" in failed[3]["error"]
    assert [r["frame"] for r in reports if r["stage"] == "frame failed"] == [2, 3]
    assert next(r for r in reports if r["stage"] == "frame failed")["row"] == failed[2]
    assert fake.calls[-1]["warm"] is res.sequence.proxy_for(1)           # frame 4 starts from frame 1
    assert res.sequence.meta["frames_failed"] == [2, 3] and res.sequence.meta["frames_requested"] == [1, 2, 3, 4]
    assert res.sequence.frame_range_text() == "1, 4"
    # no frame readable: the first frame's sentence
    with pytest.raises(CacheError, match="Frame 2 is not in the cache"):
        fit_frames(load, [2, 3], {"seconds": 1.0}, fit=fake)


def test_an_error_that_is_not_the_frames_stops_the_range():
    with pytest.raises(FitError, match="neurons must be at least 1"):
        fit_frames(_volume, [1, 2, 3], {"seconds": 1.0}, fit=FakeFit(fail_at=2))
    with pytest.raises(VolumeError, match="No frames to fit"):
        fit_frames(_volume, [], {"seconds": 1.0}, fit=FakeFit())


@pytest.mark.parametrize("where", ["between", "inside"])
def test_cancel_between_or_inside_frames_returns_nothing(where):
    cancel = threading.Event()

    def on_progress(frame, it, cancel_arg):
        if where == "inside" and frame == 2 and it == 1:
            cancel.set()
        if cancel_arg.is_set():
            raise FitCancelled("The fit was cancelled; nothing was saved.")     # what the real fit does

    def on_frame(row, proxy, vol):
        if where == "between" and row["frame"] == 1:
            cancel.set()

    fake, reports = FakeFit(on_progress=on_progress), []
    with pytest.raises(FitCancelled) as info:
        fit_frames(_volume, [1, 2, 3], {"seconds": 1.0}, progress=reports.append, cancel=cancel, fit=fake,
                   on_frame=on_frame)
    if where == "between":
        assert "before frame 2 (2 of 3)" in str(info.value) and [c["frame"] for c in fake.calls] == [1]
    else:
        assert [c["frame"] for c in fake.calls] == [1, 2]
    assert not [r for r in reports if r["stage"] == "fitted" and r["frame"] > 1]


# ---------------------------------------------------------- the real trainer
def test_real_fits_warm_start_and_a_cancel_inside_the_second_frame():
    pytest.importorskip("torch")
    res = fit_frames(_volume, [0, 1, 2], {"neurons": 8, "seconds": 5.0, "max_iter": 5, "seed": 0})
    seq = res.sequence
    assert seq.frames == [0, 1, 2]
    for f in (0, 1, 2):
        p = seq.proxy_for(f)
        assert p.meta["frame"] == f and p.meta["warm_started"] is (f > 0)
        p.check_matches(_volume(f), f)                  # each frame's proxy stands for that frame
    assert all(r["rmse"] is not None and r["floats"] > 0 for r in res.rows)
    cancel, reports = threading.Event(), []

    def progress(p):
        reports.append(p)
        if p["frame"] == 1 and p["stage"] not in ("reading", "fitted"):
            cancel.set()                                # the fit of frame 1 is under way

    with pytest.raises(FitCancelled):
        fit_frames(_volume, [0, 1, 2], {"neurons": 8, "seconds": 300.0, "max_iter": 20}, progress=progress,
                   cancel=cancel)
    assert {r["frame"] for r in reports} == {0, 1}
    assert [r["frame"] for r in reports if r["stage"] == "fitted"] == [0]


# ------------------------------------------------ what the panel says of a sequence
def test_summary_message_and_refusal_of_an_unfitted_frame():
    from qnet_addon import tasks
    from qnet_addon.errors import ProxyError

    def load(f):
        if f == 9:
            raise CacheError("Frame 9 is not in the cache of 'Dom' (cached frames: 1-8); bake it or pick a cached frame.")
        return _volume(f)

    res = fit_frames(load, [1, 2, 3, 9], {"seconds": 1.0}, fit=FakeFit())    # FakeFit misses the target at 3
    result = {"summary": tasks.model_summary(res.sequence), "rows": res.rows}
    s = result["summary"]
    assert s["frames"] == [1, 2, 3] and s["frame_range"] == "1-3"
    assert s["sequence"]["missed_target"] == [3] and s["sequence"]["worst_frame"] == 3
    level, text = tasks.fit_frames_message("Dom", result)
    assert level == "WARNING"
    assert text.startswith("Fitted 'Dom' frames 1-3 (3 frames) in ")
    assert ("Frame 3 did NOT meet the target error (the model is at its float cap (40 floats) and its error was "
            "no longer falling fast enough to reach the target, so it stopped after 0.6 s of the 1.0 s budget; allow "
            "more floats or a larger target error).") in text
    assert [r.get("shortfall") is None for r in res.rows] == [True, True, False, True]
    assert "Frame 9 could not be fitted (Frame 9 is not in the cache of 'Dom'" in text
    with pytest.raises(ProxyError) as info:
        tasks.model_for_frame(res.sequence, 7)
    assert str(info.value) == ("Frame 7 was not fitted; this proxy sequence holds frames 1-3 — fit a frame range "
                               "that includes frame 7 (Fit > Frames: Scene Range or Custom Range), or render one "
                               "of those frames.")
    assert tasks.model_for_frame(res.sequence, 2) is res.sequence.proxy_for(2)
    clean = fit_frames(_volume, [1, 2], {"seconds": 1.0}, fit=FakeFit())
    level, text = tasks.fit_frames_message("Dom", {"summary": tasks.model_summary(clean.sequence), "rows": clean.rows})
    assert level == "INFO" and "NOT" not in text and "could not" not in text and "cold" not in text
    rows = [dict(r, warm_start_kept=k) for r, k in zip(clean.rows, (None, False))]
    level, text = tasks.fit_frames_message("Dom", {"summary": tasks.model_summary(clean.sequence), "rows": rows})
    assert level == "INFO" and text.endswith(" Frame 2 was fitted cold: the previous frame's nets were still too "
                                             "far from the target after a round.")
