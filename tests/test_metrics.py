"""qnet_addon.metrics: hand-computed examples for every reported figure."""
import json
import math

import numpy as np
import pytest

from qnet_addon import metrics
from qnet_addon.errors import QNetError
from qnet_addon.metrics import (SLACKS, colormap, error_maps, mre, overlay, relative_error_map, summary,
                                transmittance_error_map)

TAU_REF = np.array([[0.0, 1.0], [2.0, 0.5]])
TAU = np.array([[0.1, 1.2], [1.5, 0.5]])


def test_slacks_are_the_reported_ones():
    assert SLACKS == (0.01, 0.05, 0.1, 0.15)


def test_relative_error_map_by_hand():
    e = relative_error_map(TAU, TAU_REF, 0.1)
    # |0.1-0|/0.1, |1.2-1|/1.1, |1.5-2|/2.1, 0/0.6
    np.testing.assert_allclose(e, [[1.0, 0.2 / 1.1], [0.5 / 2.1, 0.0]], rtol=1e-14)
    assert e.shape == (2, 2) and e.dtype == np.float64


def test_relative_error_slack_where_reference_is_zero():
    ref = np.zeros(3)
    tau = np.array([0.0, 0.02, 0.3])
    for s in SLACKS:
        np.testing.assert_allclose(relative_error_map(tau, ref, s), tau / s, rtol=1e-15)
    # a bigger slack never increases the error
    e = [relative_error_map(TAU, TAU_REF, s) for s in SLACKS]
    for a, b in zip(e, e[1:]):
        assert np.all(b <= a)


def test_relative_error_rejects_bad_slack_and_denominators():
    for s in (0.0, -0.1, np.nan, np.inf):
        with pytest.raises(QNetError, match="slack"):
            relative_error_map(TAU, TAU_REF, s)
    with pytest.raises(QNetError, match="tau_ref \\+ slack"):
        relative_error_map([0.0], [-0.2], 0.1)


def test_mre_mean_and_population_std_by_hand():
    tau = np.array([0.0, 0.0, 0.0, 0.0])
    ref = np.array([0.9, 0.9, 0.4, 0.4])  # with slack 0.1: errors 0.9, 0.9, 0.8, 0.8
    mean, std = mre(tau, ref, 0.1)
    assert mean == pytest.approx(0.85, abs=1e-15)
    assert std == pytest.approx(0.05, abs=1e-15)  # population std: sqrt(mean((e - 0.85)^2))
    assert isinstance(mean, float) and isinstance(std, float)
    mean, std = mre(tau, ref, 0.1, mask=np.array([True, False, True, False]))
    assert mean == pytest.approx(0.85) and std == pytest.approx(0.05)
    mean, std = mre(tau, ref, 0.1, mask=np.array([True, True, False, False]))
    assert mean == pytest.approx(0.9) and std == pytest.approx(0.0, abs=1e-15)


def test_transmittance_error_map_by_hand():
    e = transmittance_error_map(TAU, TAU_REF)
    expect = np.abs(np.exp(-TAU) - np.exp(-TAU_REF))
    np.testing.assert_allclose(e, expect, rtol=1e-15)
    assert e[0, 0] == pytest.approx(1 - math.exp(-0.1), rel=1e-15)
    assert e[1, 1] == 0.0
    # huge tau: T = 0, no overflow warning, error bounded by 1
    big = transmittance_error_map([1e6, -0.0], [0.0, 0.0])
    assert big.tolist() == [1.0, 0.0]


