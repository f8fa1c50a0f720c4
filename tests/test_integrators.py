"""The integrator registry (qnet_addon.integrators), Mitsuba-3 style: every registered
method x backend against the same references, clip range and bad rays; a dummy new
backend and a dummy new field plug in with no edits outside the registry."""
import inspect
import math
import os
import sys
import textwrap

import numpy as np
import pytest

from qnet_addon import integrators, pool, render, tasks
from qnet_addon.errors import QNetError
from qnet_addon.integrators.dda import march
from qnet_addon.io.camera import CameraSpec
from qnet_addon.io.volume import Volume
from qnet_addon.proxy.closed_form import proxy_optical_depth
from qnet_addon.turntable import look_at
from tests.proxies import two_brick_proxy
from tests.reference import reference_tau

# Fixed-step baselines at the registry's default N (integrators.registry.FIXED_SAMPLES = 256) on
# the smooth test volume below, relative to the largest tau: midpoint measured 4e-6 (its error
# falls like 1/N^2), jitter (seed 0) 6e-4 (its noise like N^-1.5); tests/test_raymarch.py
# measures both rates.  The tolerances leave a margin of about 5x.
FIXED_RTOL = {"midpoint": 5e-5, "jitter": 3e-3}
EXACT_RTOL = 1e-9


# ---------------------------------------------------------------- fixtures

def _look_at(pos, target):
    return look_at(pos, target, (0.0, 0.0, 1.0))


@pytest.fixture(scope="module")
def volume():
    shape = (12, 10, 14)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    c = (np.array(shape) - 1) / 2
    r2 = (((idx - c) / (np.array(shape) / 3.0)) ** 2).sum(-1)
    dens = np.exp(-r2).astype(np.float64)
    ang = 0.4
    m = np.eye(4)
    m[:3, :3] = np.array([[math.cos(ang), -math.sin(ang), 0], [math.sin(ang), math.cos(ang), 0], [0, 0, 1]]) * 0.1
    m[:3, 3] = [-0.5, -0.4, -0.6]
    return Volume(dens, m)


@pytest.fixture(scope="module")
def proxy(volume):
    """Two bricks of random sigmoid MLPs over the volume's voxel cells."""
    return two_brick_proxy(volume, hidden=10, seed=3)


@pytest.fixture(scope="module")
def rays(volume):
    """World rays of any direction length aimed near the centre (a few miss), with
    clip windows that cut into the volume."""
    rng = np.random.default_rng(11)
    c = (volume.index_to_world @ np.append((np.array(volume.shape) - 1) / 2.0, 1.0))[:3]
    n = 40
    o = c + rng.normal(size=(n, 3)) * 2.0
    target = c + rng.normal(size=(n, 3)) * 0.35
    scale = rng.uniform(0.5, 2.0, (n, 1))
    d = (target - o) * scale                       # t = 1/scale reaches the target
    t_min = rng.uniform(0.5, 0.95, n) / scale[:, 0]
    t_max = t_min + rng.uniform(0.05, 0.6, n) / scale[:, 0]
    return o, d, t_min, t_max


@pytest.fixture(scope="module")
def references(volume, rays):
    o, d, tn, tf = rays
    return {f: reference_tau(volume, o, d, f, 1.3, tn, tf) for f in ("trilinear", "nearest")}


def _case_id(case):
    return "/".join(case)


CASES = [(e.method, e.backend) for e in integrators.entries()]


@pytest.fixture(params=CASES, ids=_case_id)
def case(request):
    return request.param


def _entry_or_reason(case):
    """The entry, or (for a backend that cannot run here) its reason, after checking that
    looking it up says so in one sentence."""
    method, backend = case
    e = next(x for x in integrators.entries(method) if x.backend == backend)
    why = e.unavailable()
    if why is None:
        return e, None
    with pytest.raises(QNetError, match="not available here"):
        integrators.get(method, backend)
    return e, why


