"""The dependency-free chart renderer: size, where data lands, text, log axes, NaN, bad input."""
import os

import numpy as np
import pytest

from qnet_addon import plot
from qnet_addon.errors import QNetError
from qnet_addon.io.imageio import write_png

from tests.images import read_png, read_rgb

BG = np.array([1.0, 1.0, 1.0])


def is_colour(img, colour, tol=1e-6):
    return np.all(np.abs(img - np.asarray(colour)) <= tol, axis=-1)


def test_size_and_png(tmp_path):
    path = tmp_path / "c.png"
    img = plot.line_chart([{"label": "a", "x": [0, 1, 2], "y": [1, 3, 2]}], "T", "x", "y", path=str(path))
    assert img.shape == (480, 800, 3) and img.dtype == np.float64
    assert img.min() >= 0.0 and img.max() <= 1.0
    w, h, pix = read_rgb(path)
    assert (w, h) == (800, 480)
    assert np.array_equal(pix, (img * 255 + 0.5).astype(np.uint8))
    img2 = plot.line_chart([{"x": [0, 1], "y": [0, 1]}], size=(640, 300))
    assert img2.shape == (300, 640, 3)


def test_points_land_where_the_data_maps():
    xs = np.array([0.0, 2.0, 5.0, 7.5, 10.0])
    ys = np.array([3.0, -1.0, 4.0, 0.5, 2.0])
    img, ax = plot.line_chart([{"label": "a", "x": xs, "y": ys, "style": "points", "marker": "square"},
                               {"label": "b", "x": xs, "y": ys[::-1] * 0.5, "style": "both"}],
                              legend=False, return_axes=True)
    left, top, right, bottom = ax.box
    px, py = ax.to_px(xs, ys)
    # the padded range keeps every point inside the plot area
    assert np.all((px > left) & (px < right) & (py > top) & (py < bottom))
    for x, y in zip(px, py):
        assert is_colour(img[int(round(y)), int(round(x))], plot.PALETTE[0])
    # series b: markers at its points and its line through the segment midpoints
    bx, by = ax.to_px(xs, ys[::-1] * 0.5)
    for x, y in zip(bx, by):
        patch = img[int(round(y)) - 1:int(round(y)) + 2, int(round(x)) - 1:int(round(x)) + 2]
        assert is_colour(patch, plot.PALETTE[1]).any()
    for i in range(len(xs) - 1):
        mx, my = (bx[i] + bx[i + 1]) / 2, (by[i] + by[i + 1]) / 2
        patch = img[int(round(my)) - 1:int(round(my)) + 2, int(round(mx)) - 1:int(round(mx)) + 2]
        assert is_colour(patch, plot.PALETTE[1]).any()
    # nothing of either series colour outside the plot area (legend off)
    outside = np.ones(img.shape[:2], bool)
    outside[top:bottom + 1, left:right + 1] = False
    for col in plot.PALETTE[:2]:
        assert not is_colour(img, col)[outside].any()


def test_custom_colour_and_continuous_lines():
    img, ax = plot.line_chart([{"label": "steep", "x": [0, 1], "y": [0, 100], "style": "line", "color": "#ff00ff"}],
                              legend=False, return_axes=True)
    (x0, x1), (y0, y1) = ax.to_px([0, 1], [0, 100])
    m = is_colour(img, (1.0, 0.0, 1.0))
    rows = range(int(round(y1)) + 1, int(round(y0)))
    cols = range(int(round(x0)) + 1, int(round(x1)))
    assert all(m[r].any() for r in rows), "a row along the line has no pixel: the line is broken"
    assert all(m[:, c].any() for c in cols)
    # 2 px thick: along a row the line covers at least 2 pixels
    widths = [np.count_nonzero(m[r]) for r in rows]
    assert min(widths) >= 2


def test_title_and_labels_render():
    s = [{"label": "a", "x": [0, 1], "y": [0, 1]}]
    with_text, ax = plot.line_chart(s, "A title", "x label", "y label", return_axes=True)
    without = plot.line_chart(s, "", "", "", legend=False)
    left, top, right, bottom = ax.box
    title_area = with_text[:top]
    assert np.count_nonzero(np.any(title_area < 0.5, axis=-1)) > 50
    assert not np.any(without[:10] < 0.99)        # no title: the top strip stays white
    # the x label sits below the tick labels, the y label left of them
    assert np.any(with_text[-20:, :] < 0.5)
    assert np.any(with_text[top:bottom, :20] < 0.5)


