"""Bad arguments to the public API (issue 11): one sentence that names the argument and what is wrong,
never a raw AttributeError / TypeError / broadcasting error, and never a silent wrong number.

Each case is listed in docs/bad_input.md."""
import io
import warnings

import numpy as np
import pytest

from qnet_addon import march
from qnet_addon.errors import CameraError, FitError, ProxyError, QNetError, VolumeError
from qnet_addon.io.camera import CameraSpec
from qnet_addon.io.mantaflow import DomainSpec, load_domain_volume
from qnet_addon.io.volume import Volume
from qnet_addon.proxy import load_proxy
from tests.proxies import two_brick_proxy


@pytest.fixture
def vol():
    d = np.zeros((6, 6, 6), np.float32)
    d[1:5, 1:5, 1:5] = 1.0
    return Volume(d, np.eye(4))


def one_line(exc):
    text = str(exc.value)
    assert "\n" not in text and len(text) < 400, text
    return text


# ----------------------------------------------------------------- domain and frame

@pytest.mark.parametrize("field,value", [("cache_directory", None), ("name", 3), ("use_noise", "yes"),
                                         ("noise_scale", "2"), ("matrix_world", [[1, 2]]),
                                         ("cache_frame_start", 1.5)])
def test_domain_spec_names_the_bad_setting(field, value):
    with pytest.raises(VolumeError) as e:
        DomainSpec(**{field: value})
    assert field in one_line(e)


def test_a_frame_given_as_text_is_refused_by_name(tmp_path):
    spec = DomainSpec(cache_directory=str(tmp_path))
    with pytest.raises(QNetError) as e:
        load_domain_volume(spec, "40")
    assert "frame" in one_line(e) and "'40'" in one_line(e)


# ----------------------------------------------------------------------- camera

def test_camera_from_a_missing_json_names_the_file(tmp_path):
    with pytest.raises(CameraError) as e:
        CameraSpec.from_json(tmp_path / "nope.json")
    assert "nope.json" in one_line(e) and "does not exist" in one_line(e)


def test_camera_from_a_directory_or_binary_file(tmp_path):
    with pytest.raises(CameraError) as e:
        CameraSpec.from_json(tmp_path)
    assert "directory" in one_line(e)
    (tmp_path / "bin.json").write_bytes(bytes(range(256)) * 4)
    with pytest.raises(CameraError) as e:
        CameraSpec.from_json(tmp_path / "bin.json")
    assert "not a text" in one_line(e) or "not valid JSON" in one_line(e)


# ----------------------------------------------------------------------- proxies

def test_load_proxy_of_none_says_what_to_pass():
    with pytest.raises(ProxyError) as e:
        load_proxy(None)
    assert "None" in one_line(e) and "path" in one_line(e)


def test_load_proxy_of_bytes_does_not_embed_the_file(tmp_path, vol):
    p = two_brick_proxy(vol)
    p.save(tmp_path / "m.npz")
    data = (tmp_path / "m.npz").read_bytes()
    with pytest.raises(ProxyError) as e:
        load_proxy(data)
    text = one_line(e)
    assert "bytes" in text and len(text) < 300
    # the bytes in a stream do load
    assert load_proxy(io.BytesIO(data)).n_floats() == p.n_floats()


def test_proxy_optical_depth_of_a_nan_ray_raises_like_march(vol):
    p = two_brick_proxy(vol)
    o = np.array([[2.5, 2.5, -10.0], [np.nan, 0, 0]])
    d = np.array([[0, 0, 1.0], [0, 0, 1.0]])
    with pytest.raises(QNetError, match="NaN or infinite"):
        march(vol, o, d)
    for backend in ("numpy", "torch"):
        with pytest.raises(QNetError, match="NaN or infinite"):
            p.optical_depth(o, d, backend=backend)


@pytest.mark.parametrize("kw", [{"density_multiplier": np.nan}, {"density_multiplier": np.inf},
                                {"density_multiplier": "2"}])
def test_proxy_optical_depth_refuses_nan_settings(vol, kw):
    p = two_brick_proxy(vol)
    with pytest.raises(QNetError) as e:
        p.optical_depth(np.array([[2.5, 2.5, -10.0]]), np.array([[0, 0, 1.0]]), **kw)
    assert next(iter(kw)).replace("_", " ").split()[-1] in one_line(e)


# ------------------------------------------------------------------------ march

def test_march_with_rays_of_different_counts_names_both_shapes(vol):
    with pytest.raises(QNetError) as e:
        march(vol, np.zeros((5, 3)), np.ones((4, 3)))
    assert "(5, 3)" in one_line(e) and "(4, 3)" in one_line(e)


@pytest.mark.parametrize("kw,word", [({"density_multiplier": np.nan}, "multiplier"),
                                     ({"density_multiplier": np.inf}, "multiplier"),
                                     ({"t_min": np.nan}, "t_min"), ({"t_max": np.nan}, "t_max"),
                                     ({"t_min": np.zeros(7)}, "t_min")])