@pytest.fixture
def runnable(case, volume, proxy):
    """(entry, the source it integrates) for a backend that runs here, else (None, None)."""
    e, why = _entry_or_reason(case)
    if why is not None:
        return None, None   # checked: it cannot run here and says why
    return e, volume if e.source == "volume" else proxy


# ------------------------------------------------------ every entry, alike

def test_every_entry_states_what_it_is(case):
    e, _ = _entry_or_reason(case)
    assert e.source in integrators.SOURCES
    assert e.fields and all(f in integrators.field_names() for f in e.fields)
    assert e.label and e.description
    assert isinstance(e.exact, bool)
    assert e.pad() == integrators.field_pad(e.default_field) > 0
    why = e.unavailable()
    assert why is None or (isinstance(why, str) and why)
    assert e in integrators.entries(e.method)


def test_agrees_with_the_exact_reference(runnable, volume, proxy, rays, references):
    e, _ = runnable
    if e is None:
        return
    o, d, tn, tf = rays
    if e.source == "proxy":
        tau = e.integrate(proxy, o, d, density_multiplier=1.3, t_min=tn, t_max=tf)
        ref = proxy_optical_depth(proxy, o, d, 1.3, t_min=tn, t_max=tf)
        np.testing.assert_allclose(tau, ref, rtol=EXACT_RTOL, atol=EXACT_RTOL * ref.max())
        assert ref.max() > 0.1 and np.count_nonzero(ref) > 20
        return
    for f in e.fields:
        tau = e.integrate(volume, o, d, density_multiplier=1.3, t_min=tn, t_max=tf, interpolation=f)
        ref = references[f]
        rtol = EXACT_RTOL if e.exact else FIXED_RTOL[e.method]
        np.testing.assert_allclose(tau, ref, rtol=rtol, atol=rtol * ref.max())
        assert ref.max() > 0.1 and np.count_nonzero(ref) > 20


def test_qnet_closed_form_matches_quadrature_of_the_proxy_density(proxy, rays):
    """An independent reference for the proxy: midpoint quadrature of Proxy.density."""
    o, d, tn, tf = rays
    closed = integrators.get("qnet", "numpy").integrate(proxy, o, d, t_min=tn, t_max=tf)
    n = 20000
    for r in range(len(o)):
        t = tn[r] + (np.arange(n) + 0.5) / n * (tf[r] - tn[r])
        vals = proxy.density(o[r] + t[:, None] * d[r])
        quad = vals.sum() * (tf[r] - tn[r]) / n * np.linalg.norm(d[r])
        assert abs(quad - closed[r]) <= 2e-3 * max(abs(closed).max(), 1e-12), (r, quad, closed[r])


def test_honours_the_clip_range(runnable, rays):
    e, src = runnable
    if e is None:
        return
    o, d, tn, tf = rays
    full = e.integrate(src, o, d)
    assert full.max() > 0.1
    # an empty or reversed window, and a window that ends before t = 0, see nothing
    np.testing.assert_array_equal(e.integrate(src, o, d, t_min=tf, t_max=tn), 0.0)
    np.testing.assert_array_equal(e.integrate(src, o, d, t_min=tn, t_max=tn), 0.0)
    np.testing.assert_array_equal(e.integrate(src, o, d, t_min=-5.0, t_max=-1.0), 0.0)
    # the window [tn, tf] is a part of the whole: [0, tn] + [tn, tf] + [tf, inf) = [0, inf)
    parts = (e.integrate(src, o, d, t_max=tn) + e.integrate(src, o, d, t_min=tn, t_max=tf)
             + e.integrate(src, o, d, t_min=tf))
    rtol = EXACT_RTOL if e.exact else FIXED_RTOL[e.method]
    np.testing.assert_allclose(parts, full, rtol=rtol, atol=rtol * full.max())
    window = e.integrate(src, o, d, t_min=tn, t_max=tf)
    assert np.all(window <= full + rtol * full.max()) and np.any(window < 0.9 * full)
    # one value for every ray broadcasts like one per ray
    np.testing.assert_allclose(e.integrate(src, o, d, t_min=0.7), e.integrate(src, o, d, t_min=np.full(len(o), 0.7)),
                               rtol=rtol, atol=rtol * full.max())