def test_font_covers_printable_ascii():
    for code in range(32, 127):
        g = plot.FONT[chr(code)]
        assert g.shape == (7, 5) and g.dtype == bool
        assert g.any() == (code != 32)
    assert len({plot.FONT[chr(c)].tobytes() for c in range(32, 127)}) == 95   # all distinct
    m = plot.text_mask("Ab1", 2)
    assert m.shape == (14, (6 * 3 - 1) * 2)
    assert np.array_equal(plot.text_mask("\u2603"), plot.text_mask("?"))   # unknown -> ?


def _marker_columns(img, colour):
    cols = np.nonzero(is_colour(img, colour).any(axis=0))[0]
    groups = np.split(cols, np.nonzero(np.diff(cols) > 1)[0] + 1)
    return [g.mean() for g in groups]


def test_log_axes_place_decades():
    img, ax = plot.line_chart([{"label": "a", "x": [1, 10, 100], "y": [5, 5, 5], "style": "points",
                                "marker": "square"}], xlog=True, legend=False, return_axes=True)
    c1, c10, c100 = _marker_columns(img, plot.PALETTE[0])
    assert abs(c10 - (c1 + c100) / 2) <= 0.5
    assert abs(ax.x_to_px(10) - (ax.x_to_px(1) + ax.x_to_px(100)) / 2) < 1e-9
    assert set([1.0, 10.0, 100.0]) <= set(ax.xticks.tolist())
    # log y as well: rows of 0.01, 0.1, 1
    img, ax = plot.line_chart([{"label": "a", "x": [0, 1, 2], "y": [0.01, 0.1, 1.0], "style": "points",
                                "marker": "square"}], ylog=True, legend=False, return_axes=True)
    rows = np.nonzero(is_colour(img, plot.PALETTE[0]).any(axis=1))[0]
    groups = [g.mean() for g in np.split(rows, np.nonzero(np.diff(rows) > 1)[0] + 1)]
    assert len(groups) == 3 and abs(groups[1] - (groups[0] + groups[2]) / 2) <= 0.5
    assert {0.01, 0.1, 1.0} <= set(np.round(ax.yticks, 12).tolist())