def test_summary_by_hand():
    s = summary(TAU, TAU_REF)
    diff = np.array([0.1, 0.2, -0.5, 0.0])
    terr = np.abs(np.exp(-TAU) - np.exp(-TAU_REF)).reshape(-1)
    assert s["n_pixels"] == 4 and isinstance(s["n_pixels"], int)
    assert s["tau_rmse"] == pytest.approx(math.sqrt(np.mean(diff ** 2)), rel=1e-14)
    assert s["tau_rmse"] == pytest.approx(math.sqrt(0.30 / 4), rel=1e-14)
    assert s["tau_max_abs_error"] == pytest.approx(0.5, rel=1e-14)
    assert s["tau_ref_max"] == 2.0 and s["tau_max"] == 1.5
    assert s["T_err_mean"] == pytest.approx(terr.mean(), rel=1e-14)
    assert s["T_err_max"] == pytest.approx(terr.max(), rel=1e-14)
    # p99 of 4 values: position 0.99 * 3 = 2.97 in the sorted values
    srt = np.sort(terr)
    assert s["T_err_p99"] == pytest.approx(srt[2] + 0.97 * (srt[3] - srt[2]), rel=1e-14)
    # mre keys for every slack
    e01 = np.array([1.0, 0.2 / 1.1, 0.5 / 2.1, 0.0])
    assert s["mre_0.1"] == pytest.approx(e01.mean(), rel=1e-14)
    assert s["mre_std_0.1"] == pytest.approx(e01.std(), rel=1e-14)
    for sl in SLACKS:
        m, sd = mre(TAU, TAU_REF, sl)
        assert s[f"mre_{sl:g}"] == m and s[f"mre_std_{sl:g}"] == sd
    assert set(s) == ({f"mre_{k:g}" for k in SLACKS} | {f"mre_std_{k:g}" for k in SLACKS}
                      | {"tau_rmse", "tau_max_abs_error", "tau_ref_max", "tau_max", "T_err_mean",
                         "T_err_p99", "T_err_max", "n_pixels"})
    # JSON-serialisable, NaN-free, plain Python numbers
    text = json.dumps(s, allow_nan=False)
    assert json.loads(text) == s
    assert all(type(v) in (float, int) for v in s.values())


def test_summary_p99_by_definition_on_101_values():
    ref = np.zeros(101)
    tau = -np.log1p(-np.linspace(0, 1, 101) * 0.999)  # T errors: 0, 0.00999, ..., 0.999
    s = summary(tau, ref)
    terr = np.linspace(0, 1, 101) * 0.999
    # sorted position 0.99 * 100 = 99 exactly: the 100th smallest value
    assert s["T_err_p99"] == pytest.approx(terr[99], rel=1e-12)
    assert s["T_err_max"] == pytest.approx(0.999, rel=1e-12)


def test_summary_with_mask_and_empty_mask():
    mask = np.array([[False, True], [True, False]])
    s = summary(TAU, TAU_REF, mask=mask)
    assert s["n_pixels"] == 2
    assert s["tau_max_abs_error"] == pytest.approx(0.5)
    assert s["tau_ref_max"] == 2.0
    assert s["mre_0.1"] == pytest.approx((0.2 / 1.1 + 0.5 / 2.1) / 2, rel=1e-14)
    e = summary(TAU, TAU_REF, mask=np.zeros((2, 2), bool))
    assert e["n_pixels"] == 0 and all(v == 0 for v in e.values())
    json.dumps(e, allow_nan=False)
    with pytest.raises(QNetError, match="mask"):
        summary(TAU, TAU_REF, mask=np.ones((3, 2), bool))
    with pytest.raises(QNetError, match="boolean"):
        summary(TAU, TAU_REF, mask=np.ones((2, 2)))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_and_inf_inputs_are_rejected(bad):
    t = TAU.copy()
    t[1, 0] = bad
    for f in (lambda: summary(t, TAU_REF), lambda: summary(TAU, t), lambda: mre(t, TAU_REF, 0.1),
              lambda: relative_error_map(TAU, t, 0.1), lambda: transmittance_error_map(t, TAU_REF),
              lambda: error_maps(t, TAU_REF)):
        with pytest.raises(QNetError, match="NaN or infinite"):
            f()


def test_shape_mismatch_rejected():
    with pytest.raises(QNetError, match="shape"):
        summary(np.zeros((2, 3)), np.zeros((3, 2)))
    with pytest.raises(QNetError, match="shape"):
        relative_error_map(np.zeros(4), np.zeros((2, 2)), 0.1)


def test_error_maps_shapes_and_values():
    maps = error_maps(TAU, TAU_REF)
    assert set(maps) == {"relative_error", "tau_abs_error", "T_error"}
    for v in maps.values():
        assert v.shape == (2, 2) and v.dtype == np.float64
    np.testing.assert_allclose(maps["relative_error"], relative_error_map(TAU, TAU_REF, 0.1))
    np.testing.assert_allclose(maps["tau_abs_error"], [[0.1, 0.2], [0.5, 0.0]], rtol=1e-14, atol=1e-16)
    np.testing.assert_allclose(maps["T_error"], transmittance_error_map(TAU, TAU_REF))
    m2 = error_maps(TAU, TAU_REF, slack=0.01)
    assert m2["relative_error"][0, 0] == pytest.approx(10.0)