def test_rejects_a_nan_ray_the_same_way(runnable, volume, proxy, rays):
    e, src = runnable
    if e is None:
        return
    o, d, tn, tf = rays
    nan_rays = r"^Some ray origins or directions are NaN or infinite; pass finite rays\.$"
    bad = o.copy()
    bad[3, 1] = np.nan
    with pytest.raises(QNetError, match=nan_rays):
        e.integrate(src, bad, d)
    bad = d.copy()
    bad[3, 1] = np.nan
    with pytest.raises(QNetError, match=nan_rays):
        e.integrate(src, o, bad)
    bad_t = tf.copy()
    bad_t[5] = np.nan
    with pytest.raises(QNetError, match=r"^Some t_max values are NaN"):
        e.integrate(src, o, d, t_min=tn, t_max=bad_t)
    with pytest.raises(QNetError, match="last axis of length 3"):
        e.integrate(src, o[:, :2], d[:, :2])
    with pytest.raises(QNetError, match="density multiplier"):
        e.integrate(src, o, d, density_multiplier=float("nan"))
    other = proxy if e.source == "volume" else volume
    with pytest.raises(QNetError, match=f"The {e.label} integrates"):
        e.integrate(other, o, d)


def test_exact_entries_of_one_method_agree_bit_for_bit_in_shape(volume, rays):
    """Batch shapes and field choice pass through every backend alike."""
    o, d, tn, tf = rays
    for e in integrators.entries("dda"):
        if not e.available:
            continue
        for f in e.fields:
            a = e.integrate(volume, o.reshape(4, 10, 3), d.reshape(4, 10, 3), t_min=tn.reshape(4, 10),
                            t_max=tf.reshape(4, 10), interpolation=f)
            b, steps = e.integrate(volume, o, d, t_min=tn, t_max=tf, interpolation=f, return_steps=True)
            assert a.shape == (4, 10) and steps.shape == (40,) and steps.dtype == np.int64
            np.testing.assert_array_equal(a.reshape(-1), b)


# ------------------------------------------------------------ lookups

def test_lookup_by_name_and_backend_and_clear_sentences():
    assert integrators.get("dda").backend == integrators.backends("dda", available=True)[0]
    assert integrators.get("dda", "numpy").backend == "numpy"
    assert integrators.expand_methods("both") == integrators.COMPARE == ("dda", "qnet")
    assert integrators.expand_methods(["qnet", "dda", "qnet"]) == ("dda", "qnet")
    with pytest.raises(QNetError, match=r"^Unknown integration method 'cubic'; use 'dda', 'qnet', 'midpoint', "
                                        r"'jitter' or 'both'\.$"):
        integrators.get("cubic")
    with pytest.raises(QNetError, match=r"^The DDA has no backend 'cuda'; use 'numba' or 'numpy'\.$"):
        integrators.get("dda", "cuda")
    with pytest.raises(QNetError, match=r"^Unknown interpolation 'cubic'"):
        integrators.get("dda").field("cubic")
    with pytest.raises(QNetError, match="integrates the 'trilinear' field, not 'nearest'"):
        integrators.get("midpoint").field("nearest")
    with pytest.raises(QNetError, match="No render method was given"):
        integrators.expand_methods([])
    with pytest.raises(QNetError, match="not being rendered"):
        integrators.resolve(("dda",), {"qnet": "numpy"})
    # the pool says the same sentence as the registry
    with pytest.raises(QNetError, match="^Unknown integration method 'cubic'"):
        pool.render({"bad": 1}, "cubic")