def test_log_ticks_and_nice_ticks():
    major, minor = plot.log_ticks(1.0, 1000.0)
    assert major.tolist() == [1.0, 10.0, 100.0, 1000.0]
    assert 2.0 in minor and 900.0 in minor
    major, _ = plot.log_ticks(2.0, 9.0)
    assert major.tolist() == [2.0, 5.0]
    t = plot.nice_ticks(0.0, 1.0, 5)
    assert np.allclose(t, [0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    t = plot.nice_ticks(-3.0, 357.5, 6)
    assert np.allclose(np.diff(t), 100.0) or np.allclose(np.diff(t), 50.0)


def test_nan_points_are_skipped_and_break_the_line():
    x = np.arange(6.0)
    y = np.array([0.0, 1.0, np.nan, 3.0, 4.0, np.nan])
    img, ax = plot.line_chart([{"label": "a", "x": x, "y": y, "style": "line", "yerr": [0.1] * 6}],
                              legend=False, return_axes=True)
    assert np.all(np.isfinite(img))
    (px, py) = ax.to_px(x, np.where(np.isfinite(y), y, 2.0))
    col = plot.PALETTE[0]
    # segment 0-1 is drawn, the gap 1-3 is not
    mid = lambda i, j: (int(round((px[i] + px[j]) / 2)), int(round((py[i] + py[j]) / 2)))  # noqa: E731
    c, r = mid(0, 1)
    assert is_colour(img[r - 1:r + 2, c - 1:c + 2], col).any()
    c, r = mid(1, 3)
    assert not is_colour(img[r - 2:r + 3, c - 2:c + 3], col).any()
    # NaN in x as well, and log axes skip values <= 0
    img = plot.line_chart([{"x": [np.nan, 1, 2, 0], "y": [1, -1, 2, 3]}], xlog=True, ylog=True)
    assert img.shape == (480, 800, 3)
    with pytest.raises(QNetError, match="no finite points"):
        plot.line_chart([{"x": [1, 2], "y": [np.nan, np.nan]}])


def one_sentence(exc):
    msg = str(exc.value)
    assert "\n" not in msg and msg.endswith(".") and msg[0].isupper()


@pytest.mark.parametrize("series, match", [
    ([], "at least one series"),
    (None, "at least one series"),
    ([{"x": [1, 2, 3], "y": [1, 2]}], "3 x values but 2 y values"),
    ([{"x": [], "y": []}], "empty"),
    ([{"y": [1, 2]}], "no 'x'"),
    (["abc"], "not a dict"),
    ([{"x": "abc", "y": [1]}], "sequence of numbers"),
    ([{"x": [[1, 2]], "y": [[1, 2]]}], "1-D"),
    ([{"x": [1, 2], "y": [1, 2], "style": "dots"}], "style"),
    ([{"x": [1, 2], "y": [1, 2], "color": "red"}], "Colour"),
    ([{"x": [1, 2], "y": [1, 2], "yerr": [1, 2, 3]}], "yerr"),
    ([{"x": [1, 2], "y": [1, 2], "yerr": [-1, 2]}], "negative yerr"),
])
def test_bad_input_is_one_sentence(series, match):
    with pytest.raises(QNetError, match=match) as e:
        plot.line_chart(series)
    one_sentence(e)


def test_bad_size_and_limits():
    s = [{"x": [1, 2], "y": [1, 2]}]
    for size in ((10, 10), (800,), ("a", 3), (800.5, 480)):
        with pytest.raises(QNetError) as e:
            plot.line_chart(s, size=size)
        one_sentence(e)
    with pytest.raises(QNetError) as e:
        plot.line_chart(s, xlog=True, xlim=(0, 10))
    one_sentence(e)
    img, ax = plot.line_chart(s, xlim=(0, 4), ylim=(-1, 3), return_axes=True)
    assert ax.xlim == (0.0, 4.0) and ax.ylim == (-1.0, 3.0)


def test_error_bars_span_the_error():
    img, ax = plot.line_chart([{"label": "a", "x": [0, 1, 2], "y": [1.0, 2.0, 1.5], "yerr": [0.5, 0.25, 0.0],
                                "style": "points"}], legend=False, return_axes=True)
    col = plot.PALETTE[0]
    x = int(round(ax.x_to_px(0)))
    top, bot = ax.y_to_px(1.5), ax.y_to_px(0.5)
    column = is_colour(img[:, x - 1:x + 2], col).any(axis=1)
    assert column[int(round(top)) + 1:int(round(bot))].all()
    assert not column[int(round(top)) - 3] and not column[int(round(bot)) + 3]
    # error_bars=False draws none
    img2 = plot.line_chart([{"x": [0, 1, 2], "y": [1.0, 2.0, 1.5], "yerr": [0.5, 0.25, 0.0],
                             "style": "points"}], legend=False, error_bars=False, ylim=ax.ylim)
    assert np.count_nonzero(is_colour(img2, col)) < np.count_nonzero(is_colour(img, col))


def test_legend_drawn_in_an_empty_corner():
    x = np.linspace(0, 10, 50)
    img, ax = plot.line_chart([{"label": "rising", "x": x, "y": x}, {"label": "also", "x": x, "y": x + 1}],
                              "t", return_axes=True)
    lx0, ly0, lx1, ly1 = ax.legend_box
    left, top, right, bottom = ax.box
    # data rises from bottom-left to top-right: the legend goes top-left or bottom-right
    assert (lx0 < (left + right) / 2) == (ly0 < (top + bottom) / 2)
    assert np.any(img[ly0:ly1, lx0:lx1] < 0.5)


def test_scatter_chart_labels_and_pareto(tmp_path):
    path = tmp_path / "pareto.png"
    img, ax = plot.scatter_chart(
        [{"label": "Q-Net", "x": [0.01, 0.1, 1.0], "y": [0.1, 0.02, 0.03], "labels": ["a", "bb", "ccc"]},
         {"label": "DDA", "x": [3.0], "y": [0.001], "labels": ["exact"]}],
        "Pareto", "time (s)", "MRE", path=str(path), pareto=True, legend=False, return_axes=True)
    assert ax.xlog and ax.ylog
    assert read_rgb(path)[:2] == (800, 480)
    dark = tuple(0.6 * v for v in plot.PALETTE[0])
    x, y = ax.to_px(0.01, 0.1)
    near = img[int(y) - 20:int(y), int(x):int(x) + 30]
    assert is_colour(near, dark).any()          # the point label beside the point
    grey = (0.55, 0.55, 0.55)
    assert is_colour(img, grey).any()           # the Pareto staircase
    with pytest.raises(QNetError, match="point labels"):
        plot.scatter_chart([{"x": [1, 2], "y": [1, 2], "labels": ["one"]}])


def test_colorbar():
    bar = plot.colorbar(200, 0.0, 0.5, "relative error")
    assert bar.shape[0] == 200 and bar.shape[2] == 3
    with pytest.raises(QNetError):
        plot.colorbar(200, 1.0, 1.0)


def test_parse_color():
    assert plot.parse_color("#0072B2") == plot.PALETTE[0]
    assert plot.parse_color("#fff") == (1.0, 1.0, 1.0)
    assert plot.parse_color((255, 0, 0)) == (1.0, 0.0, 0.0)
    assert plot.parse_color((0.5, 0.25, 0)) == (0.5, 0.25, 0.0)
    for bad in ("blue", (1, 2), (300, 0, 0), None):
        with pytest.raises(QNetError):
            plot.parse_color(bad)


def test_no_bpy_no_matplotlib():
    import ast
    src = open(os.path.join(os.path.dirname(plot.__file__), "plot.py"), encoding="utf-8").read()
    names = set()
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names.add(node.module.split(".")[0])
    assert names <= {"__future__", "math", "numbers", "numpy"}


@pytest.mark.parametrize("channels, names", [(None, ("Y",)), (3, ("R", "G", "B")), (4, ("R", "G", "B", "A"))])
def test_png_reads_back_as_written(tmp_path, channels, names):
    """Grey, RGB and RGBA, floats in [0, 1] (clipped, rounded to 8 bits) and uint8 kept as they are."""
    rng = np.random.default_rng(5)
    shape = (7, 11) if channels is None else (7, 11, channels)
    floats = rng.uniform(-0.2, 1.2, shape)
    floats[0, 0] = np.nan                                      # drawn as 0, never garbage
    write_png(tmp_path / "f.png", floats)
    got_names, got = read_png(tmp_path / "f.png")
    want = (np.clip(np.nan_to_num(floats), 0, 1) * 255 + 0.5).astype(np.uint8)
    assert got_names == names and got.shape == (7, 11, len(names))
    assert np.array_equal(got, want.reshape(got.shape))
    assert not np.array_equal(got, got[::-1])                  # row 0 is the top
    raw = rng.integers(0, 256, shape, dtype=np.uint8)
    write_png(tmp_path / "u.png", raw)
    assert np.array_equal(read_png(tmp_path / "u.png")[1], raw.reshape(got.shape))


def test_image_row_places_images_and_text():
    """Images side by side, top-aligned, each caption over its own image; title above, footer below."""
    from qnet_addon.plot import image_row
    a = np.zeros((40, 50, 3))
    b = np.ones((30, 20, 3)) * [1.0, 0.0, 0.0]
    img = image_row([a, b], ["left", ""], title="T", footer="F", gap=8, scale=2)
    line = 7 * 2 + 2 * 8
    top = 2 * line                                   # the title's line and the captions' line
    assert img.shape == (top + 40 + line, 8 + 50 + 8 + 20 + 8, 3)
    assert np.array_equal(img[top:top + 40, 8:58], a)
    assert np.array_equal(img[top:top + 30, 66:86], b)
    assert np.all(img[top + 30:top + 40, 66:86] == 1.0)          # below the shorter image: background
    caption = img[line:top, 8:58].min(axis=2) < 0.5
    assert caption.any() and not (img[line:top, 66:86].min(axis=2) < 0.5).any()   # "" draws nothing
    assert (img[:line].min(axis=2) < 0.5).any() and (img[top + 40:].min(axis=2) < 0.5).any()
    with pytest.raises(QNetError):
        image_row([np.zeros((4, 4))])