def _luminance(rgb):
    lin = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
    return lin @ np.array([0.2126, 0.7152, 0.0722])


@pytest.mark.parametrize("name", sorted(metrics.COLORMAPS))
def test_colormap_range_shape_and_perceptual_order(name):
    table = metrics.COLORMAPS[name]
    v = np.linspace(-1, 3, 12 * 10).reshape(12, 10)
    rgb = colormap(v, 0.0, 2.0, name=name)
    assert rgb.shape == (12, 10, 3) and rgb.dtype == np.float64
    assert rgb.min() >= 0.0 and rgb.max() <= 1.0
    # clipped ends are the table's end colours, midpoint is the middle entry
    np.testing.assert_allclose(colormap(np.array([-5.0, 0.0]), 0, 2, name), table[[0, 0]])
    np.testing.assert_allclose(colormap(np.array([2.0, 9.0]), 0, 2, name), table[[-1, -1]])
    np.testing.assert_allclose(colormap(np.array([1.0]), 0, 2, name)[0], table[5], atol=1e-15)
    # perceptual: luminance increases monotonically along the map
    lum = _luminance(colormap(np.linspace(0, 1, 200), 0, 1, name))
    assert np.all(np.diff(lum) > 0)


def test_colormap_viridis_known_colours_and_degenerate_range():
    # matplotlib's viridis(0) ~ (0.267, 0.005, 0.329), viridis(1) ~ (0.993, 0.906, 0.144)
    np.testing.assert_allclose(colormap(np.array(0.0), 0, 1), [0.267, 0.004, 0.329], atol=3e-3)
    np.testing.assert_allclose(colormap(np.array(1.0), 0, 1), [0.993, 0.906, 0.144], atol=3e-3)
    assert colormap(np.array(0.0), 0, 1).shape == (3,)
    out = colormap(np.array([0.0, 0.5, 1.0]), 0.5, 0.5)
    t = metrics.COLORMAPS["viridis"]
    np.testing.assert_allclose(out, t[[0, 0, -1]])
    with pytest.raises(QNetError):
        colormap(np.zeros(2), 1.0, 0.0)
    with pytest.raises(QNetError):
        colormap(np.array([np.nan]), 0.0, 1.0)
    with pytest.raises(QNetError, match="Unknown colormap"):
        colormap(np.zeros(2), 0, 1, name="jet")


def test_overlay_blends_by_hand():
    base = np.array([[0.0, 1.0], [0.5, 0.25]])
    err = np.zeros((2, 2, 3))
    err[..., 0] = 1.0  # pure red
    out = overlay(base, err, 0.25)
    assert out.shape == (2, 2, 3)
    np.testing.assert_allclose(out[0, 1], [1.0, 0.75, 0.75])
    np.testing.assert_allclose(out[1, 0], [0.625, 0.375, 0.375])
    np.testing.assert_allclose(overlay(base, err, 0.0)[..., 1], base)
    np.testing.assert_allclose(overlay(base, err, 1.0), err)
    # per-pixel alpha and (H, W, 1) / (H, W, 3) bases
    a = np.array([[0.0, 1.0], [0.5, 0.0]])
    o2 = overlay(base[..., None], err, a)
    np.testing.assert_allclose(o2[0, 0], [0, 0, 0])
    np.testing.assert_allclose(o2[0, 1], [1, 0, 0])
    np.testing.assert_allclose(o2[1, 0], [0.75, 0.25, 0.25])
    np.testing.assert_allclose(overlay(np.repeat(base[..., None], 3, -1), err, a), o2)
    # a full pipeline: colour the relative error over the reference transmittance
    rgb = colormap(relative_error_map(TAU, TAU_REF, 0.1), 0, 1)
    img = overlay(np.exp(-TAU_REF), rgb, 0.5)
    assert img.shape == (2, 2, 3) and 0 <= img.min() and img.max() <= 1
    with pytest.raises(QNetError):
        overlay(base, err[:1], 0.5)
    with pytest.raises(QNetError):
        overlay(base, err, 1.5)
    with pytest.raises(QNetError):
        overlay(base, err, np.ones((3, 3)))