def test_listing_for_menus():
    items = integrators.method_items()
    assert [i[0] for i in items] == ["dda", "qnet"]   # the baselines are for the report only
    assert [i[0] for i in integrators.method_items(baselines=True)] == ["dda", "qnet", "midpoint", "jitter"]
    assert all(len(i) == 3 and all(isinstance(s, str) and s for s in i) for i in items)
    assert [f for f, _, _ in integrators.field_items("dda")] == ["trilinear", "nearest"]
    assert integrators.field_items("dda")[0][0] == integrators.DEFAULT_FIELD
    assert integrators.fields_of("volume") == ["trilinear", "nearest"]


def test_register_refuses_bad_entries():
    base = integrators.get("dda", "numpy")
    from dataclasses import replace
    with pytest.raises(QNetError, match="already registered"):
        integrators.register(replace(base, module=None))
    with pytest.raises(QNetError, match="Unknown interpolation 'cubic'"):
        integrators.register(replace(base, backend="x1", fields=("cubic",)))
    with pytest.raises(QNetError, match="lower-case identifier"):
        integrators.register(replace(base, backend="Bad Name"))
    with pytest.raises(QNetError, match="cannot integrate from a proxy"):
        integrators.register(replace(base, backend="x2", source="proxy"))
    with pytest.raises(QNetError, match="names a group of methods"):
        integrators.register(replace(base, method="both"))
    assert ("dda", "x1") not in [(e.method, e.backend) for e in integrators.entries()]


def test_an_unavailable_backend_is_skipped_by_default_and_says_why():
    from dataclasses import replace
    base = integrators.get("dda", "numpy")
    integrators.register(replace(base, backend="nodevice", priority=99, needs=lambda: "no such device here",
                                 module=None))
    try:
        assert integrators.get("dda").backend != "nodevice"
        with pytest.raises(QNetError, match=r"^The DDA 'nodevice' backend is not available here "
                                            r"\(no such device here\); use 'numba' or 'numpy'\.$"):
            integrators.get("dda", "nodevice")
    finally:
        integrators.unregister("dda", "nodevice")


# ------------------------------------------------- drifts the registry fixed

def _clipped_camera(volume):
    """A camera whose far clip plane cuts the volume in half."""
    c = (volume.index_to_world @ np.append((np.array(volume.shape) - 1) / 2.0, 1.0))[:3]
    pos = c + np.array([1.6, -1.2, 0.5])
    return CameraSpec(matrix_world=_look_at(pos, c), lens=35.0, resolution_x=17, resolution_y=13,
                      clip_start=0.1, clip_end=float(np.linalg.norm(pos - c)))


def test_one_qnet_render_path_honours_the_clip_range(volume, proxy, monkeypatch):
    """The pool, pool.qnet_reference and the operators' in-process fallback give one image.
    (The fallback used to drop the camera's clip range: a third Q-Net path.)"""
    cam = _clipped_camera(volume)
    unclipped = CameraSpec.from_dict({**cam.to_dict(), "clip_end": 1000.0})
    ref = pool.qnet_reference(proxy, cam)
    assert not np.allclose(ref, pool.qnet_reference(proxy, unclipped))   # the clip range matters here
    r = pool.render(cam, "qnet", proxy=proxy, workers=1)
    np.testing.assert_array_equal(r.images["qnet"], ref)
    import qnet_addon
    monkeypatch.delattr(qnet_addon, "pool")
    monkeypatch.setitem(sys.modules, "qnet_addon.pool", None)     # the fallback: no pool
    images, _, stats = tasks.render_images(cam, ["qnet", "dda"], volume=volume, proxy=proxy)
    assert stats["renderer"] == "single-process"
    np.testing.assert_array_equal(images["qnet"], ref)
    np.testing.assert_array_equal(images["dda"], render.render_dda(volume, cam)[0])