@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_march_refuses_nan_settings_instead_of_a_nan_or_zero_image(vol, kw, word, backend):
    with pytest.raises(QNetError) as e:
        march(vol, np.array([[2.5, 2.5, -10.0]]), np.array([[0, 0, 1.0]]), backend=backend, **kw)
    assert word in one_line(e)


def test_fixed_step_march_refuses_a_nan_multiplier(vol):
    from qnet_addon.integrators.raymarch import march_fixed
    with pytest.raises(QNetError, match="multiplier"):
        march_fixed(vol, np.array([[2.5, 2.5, -10.0]]), np.array([[0, 0, 1.0]]), 16, density_multiplier=np.nan)


# ----------------------------------------------------------------------- volumes

def test_a_complex_density_is_refused_not_truncated():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(VolumeError) as e:
            Volume(np.ones((2, 2, 2), np.complex64), np.eye(4))
    assert "complex" in one_line(e)


@pytest.mark.parametrize("density", [np.array([["a"]] * 2, dtype=object).reshape(1, 1, 2),
                                     np.full((2, 2, 2), "x")])
def test_a_non_numeric_density_is_refused(density):
    with pytest.raises(VolumeError):
        Volume(density, np.eye(4))


# -------------------------------------------------------------------------- fit

def test_fit_names_a_bad_seed(vol):
    from qnet_addon.fitting.train import fit
    with pytest.raises(FitError) as e:
        fit(vol, neurons=4, seconds=1, seed="x")
    assert "seed" in one_line(e)


@pytest.mark.parametrize("neurons", [100_000_000, 10 ** 12])
def test_fit_refuses_neurons_that_cannot_fit_in_memory_before_allocating(vol, neurons):
    from qnet_addon.fitting.train import fit
    with pytest.raises(FitError) as e:
        fit(vol, neurons=neurons, seconds=1)
    assert f"{neurons}" in one_line(e) and "neurons" in one_line(e)


@pytest.mark.parametrize("neurons", [None, 24, "auto"])
def test_fit_refuses_more_bricks_than_the_grid_can_use(vol, neurons):
    # the issue's `--bricks 1000 --seconds 3`: 59,197 nets, 21x as many floats as voxels, 14.6 s for 3 s
    from qnet_addon.fitting.train import fit
    with pytest.raises(FitError) as e:
        fit(vol, neurons=neurons, bricks=1000, seconds=1)
    text = one_line(e)
    assert "floats" in text and ("voxels" in text or "float cap" in text) and "bricks" in text


def test_fit_refuses_a_non_finite_budget(vol):
    from qnet_addon.fitting.train import fit
    for s in (float("nan"), float("inf"), -1):
        with pytest.raises(FitError, match="seconds"):
            fit(vol, neurons=4, seconds=s)


# --------------------------------------------------------------------- image sizes

def _camera():
    return CameraSpec(matrix_world=[[1, 0, 0, 3], [0, 1, 0, 3], [0, 0, 1, 30], [0, 0, 0, 1]],
                      resolution_x=16, resolution_y=12)


def test_pool_render_refuses_a_huge_image_before_making_shared_memory(vol, monkeypatch):
    # the issue: a 149 GiB sparse segment on a 24 GiB /dev/shm, then workers filling it
    from qnet_addon import pool
    from multiprocessing import shared_memory

    made = []
    monkeypatch.setattr(shared_memory, "SharedMemory", lambda *a, **k: made.append(a) or 1 / 0)
    with pytest.raises(QNetError) as e:
        pool.render(_camera(), "dda", volume=vol, resolution=(100000, 100000), workers=1)
    assert "100000x100000" in one_line(e) and "16384" in one_line(e) and not made


def test_pool_render_checks_the_free_shared_memory(vol, monkeypatch):
    from qnet_addon import limits, pool
    monkeypatch.setattr(limits, "shared_memory_free", lambda path="/dev/shm": 1 << 20)
    with pytest.raises(QNetError) as e:
        pool.render(_camera(), "both", volume=vol, resolution=(4000, 3000), workers=1)
    assert "4000x3000" in one_line(e) and "/dev/shm" in one_line(e)


def test_render_method_checks_the_camera_size_before_making_rays(vol):
    from qnet_addon.render import render_method
    cam = CameraSpec.from_dict({**_camera().to_dict(), "resolution_x": 10 ** 12})
    with pytest.raises(QNetError, match="larger than 16384 pixels a side"):
        render_method("dda", vol, cam)


def test_a_model_fitted_to_an_npz_says_what_it_was_fitted_to(vol):
    # was "fitted to '?' (frame None ...)"
    p = two_brick_proxy(vol)
    p.meta.update({"source": "/data/v38.npz"})
    other = Volume(vol.density[:5], vol.index_to_world)
    with pytest.raises(ProxyError) as e:
        p.check_matches(other)
    assert "'v38.npz'" in one_line(e) and "None" not in one_line(e) and "?" not in one_line(e)