def test_one_default_field_everywhere(volume):
    """render_dda used to default to nearest while everything else used trilinear."""
    from qnet_addon import cli

    for fn in (march, render.render_dda, render.render_method, render.render_both, render.check_renderable,
               pool.render, pool.RenderPool.render, tasks.render_images):
        assert inspect.signature(fn).parameters["interpolation"].default is None, fn.__qualname__
    args = cli.build_parser().parse_args(["render", "x.npz", "-o", "y.npy"])
    assert args.interpolation is None
    cam = _clipped_camera(volume)
    cam = CameraSpec.from_dict({**cam.to_dict(), "clip_end": 1000.0})
    default, info = render.render_dda(volume, cam)
    assert info["interpolation"] == integrators.DEFAULT_FIELD == "trilinear"
    np.testing.assert_array_equal(default, render.render_dda(volume, cam, "trilinear")[0])
    assert not np.allclose(default, render.render_dda(volume, cam, "nearest")[0])
    o, d, tn, tf = cam.rays()
    np.testing.assert_array_equal(march(volume, o, d, t_min=tn, t_max=tf), default)


def test_the_pool_refuses_entries_whose_rays_are_not_independent(volume):
    cam = _clipped_camera(volume)
    with pytest.raises(QNetError, match="split render would differ"):
        pool.render(cam, "jitter", volume=volume, workers=1)


# ------------------------------------------- a dummy new backend and field

PLUGIN = '''
"""A dummy DDA backend: the NumPy DDA behind a flag, registered at import like a compiled kernel would be."""
import os

from qnet_addon import integrators
from qnet_addon.integrators.dda import march


def kernel(volume, origins, directions, *, density_multiplier, t_min, t_max, interpolation, flag,
           return_steps=False, check_finite=True):
    assert flag == "on", "the entry's default options did not reach the kernel"
    with open(os.path.join(os.environ["QNET_DUMMY_LOG"], f"pid-{os.getpid()}"), "a") as f:
        f.write(interpolation + "\\n")
    return march(volume, origins, directions, interpolation=interpolation, density_multiplier=density_multiplier,
                 t_min=t_min, t_max=t_max, backend="numpy", return_steps=return_steps, check_finite=check_finite)


integrators.register(integrators.Integrator(
    method="dda", backend="dummy", label="DDA", description="The NumPy DDA behind a flag (a test plug-in)",
    source="volume", fields=("trilinear", "nearest"), exact=True, kernel=kernel, steps=True, priority=-1,
    options={"flag": "on"}, checked={"check_finite": False}))
'''


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    """The plug-in written as its own module outside the package, importable (also by spawned
    workers, which inherit sys.path and the environment); yields the folder its kernel logs to."""
    plug = tmp_path / "plugin"
    plug.mkdir()
    (plug / "qnet_dummy_backend.py").write_text(textwrap.dedent(PLUGIN))
    log = tmp_path / "log"
    log.mkdir()
    monkeypatch.syspath_prepend(str(plug))
    monkeypatch.setenv("QNET_DUMMY_LOG", str(log))
    try:
        yield log
    finally:
        integrators.unregister("dda", "dummy")
        sys.modules.pop("qnet_dummy_backend", None)


@pytest.fixture
def dummy_backend(plugin):
    """The plug-in imported here: it registers itself."""
    import importlib
    importlib.import_module("qnet_dummy_backend")
    return plugin


def _logged(log):
    return {p.name: p.read_text().split() for p in log.iterdir()}


def test_a_new_backend_plugs_into_render_the_pool_and_the_cli(dummy_backend, volume, tmp_path):
    from qnet_addon import cli

    log = dummy_backend
    cam = _clipped_camera(volume)
    assert "dummy" in integrators.backends("dda")
    assert integrators.get("dda").backend != "dummy"           # lowest priority: never the default
    ref = render.render_dda(volume, cam, backend="numpy")[0]
    # render.py
    tau, info = render.render_dda(volume, cam, backend="dummy")
    np.testing.assert_array_equal(tau, ref)
    assert info["backend"] == "dummy" and _logged(log) == {f"pid-{os.getpid()}": ["trilinear"]}
    # the pool: spawned workers import the plug-in's module and find the backend by name
    for p in log.iterdir():
        p.unlink()
    r = pool.render(cam, "dda", volume=volume, workers=2, chunk=50, backend="dummy")
    np.testing.assert_array_equal(r.images["dda"], ref)
    assert r.meta["backends"] == {"dda": "dummy"}
    seen = _logged(log)
    assert seen and f"pid-{os.getpid()}" not in seen and set(seen) <= {f"pid-{p}" for p in r.meta["pool_pids"]}
    # the CLI
    vol_path, cam_path, out = tmp_path / "v.npz", tmp_path / "c.json", tmp_path / "tau.npy"
    volume.save(vol_path)
    cam.to_json(cam_path)
    for p in log.iterdir():
        p.unlink()
    rc = cli.main(["render", str(vol_path), "--camera-json", str(cam_path), "-o", str(out), "--backend", "dummy",
                   "--interpolation", "nearest"])
    assert rc == 0
    np.testing.assert_allclose(np.load(out), render.render_dda(volume, cam, "nearest")[0].astype(np.float32))
    assert _logged(log) == {f"pid-{os.getpid()}": ["nearest"]}
    assert cli.main(["render", str(vol_path), "--camera-json", str(cam_path), "-o", str(out),
                     "--backend", "nosuch"]) == 2


def test_a_new_field_brings_its_padding_to_the_bounds_and_the_camera_check(volume, tmp_path):
    from dataclasses import replace

    from qnet_addon import cli

    wide = integrators.register_field(integrators.Field("wide", "Wide", "A field two voxels beyond the centres",
                                                        2.0))
    base = integrators.get("dda", "numpy")
    integrators.register(replace(base, method="widedda", label="Wide DDA", fields=("wide",), module=None,
                                 kernel=lambda v, o, d, *, interpolation, **kw: base.kernel(
                                     v, o, d, interpolation="trilinear", **kw)))
    try:
        n = np.array(volume.shape, float)
        lo, hi = volume.bounds_index("wide")
        np.testing.assert_array_equal(lo, -wide.pad)
        np.testing.assert_array_equal(hi, n - 1 + wide.pad)
        # a camera 1.5 voxels beyond the last voxel centre: outside the trilinear field, inside "wide"
        idx = np.append((n - 1) / 2.0, 1.0)
        idx[0] = n[0] - 1 + 1.5
        pos = (volume.index_to_world @ idx)[:3]
        centre = (volume.index_to_world @ np.append((n - 1) / 2.0, 1.0))[:3]
        cam = CameraSpec(matrix_world=_look_at(pos, centre), lens=35.0, resolution_x=9, resolution_y=7,
                         clip_start=0.01, clip_end=100.0)
        render.check_renderable(volume, camera=cam, interpolation="trilinear")
        with pytest.raises(QNetError, match="camera is inside"):
            render.check_renderable(volume, camera=cam, interpolation="wide")
        with pytest.raises(QNetError, match="camera is inside"):
            render.render_method("widedda", volume, cam)
        with pytest.raises(QNetError, match="camera is inside"):
            pool.render(cam, "widedda", volume=volume, interpolation="wide", workers=1)
        # the CLI lists and accepts the new field and method
        vol_path, cam_path, out = tmp_path / "v.npz", tmp_path / "c.json", tmp_path / "tau.npy"
        volume.save(vol_path)
        cam.to_json(cam_path)
        assert cli.main(["render", str(vol_path), "--camera-json", str(cam_path), "-o", str(out),
                         "--method", "widedda", "--interpolation", "wide"]) == 2
        assert not out.exists()
        assert cli.main(["render", str(vol_path), "--camera-json", str(cam_path), "-o", str(out),
                         "--method", "widedda", "--interpolation", "wide", "--allow-inside"]) == 0
        np.testing.assert_allclose(np.load(out), render.render_dda(volume, cam, allow_inside=True)[0]
                                   .astype(np.float32))
    finally:
        integrators.unregister("widedda", "numpy")
        integrators.unregister_field("wide")
    with pytest.raises(QNetError, match="Unknown interpolation 'wide'"):
        volume.bounds_index("wide")


def test_a_backend_listed_in_plugins_registers_on_first_lookup(plugin, monkeypatch):
    """The one-line registry edit an in-package kernel needs: its module in PLUGINS."""
    from qnet_addon.integrators import registry

    monkeypatch.setattr(registry, "PLUGINS", ("qnet_dummy_backend",))
    monkeypatch.setattr(registry, "_plugins_loaded", False)
    assert "qnet_dummy_backend" not in sys.modules
    assert integrators.get("dda", "dummy").module == "qnet_dummy_backend"


# ------------------------------------------------------------- first-render compile stage
@pytest.mark.skipif(not integrators.get("dda", "numba").available, reason="numba does not import here")
def test_kernels_missing_from_the_cache_folder_are_named_and_the_render_says_it_compiles(volume, proxy, tmp_path,
                                                                                         monkeypatch):
    """A render whose compiled kernels are not in the on-disk cache (a new install, a new core version)
    spends 10-50 s compiling before any pixel: it says so first (the panel's stage line, the status bar,
    the CLI's stderr), and only then."""
    from qnet_addon import jit

    saved = jit.cache_dir()
    try:
        jit.set_cache_dir(str(tmp_path / "empty_cache"))
        pending = tasks._compile_pending(["dda", "qnet"], None)
        assert {"_nb_march", "_trace"} <= set(pending)
        assert tasks._compile_pending(["dda"], "numpy") == []          # NumPy compiles nothing
    finally:
        jit.set_cache_dir(saved)
    cam = _clipped_camera(volume)
    seen = []
    for pending in (["_trace"], []):
        monkeypatch.setattr(tasks, "_compile_pending", lambda methods, backend, p=pending: list(p))
        stages = []
        tasks.render_images(cam, ["qnet"], proxy=proxy, workers=1, progress=lambda p: stages.append(p["stage"]))
        seen.append(stages)
    assert seen[0][0] == tasks.COMPILING and seen[0][-1] == "rendering"
    assert tasks.COMPILING not in seen[1] and seen[1]


def test_the_cli_notes_a_slow_first_compile_on_a_terminal_only(monkeypatch):
    """``render`` says "compiling kernels" on stderr when its kernels are not cached, the render is
    still running after a moment, and stderr is a terminal: a log or a caller reading stderr (the
    tests, a farm) keeps its one-sentence errors, and a fast refusal prints nothing more."""
    import io
    import time as _time

    from qnet_addon import cli

    class Term(io.StringIO):
        def __init__(self, tty):
            super().__init__()
            self.tty = tty

        def isatty(self):
            return self.tty

    chosen = integrators.resolve(["dda"], "numba")
    for tty, pending, work_s, said in ((True, ["_nb_march"], 0.3, True), (False, ["_nb_march"], 0.3, False),
                                       (True, [], 0.3, False), (True, ["_nb_march"], 0.0, False)):
        monkeypatch.setattr(integrators, "pending_compiles", lambda entries, p=pending: list(p))
        err = Term(tty)
        monkeypatch.setattr(sys, "stderr", err)
        with cli._compile_note(chosen, after_s=0.05):
            _time.sleep(work_s)
        _time.sleep(0.1)                 # a timer that was not cancelled would have printed by now
        monkeypatch.undo()
        assert (tasks.COMPILING in err.getvalue()) is said, (tty, pending, work_s)
