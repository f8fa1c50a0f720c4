"""Render optical depth images with a pool of worker processes (dissertation §3.5).

:func:`render` splits an image's pixels over worker processes that each
compute their own pixels' rays from the camera description
(:meth:`CameraSpec.rays_for_pixels`) and write optical depth straight into an
image that lives in shared memory; the volume's density lives in shared memory
too, so nothing per pixel is ever sent between processes.

Schedules
    ``"static"``: worker ``w`` of ``n`` owns the contiguous flat pixel range
    ``[w N / n, (w + 1) N / n)`` (row-major, row 0 at the top) and works
    through it ``chunk`` pixels at a time.
    ``"dynamic"``: workers take the next chunk ``[k chunk, (k + 1) chunk)``
    from a shared, lock-protected counter until none are left, so a worker
    whose pixels miss the volume (which costs almost nothing) simply takes
    more chunks.

Results do not depend on the schedule, the chunk size or the number of
workers, bit for bit: :func:`dda.march` and ``proxy.optical_depth`` treat
every ray on its own, with row-independent arithmetic (:mod:`.linalg`; tested
in tests/test_row_independence.py), so the DDA image equals
:func:`render.render_dda`'s and the Q-Net image equals
:func:`qnet_reference`'s.

Processes start with ``spawn`` by default everywhere (Blender is
multithreaded, so ``fork`` is unsafe there); ``fork`` works too.  Workers
never import bpy: a spawned worker's process target is this module imported
as top-level ``qnet_addon.pool`` (not as a subpackage of the Blender
extension, whose ``__init__`` imports bpy), by a reference that only the child
resolves (:class:`_WorkerMain`), so the parent never imports the core under a
second name; and while spawn processes start the parent's ``__main__`` is
hidden so that multiprocessing does not re-run a user script in the workers.
The interpreter and the import path are the launcher's (:mod:`.procs`).

:func:`render` starts its workers for one call; a :class:`RenderPool` keeps
them for many renders (process start-up, imports and numba kernel loading then
happen once), survives cancelled renders and errors that workers report, and
starts afresh after a worker death.

``worker_init`` (like :class:`multiprocessing.pool.Pool`'s ``initializer``): a
function, or ``"module:function"``, that every worker calls with
``worker_init_args`` once, after its imports and before its first render; for
example to load a plug-in, set up logging, or (in tests) replace a kernel with
one that is slow, fails or crashes.  With ``spawn`` it must be importable by
name (a module-level function) and its arguments are passed the way process
arguments are (shared values and locks from the pool's start method work).  If
it raises, every render on that pool fails with one sentence that says so.

Everything is cleaned up in ``finally``: workers are stopped, joined and if
need be terminated (never left running), and the shared memory segments
(named ``qnet_...``) are unlinked, on success, error, cancel and worker death.
"""
from __future__ import annotations

import contextlib
import importlib
import io
import numbers
import os
import secrets
import sys
import time
import types
from dataclasses import dataclass, field

from .errors import (QNetError, RenderCancelled, WorkerDied, cancel_test, describe, from_name, report,
                     worker_died)
from .procs import CORE_PARENT, python_executable

__all__ = ["render", "RenderPool", "SessionPool", "SESSION", "qnet_reference", "RenderResult", "RenderCancelled", "WorkerDied",
           "METHODS", "SHM_PREFIX"]


def __getattr__(name):
    # METHODS follows the integrator registry (backends registered later count too).
    if name == "METHODS":
        from . import integrators
        return integrators.methods()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


#: Every shared memory segment this module creates is named with this prefix.
SHM_PREFIX = "qnet_"
START_METHODS = ("spawn", "fork")
#: The options of a :class:`RenderPool` itself (the rest are per render).
POOL_ARGS = ("workers", "start_method", "worker_init", "worker_init_args")
SCHEDULES = ("dynamic", "static")

# How long stopped workers get to finish their chunk before they are terminated.
_STOP_GRACE_S = 3.0
# Parent poll period: cancel checks, progress calls and death detection.
_POLL_S = 0.05
_PROGRESS_EVERY_S = 0.1
_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")




@dataclass
class RenderResult:
    """What :func:`render` returns.

    ``images``: ``{"dda": (H, W) float64, "qnet": (H, W) float64}`` for the
    methods asked for (any method of :mod:`.integrators` whose entries are ``per_ray``).  ``timings`` (seconds): ``wall_s`` (the whole call),
    ``setup_s`` (call start until every worker was ready: checks, shared
    memory, process start, imports, kernel load), ``first_ready_s`` (until
    the first worker was ready), ``render_s`` (all workers ready until the
    image was complete), ``teardown_s`` (joining workers, freeing memory),
    ``method_s`` ``{"dda": ..., "qnet": ...}`` and ``rays_s`` summed over
    workers, ``worker_busy_s`` (wall time in chunks), ``worker_cpu_s`` (CPU time in
    the chunk loop; below busy time when the machine is oversubscribed) and
    ``worker_startup_s`` per worker.
    ``stats``: ``rays``, ``rays_hit`` and ``voxel_steps`` (from the methods that
    count cell steps, e.g. the DDA; None without one), ``chunks_per_worker``,
    ``pixels_per_worker``, ``chunks``.  ``meta``: ``interpolation``,
    ``backends`` ``{method: backend}``, ``density_multiplier``, ``pool_pids``.
    """

    images: dict
    timings: dict
    stats: dict
    width: int
    height: int
    methods: tuple
    workers: int
    schedule: str
    chunk: int
    start_method: str
    meta: dict = field(default_factory=dict)


# --------------------------------------------------------------------------
# Argument checks (parent)
# --------------------------------------------------------------------------

def _parse_methods(methods):
    from . import integrators

    return integrators.expand_methods(methods)


def _whole(name, value, minimum=1):
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise QNetError(f"The render {name} is {value!r}; give a whole number of at least {minimum}.")
    return int(value)


def _as_camera(camera, resolution):
    from .io.camera import CameraSpec

    if isinstance(camera, dict):
        camera = CameraSpec.from_dict(camera)
    elif not isinstance(camera, CameraSpec):
        raise QNetError(f"The camera is a {type(camera).__name__}; pass a CameraSpec or its dict.")
    if resolution is not None:
        try:
            w, h = (int(v) for v in resolution)
        except (TypeError, ValueError):
            raise QNetError(f"The render resolution is {resolution!r}; give (width, height) in pixels.") from None
        if w < 1 or h < 1:
            raise QNetError(f"The render resolution is {w}x{h}; use at least 1x1 pixels.")
        camera = camera.with_resolution(w, h)
    return camera


# --------------------------------------------------------------------------
# Shared memory and process start (parent)
# --------------------------------------------------------------------------

class _Segments:
    """Shared memory segments created by the parent; ``free()`` closes and unlinks all."""

    def __init__(self):
        self.segs = []

    def create(self, tag, nbytes):
        from multiprocessing import shared_memory

        for _ in range(16):
            name = f"{SHM_PREFIX}{os.getpid():x}_{secrets.token_hex(4)}_{tag}"
            try:
                shm = shared_memory.SharedMemory(name=name, create=True, size=max(1, int(nbytes)))
            except FileExistsError:
                continue
            self.segs.append(shm)
            return shm
        raise QNetError("Could not create a shared memory segment for the render; free some memory and try again.")

    def free(self):
        while self.segs:
            shm = self.segs.pop()
            try:
                shm.close()
            except BufferError:  # a view is still alive somewhere; unlinking still frees the name
                pass
            except OSError:
                pass
            try:
                shm.unlink()
            except (FileNotFoundError, OSError):
                pass


class _Import:
    """Pickles as ``importlib.import_module(name)``: the module is imported where it is unpickled."""

    def __init__(self, name):
        self.name = name

    def __reduce__(self):
        return importlib.import_module, (self.name,)


class _WorkerMain:
    """The process target of spawned workers: :func:`_worker_main` of top-level ``qnet_addon.pool``.

    Inside Blender this module is ``bl_ext.<repo>.qnet_optical_depth.qnet_addon.pool``;
    a worker unpickling a reference to *that* would import the extension's
    ``__init__`` and so bpy.  This object pickles as ``getattr(import_module(
    "qnet_addon.pool"), "_worker_main")``, which only the child evaluates, so the
    parent never imports the core under the top-level name too.  The child finds
    it because the core's parent folder is on ``sys.path`` while workers start
    (they copy the parent's), see :func:`start_guard`."""

    def __reduce__(self):
        return getattr, (_Import("qnet_addon.pool"), "_worker_main")

    def __call__(self, *args):
        return _worker_main(*args)


@contextlib.contextmanager
def start_guard(start_method):
    """While spawn workers start: hide ``__main__`` (no re-import of a user script),
    put the core's parent directory on ``sys.path`` (workers import the top-level
    ``qnet_addon``), ask BLAS/OpenMP for one thread, and use a Python interpreter
    rather than the Blender binary.  Everything is restored afterwards.

    Public because every process pool the core starts needs it, not only the render
    pool: the Dask local cluster (:mod:`.distributed.runner`) holds it for its whole life."""
    if start_method != "spawn":
        yield
        return
    import multiprocessing.spawn as mp_spawn

    saved_main = sys.modules.get("__main__")
    stub = types.ModuleType("__main__")
    stub.__spec__ = None
    root = CORE_PARENT if __package__ != "qnet_addon" else None
    added_path = root is not None and root not in sys.path
    saved_env = {k: os.environ.get(k) for k in _THREAD_ENV}
    saved_exe = mp_spawn.get_executable()
    exe = python_executable()
    exe = exe if exe != sys.executable else None
    try:
        sys.modules["__main__"] = stub
        if added_path:
            sys.path.insert(0, root)
        for k, v in saved_env.items():
            if v is None:
                os.environ[k] = "1"
        if exe is not None:
            mp_spawn.set_executable(exe)
        yield
    finally:
        if saved_main is not None:
            sys.modules["__main__"] = saved_main
        else:
            sys.modules.pop("__main__", None)
        if added_path:
            with contextlib.suppress(ValueError):
                sys.path.remove(root)
        for k, v in saved_env.items():
            if v is None:
                os.environ.pop(k, None)
        if exe is not None:
            mp_spawn.set_executable(saved_exe)


def _stop_processes(procs, grace):
    """Join ``procs`` for up to ``grace`` seconds, then terminate and kill what is left."""
    deadline = time.monotonic() + grace
    for p in procs:
        if p.pid is not None:
            p.join(max(0.0, deadline - time.monotonic()))
    for p in procs:
        if p.pid is not None and p.is_alive():
            p.terminate()
    for p in procs:
        if p.pid is not None:
            p.join(1.0)
    for p in procs:
        if p.pid is not None and p.is_alive():
            p.kill()
            p.join()
    for p in procs:
        if p.pid is not None:
            with contextlib.suppress(Exception):
                p.close()


def _died(code):
    return worker_died("A render worker", code, "no image was produced — try again, or use fewer workers")


def _cancelled():
    return RenderCancelled("The render was cancelled; no image was produced.")


def _check_size(width, height, n_methods, volume):
    """One sentence, before any segment is made, unless the image fits: at most MAX_IMAGE_SIDE a side,
    its shared segment (8 bytes per pixel and method, plus the volume) within /dev/shm's free space,
    and the parent's copy of it within the available memory."""
    import numpy as np

    from .limits import check_image_size, check_memory, shared_memory_free

    check_image_size(width, height, 2 * 8 * n_methods, "render at a lower resolution")
    grid = getattr(volume, "density", None)
    need = 8 * n_methods * width * height + (int(grid.nbytes) if isinstance(grid, np.ndarray) else 0)
    free = shared_memory_free()
    if free is not None:
        check_memory(need, f"The {width}x{height} render's shared image", "render at a lower resolution",
                     available=free, where="shared memory (/dev/shm)")


class _Job:
    """The checked arguments of one render."""

    def __init__(self, camera, methods, volume, proxy, interpolation, density_multiplier, resolution,
                 schedule, chunk, cancel, progress, allow_inside, backend=None):
        from . import integrators

        self.methods = _parse_methods(methods)
        self.entries = integrators.resolve(self.methods, backend)
        for e in self.entries.values():
            if not e.per_ray:
                raise QNetError(f"The {e.label} does not give each ray its own result independently of the "
                                "others, so a split render would differ from a whole one; render it in one "
                                "process (render.render_method).")
        self.camera = _as_camera(camera, resolution)
        self.width, self.height = self.camera.image_size()
        self.n_pix = self.width * self.height
        _check_size(self.width, self.height, len(self.methods), volume)
        self.interpolation = integrators.get_field(interpolation).name   # None: the default field
        self.fields = {m: e.field(self.interpolation) for m, e in self.entries.items()}
        self.density_multiplier = integrators.density_multiplier_value(density_multiplier)
        if schedule not in SCHEDULES:
            raise QNetError(f"Unknown schedule {schedule!r}; use 'dynamic' or 'static'.")
        self.schedule = schedule
        self.chunk = _whole("chunk size", chunk)
        self.n_chunks = -(-self.n_pix // self.chunk)
        self.volume = volume
        on_volume = [m for m, e in self.entries.items() if e.source == "volume"]
        on_proxy = [m for m, e in self.entries.items() if e.source == "proxy"]
        if on_volume:
            label = self.entries[on_volume[0]].label
            if volume is None:
                raise QNetError(f"The {label} render needs a volume; pass volume= (or render only "
                                f"{' or '.join(repr(m) for m in on_proxy) or 'a proxy method'}).")
            from .render import check_renderable

            # One check, for the field that reaches furthest (the others lie inside its box).
            widest = max(on_volume, key=lambda m: self.entries[m].pad(self.fields[m]))
            check_renderable(volume, allow_inside, self.camera, self.fields[widest])
        self.proxy_bytes = None
        if on_proxy:
            from .proxy import Proxy

            if not isinstance(proxy, Proxy):
                label = self.entries[on_proxy[0]].label
                raise QNetError(f"The {label} render needs a fitted proxy; pass proxy= (a Proxy), or render "
                                f"only {' or '.join(repr(m) for m in on_volume) or 'a volume method'}.")
            self.proxy_bytes = proxy.to_bytes()
        self.is_cancelled = cancel_test(cancel)
        self.progress = progress


def _check_worker_init(worker_init, worker_init_args, start_method):
    """``(worker_init, args)`` for the workers, or None; one sentence for what cannot work."""
    if worker_init is None:
        return None
    if isinstance(worker_init, str):
        mod, sep, attr = worker_init.partition(":")
        if not (sep and mod and attr):
            raise QNetError(f"worker_init is {worker_init!r}; give a function or 'module:function'.")
    elif not callable(worker_init):
        raise QNetError(f"worker_init is a {type(worker_init).__name__}; give a function or 'module:function'.")
    elif start_method == "spawn":
        import pickle

        try:
            pickle.dumps(worker_init)
        except Exception:  # noqa: BLE001 - pickling raises several types
            raise QNetError(f"worker_init {_init_name(worker_init)} cannot be sent to spawned workers; "
                            "use a module-level function or 'module:function'.") from None
    if not isinstance(worker_init_args, (tuple, list)):
        raise QNetError(f"worker_init_args is a {type(worker_init_args).__name__}; give a tuple of arguments.")
    return worker_init, tuple(worker_init_args)


def _init_name(worker_init):
    if isinstance(worker_init, str):
        return repr(worker_init)
    return f"{getattr(worker_init, '__module__', '?')}.{getattr(worker_init, '__qualname__', worker_init)}"


def _check_workers(workers, start_method):
    workers = _whole("worker count", (os.cpu_count() or 1) if workers is None else workers)
    start_method = "spawn" if start_method is None else start_method
    if start_method not in START_METHODS:
        raise QNetError(f"Unknown start method {start_method!r}; use 'spawn' or 'fork'.")
    import multiprocessing

    try:
        ctx = multiprocessing.get_context(start_method)
    except ValueError:
        raise QNetError(f"The {start_method!r} start method is not available on this system; use 'spawn'.") \
            from None
    return workers, start_method, ctx


class RenderPool:
    """Render worker processes kept for several renders, so that start-up is paid once.

    ::

        with RenderPool(workers=2) as rp:            # spawn by default
            a = rp.render(camera, "dda", volume=vol)
            b = rp.render(camera2, "both", volume=vol, proxy=prx)

    :meth:`render` takes the arguments of the module-level :func:`render` (except
    :data:`POOL_ARGS`: ``workers``, ``start_method``, ``worker_init`` and
    ``worker_init_args``, fixed per pool) and starts the workers the first time.
    A cancelled render, or an error a worker reports, leaves the pool ready
    for the next render; a dead worker, or workers that do not stop within a few
    seconds, close the pool and the next render starts fresh workers.
    :meth:`close` (or leaving the ``with`` block) stops and joins every worker.
    One render at a time (not thread-safe); use it from one thread.
    """

    def __init__(self, workers=None, start_method=None, worker_init=None, worker_init_args=()):
        self.workers, self.start_method, self._ctx = _check_workers(workers, start_method)
        self._init = _check_worker_init(worker_init, worker_init_args, self.start_method)
        self._procs = []
        self._conns = []
        self._shared = None
        self._job_id = 0

    # -------------------------------------------------------------- lifetime
    @property
    def running(self) -> bool:
        """True while worker processes are up."""
        return bool(self._procs)

    def pids(self):
        """Process ids of the workers (empty when not running)."""
        return [p.pid for p in self._procs]

    def start(self):
        """Start the workers now (otherwise the first :meth:`render` does)."""
        if self._procs:
            if all(p.is_alive() for p in self._procs):
                return
            self.close()
        ctx = self._ctx
        counter = ctx.Value("q", 0)
        stop = ctx.RawValue("b", 0)
        done = ctx.RawArray("q", self.workers)
        target = _WorkerMain() if self.start_method == "spawn" else _worker_main
        try:
            with start_guard(self.start_method):
                for i in range(self.workers):
                    mine, theirs = ctx.Pipe(duplex=True)
                    p = ctx.Process(target=target, args=(theirs, counter, stop, done, i, os.getpid(), self._init),
                                    name=f"qnet-render-{i}", daemon=True)
                    self._procs.append(p)
                    self._conns.append(mine)
                    try:
                        p.start()
                    finally:
                        theirs.close()
        except BaseException:
            self.close()
            raise
        self._shared = (counter, stop, done)

    def close(self):
        """Stop and join every worker (terminating any that do not exit promptly)."""
        procs, conns = self._procs, self._conns
        self._procs, self._conns, self._shared = [], [], None
        if not procs:
            return
        for c in conns:
            with contextlib.suppress(Exception):
                c.send(("exit",))
        try:
            _stop_processes(procs, _STOP_GRACE_S)
        finally:
            for c in conns:
                with contextlib.suppress(Exception):
                    c.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        with contextlib.suppress(Exception):
            self.close()

    # ---------------------------------------------------------------- render
    def render(self, camera, methods, volume=None, proxy=None, interpolation=None,
               density_multiplier=1.0, resolution=None, schedule="dynamic", chunk=4096, cancel=None,
               progress=None, allow_inside=False, backend=None) -> RenderResult:
        """One render on this pool's workers; see the module-level :func:`render`."""
        t_call = time.perf_counter()
        job = _Job(camera, methods, volume, proxy, interpolation, density_multiplier, resolution, schedule,
                   chunk, cancel, progress, allow_inside, backend)
        if job.is_cancelled():
            raise _cancelled()
        self.start()
        t_started = time.perf_counter()
        return self._run(job, t_call, t_started)

    def _run(self, job, t_call, t_started):
        import multiprocessing.connection

        import numpy as np

        from . import integrators

        counter, stop, done = self._shared
        nw = min(self.workers, job.n_chunks)
        procs, conns = self._procs[:nw], self._conns[:nw]
        with counter.get_lock():
            counter.value = 0
        stop.value = 0
        for i in range(self.workers):
            done[i] = 0
        self._job_id += 1
        job_id = self._job_id
        methods, n_pix = job.methods, job.n_pix
        segs = _Segments()
        results, errors, ready_at = {}, [], {}
        replied = set()
        dead = []
        finished = False
        img_view = None

        def handle(i, msg):
            if len(msg) < 2 or msg[1] != job_id:
                return
            kind = msg[0]
            if kind == "ready":
                ready_at[i] = time.perf_counter()
            elif kind == "done":  # the worker's share is written (or it stopped early)
                results[i] = msg[2]
                replied.add(i)
            elif kind == "error":
                replied.add(i)
                errors.append(from_name(msg[2], msg[3]))

        def poll(timeout):
            """Read what the job's workers sent; record the ones that died without replying."""
            waitables = {conns[i]: i for i in range(nw) if i not in replied}
            waitables.update({procs[i].sentinel: i for i in range(nw) if i not in replied})
            if not waitables:
                return
            for obj in multiprocessing.connection.wait(list(waitables), timeout=timeout):
                i = waitables[obj]
                if i in replied:
                    continue
                try:
                    while conns[i].poll():
                        handle(i, conns[i].recv())
                except (EOFError, OSError):
                    pass
                if i not in replied and not procs[i].is_alive():
                    procs[i].join(1.0)
                    replied.add(i)
                    dead.append(procs[i].exitcode)

        try:
            img_shm = segs.create("img", len(methods) * n_pix * 8)
            cfg = {
                "job": job_id, "camera": job.camera.to_dict(), "n_pix": n_pix, "methods": methods,
                "backends": {m: e.backend for m, e in job.entries.items()}, "fields": job.fields,
                "modules": integrators.worker_modules(job.entries.values()),
                "density_multiplier": job.density_multiplier,
                "schedule": job.schedule, "chunk": job.chunk, "workers": nw, "img": img_shm.name,
                "proxy": job.proxy_bytes,
            }
            if any(e.source == "volume" for e in job.entries.values()):
                dens = np.asarray(job.volume.density)
                if dens.dtype not in (np.float32, np.float64):
                    dens = dens.astype(np.float32)
                vol_shm = segs.create("vol", dens.nbytes)
                view = np.ndarray(dens.shape, dtype=dens.dtype, buffer=vol_shm.buf)
                view[...] = dens
                del view
                cfg["volume"] = {"name": vol_shm.name, "shape": tuple(int(s) for s in dens.shape),
                                 "dtype": dens.dtype.str,
                                 "index_to_world": np.asarray(job.volume.index_to_world, np.float64).tolist()}
            for i in range(nw):
                try:
                    conns[i].send(("job", cfg))
                except (OSError, ValueError):
                    replied.add(i)
                    dead.append(procs[i].exitcode if not procs[i].is_alive() else None)
            last_progress = -1.0
            while len(replied) < nw:
                if dead:
                    raise _died(dead[0])
                if errors:
                    raise errors[0]
                poll(_POLL_S)
                if job.is_cancelled():
                    raise _cancelled()
                now = time.perf_counter()
                if job.progress is not None and now - last_progress >= _PROGRESS_EVERY_S:
                    last_progress = now
                    job.progress(int(sum(done[:nw])), n_pix)
            if dead:
                raise _died(dead[0])
            if errors:
                raise errors[0]
            if job.progress is not None:
                job.progress(n_pix, n_pix)
            img_view = np.ndarray((len(methods), n_pix), dtype=np.float64, buffer=img_shm.buf)
            images = {m: np.array(img_view[k]).reshape(job.height, job.width) for k, m in enumerate(methods)}
            img_view = None
            finished = True
            t_done = time.perf_counter()
        finally:
            img_view = None
            if not finished:
                # Stop the others at their next chunk and wait for their replies, so that the
                # pool can be reused; workers that died or do not answer in time close it.
                stop.value = 1
                deadline = time.monotonic() + _STOP_GRACE_S
                while len(replied) < nw and time.monotonic() < deadline:
                    poll(0.05)
                if dead or len(replied) < nw:
                    self.close()
            segs.free()

        ws = [results[i] for i in range(nw)]
        t_ready = max(ready_at.values()) if len(ready_at) == nw else t_started
        t_first = min(ready_at.values()) if ready_at else t_started
        timings = {
            "wall_s": t_done - t_call,
            "setup_s": t_ready - t_call,
            "start_s": t_started - t_call,
            "first_ready_s": t_first - t_call,
            "render_s": t_done - t_ready,
            "teardown_s": 0.0,
            "method_s": {m: float(sum(w["method_s"][m] for w in ws)) for m in methods},
            "rays_s": float(sum(w["rays_s"] for w in ws)),
            "worker_busy_s": [w["busy_s"] for w in ws],
            "worker_cpu_s": [w["cpu_s"] for w in ws],
            "worker_startup_s": [w["startup_s"] for w in ws],
        }
        counted = any(e.steps for e in job.entries.values())
        stats = {
            "rays": n_pix,
            "rays_hit": int(sum(w["rays_hit"] for w in ws)) if counted else None,
            "voxel_steps": int(sum(w["voxel_steps"] for w in ws)) if counted else None,
            "chunks": int(sum(w["chunks"] for w in ws)),
            "chunks_per_worker": [w["chunks"] for w in ws],
            "pixels_per_worker": [w["pixels"] for w in ws],
        }
        return RenderResult(images=images, timings=timings, stats=stats, width=job.width, height=job.height,
                            methods=methods, workers=nw, schedule=job.schedule, chunk=job.chunk,
                            start_method=self.start_method,
                            meta={"interpolation": job.interpolation,
                                  "backends": {m: e.backend for m, e in job.entries.items()},
                                  "density_multiplier": job.density_multiplier,
                                  "pool_pids": self.pids()})


# --------------------------------------------------------------------------
# One pool for an application session (Blender's)
# --------------------------------------------------------------------------

class SessionPool:
    """At most one :class:`RenderPool` kept between renders while :attr:`enabled`, so that a
    single render (the panel's Render button) does not pay for process start-up, imports and
    kernel loading each time.

    ::

        SESSION.enable()                          # the extension's register()
        with SESSION.use(workers=2) as rp:        # rp: a running RenderPool, or None when disabled
            ...
        SESSION.close()                           # a new file: the workers stop (started again on use)
        SESSION.disable()                         # unregister(): close, and no pool from now on

    The pool is started afresh when the workers asked for, the pool options or the import
    path differ from those it was started with (the workers copied the import path when they
    started, e.g. before PyTorch was installed).  :meth:`use` holds a lock for the render, so
    :meth:`close` from another thread waits for a running render to end (it is cancelled
    first by whoever closes) before it stops the workers; after ``timeout`` it stops them anyway.
    """

    def __init__(self):
        import threading

        self._lock = threading.RLock()
        self._pool = None
        self._key = None
        self.enabled = False

    @property
    def running(self) -> bool:
        return self._pool is not None and self._pool.running

    def pids(self):
        pool = self._pool
        return pool.pids() if pool is not None else []

    def enable(self):
        self.enabled = True

    def disable(self, timeout=30.0):
        self.enabled = False
        self.close(timeout)

    @contextlib.contextmanager
    def use(self, workers=None, **pool_args):
        """The session's pool for ``workers`` and the :data:`POOL_ARGS` ``pool_args`` (started if
        need be), held for the ``with`` block; None when the session pool is disabled."""
        if not self.enabled:
            yield None
            return
        workers, start_method, _ = _check_workers(workers, pool_args.pop("start_method", None))
        init = pool_args.get("worker_init")
        key = (workers, start_method, init if isinstance(init, str) else id(init),
               repr(pool_args.get("worker_init_args", ())), tuple(sys.path))
        with self._lock:
            if self._pool is not None and self._key != key:
                self._close_locked()
            if self._pool is None:
                self._pool = RenderPool(workers, start_method, **pool_args)
                self._key = key
            yield self._pool

    def close(self, timeout=30.0):
        """Stop the workers (no-op when none run); the next :meth:`use` starts new ones."""
        got = self._lock.acquire(timeout=timeout)
        try:
            self._close_locked()
        finally:
            if got:
                self._lock.release()

    def _close_locked(self):
        pool, self._pool, self._key = self._pool, None, None
        if pool is not None:
            pool.close()


#: The session pool of this process (enabled by the Blender extension's register()).
SESSION = SessionPool()


# --------------------------------------------------------------------------
# The public entry point (parent)
# --------------------------------------------------------------------------

def render(camera, methods, volume=None, proxy=None, interpolation=None, density_multiplier=1.0,
           resolution=None, workers=None, schedule="dynamic", chunk=4096, start_method=None,
           cancel=None, progress=None, allow_inside=False, backend=None, worker_init=None,
           worker_init_args=()) -> RenderResult:
    """Optical depth images of ``camera`` by DDA and/or Q-Net in worker processes.

    camera : CameraSpec or its dict; ``resolution=(W, H)`` overrides its size.
    methods : "dda", "qnet", "both" or a collection of method names of
        :mod:`.integrators` (one pass).
    volume : Volume (needed for "dda"); proxy : Proxy (needed for "qnet").
    interpolation : a field of :mod:`.integrators.fields` ("trilinear", "nearest"; None: the
        default, trilinear) for the methods that read the volume; density_multiplier : float (all).
    backend : None (the best available backend of each method), one backend name for every
        method, or ``{method: backend}``; any registered backend, looked up by name.
    workers : processes to use (default ``os.cpu_count()``; never more than chunks).
    schedule : "dynamic" (shared chunk counter) or "static" (one contiguous block each).
    chunk : pixels per unit of work (cancel, progress and dynamic scheduling granularity).
    start_method : "spawn" (default, everywhere) or "fork".
    cancel : callable or threading.Event-like; polled by the parent, raises
        :class:`RenderCancelled`.  progress : ``progress(done_pixels, total_pixels)``,
        called by the parent about every 0.1 s and once at the end.
    allow_inside : as :func:`render.render_dda` (the camera may sit inside the volume).
    worker_init, worker_init_args : run in every worker before it renders (see the module
        docstring).

    The workers live for this call only (see :class:`RenderPool` to keep them).
    The DDA image equals ``render_dda(volume, camera, ...)`` bit for bit; the Q-Net
    image equals :func:`qnet_reference`.  Every method honours the camera clip range
    (``t_near``/``t_far`` of each pixel's ray), Q-Net included.
    Raises :class:`QNetError` (one sentence) for bad arguments and worker errors,
    :class:`WorkerDied` when a worker process dies, :class:`RenderCancelled`.
    """
    t_call = time.perf_counter()
    workers, start_method, _ = _check_workers(workers, start_method)
    job = _Job(camera, methods, volume, proxy, interpolation, density_multiplier, resolution, schedule,
               chunk, cancel, progress, allow_inside, backend)
    if job.is_cancelled():
        raise _cancelled()
    rp = RenderPool(min(workers, job.n_chunks), start_method, worker_init, worker_init_args)
    try:
        rp.start()
        result = rp._run(job, t_call, time.perf_counter())
    finally:
        t_close = time.perf_counter()
        rp.close()
    t_end = time.perf_counter()
    result.timings["teardown_s"] = t_end - t_close
    result.timings["wall_s"] = t_end - t_call
    return result


def qnet_reference(proxy, camera, density_multiplier=1.0, resolution=None, backend=None):
    """The Q-Net image :func:`render` produces, computed in this process (for tests and
    for a no-pool fallback): :func:`render.render_method`, the one Q-Net render path."""
    from .render import render_method

    return render_method("qnet", proxy, _as_camera(camera, resolution), None, float(density_multiplier),
                         backend=backend)[0]


# --------------------------------------------------------------------------
# Worker side
# --------------------------------------------------------------------------

def _worker_main(conn, counter, stop, done, wid, parent, init=None):
    """Process target: run the pool's ``worker_init``, then the jobs the parent sends
    until told to exit (or orphaned).

    Per job it sends ``("ready", job, t)`` once attached, then ``("done", job, stats)``
    or ``("error", job, class, sentence)``; never lets a traceback escape."""
    try:
        init_failed = _run_worker_init(init)
        while True:
            if not conn.poll(0.25):
                if os.getppid() != parent:
                    break
                continue
            msg = conn.recv()
            if msg[0] != "job":
                break
            cfg = msg[1]
            if init_failed:
                conn.send(("error", cfg["job"], "QNetError", init_failed))
                continue
            try:
                conn.send(("done", cfg["job"], _run_job(cfg, conn, counter, stop, done, wid, parent)))
            except Exception as exc:  # noqa: BLE001 - reported as one sentence
                conn.send(("error", cfg["job"], *report(exc, "A render worker", "use fewer workers, a smaller "
                                                        "chunk or a lower resolution")))
    except (KeyboardInterrupt, EOFError, OSError):
        pass
    finally:
        with contextlib.suppress(Exception):
            conn.close()
        # Leave without a full interpreter shutdown (hundreds of ms with numpy and numba
        # loaded, which the parent would wait for); everything has been reported.
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        os._exit(0)


def _run_worker_init(init):
    """Call the pool's ``worker_init`` here; None, or the sentence every render will report."""
    if init is None:
        return None
    fn, args = init
    try:
        if isinstance(fn, str):
            mod, _, attr = fn.partition(":")
            fn = getattr(importlib.import_module(mod), attr)
        fn(*args)
    except Exception as exc:  # noqa: BLE001 - reported as one sentence
        return (f"The render pool's worker_init {_init_name(init[0])} failed in a worker "
                f"({describe(exc)}); fix it or start the pool without it.")
    return None


def _run_job(cfg, conn, counter, stop, done, wid, parent):
    t0 = time.perf_counter()
    from multiprocessing import shared_memory

    import numpy as np

    from .io.camera import CameraSpec

    job = cfg["job"]
    methods = cfg["methods"]
    n_pix = cfg["n_pix"]
    chunk = cfg["chunk"]
    dm = cfg["density_multiplier"]
    fields = cfg["fields"]
    camera = CameraSpec.from_dict(cfg["camera"])
    segs = []
    img = vol = prx = dens = None
    try:
        shm = shared_memory.SharedMemory(name=cfg["img"])
        segs.append(shm)
        img = np.ndarray((len(methods), n_pix), dtype=np.float64, buffer=shm.buf)
        from . import integrators

        integrators.import_modules(cfg["modules"])     # they register backends from outside the core
        entries = [integrators.get(m, cfg["backends"][m]) for m in methods]  # checks availability
        _one_thread_per_worker()   # (the availability check imported numba)
        if cfg.get("volume") is not None:
            from .io.volume import Volume

            v = cfg["volume"]
            vshm = shared_memory.SharedMemory(name=v["name"])
            segs.append(vshm)
            dens = np.ndarray(v["shape"], dtype=np.dtype(v["dtype"]), buffer=vshm.buf)
            vol = Volume(dens, np.asarray(v["index_to_world"]))
        if cfg.get("proxy") is not None:
            from .proxy import load_proxy

            prx = load_proxy(io.BytesIO(cfg["proxy"]))
        sources = [vol if e.source == "volume" else prx for e in entries]
        # Load (or compile) the kernels now, so that start-up is not billed to the first chunk.
        o1, d1, tn1, tf1 = camera.rays_for_pixels(0, 1)
        for m, e, src in zip(methods, entries, sources):
            e.integrate(src, o1, d1, interpolation=fields[m], density_multiplier=dm, t_min=tn1, t_max=tf1)
        _one_thread_per_worker()   # again: the warm-up may have imported torch
        conn.send(("ready", job, time.perf_counter()))
        startup = time.perf_counter() - t0

        if cfg["schedule"] == "static":
            nw = cfg["workers"]
            ranges = _static_ranges(wid * n_pix // nw, (wid + 1) * n_pix // nw, chunk)
        else:
            ranges = _dynamic_ranges(counter, n_pix, chunk)

        m_s = {m: 0.0 for m in methods}
        rays_s = busy = 0.0
        cpu0 = time.process_time()
        hits = steps_total = chunks = pixels = 0
        for s, e in ranges:
            if stop.value or os.getppid() != parent:
                break
            tc = time.perf_counter()
            o, d, tn, tf = camera.rays_for_pixels(s, e)
            rays_s += time.perf_counter() - tc
            for k, (m, entry, src) in enumerate(zip(methods, entries, sources)):
                tm = time.perf_counter()
                out = entry.integrate(src, o, d, interpolation=fields[m], density_multiplier=dm, t_min=tn,
                                      t_max=tf, return_steps=entry.steps, **entry.checked)
                if entry.steps:
                    out, st = out
                    hits += int(np.count_nonzero(st))
                    steps_total += int(st.sum())
                img[k, s:e] = out
                m_s[m] += time.perf_counter() - tm
            chunks += 1
            pixels += e - s
            done[wid] += e - s
            busy += time.perf_counter() - tc
        return {"method_s": m_s, "rays_s": rays_s, "busy_s": busy, "startup_s": startup,
                "cpu_s": time.process_time() - cpu0,
                "rays_hit": hits, "voxel_steps": steps_total, "chunks": chunks, "pixels": pixels}
    finally:
        img = vol = prx = dens = None  # noqa: F841 - drop the views before closing the segments
        for shm in segs:
            with contextlib.suppress(Exception):
                shm.close()


def _one_thread_per_worker():
    """The pool's processes are the parallelism: kernels that thread (numba, torch) get one thread."""
    numba = sys.modules.get("numba")
    if numba is not None:
        with contextlib.suppress(Exception):
            numba.set_num_threads(1)
    torch = sys.modules.get("torch")
    if torch is not None:
        with contextlib.suppress(Exception):
            torch.set_num_threads(1)


def _static_ranges(lo, hi, chunk):
    """[lo, hi) cut at the multiples of ``chunk`` (the dynamic schedule's chunk grid)."""
    s = lo
    while s < hi:
        e = min(hi, (s // chunk + 1) * chunk)
        yield s, e
        s = e


def _dynamic_ranges(counter, n_pix, chunk):
    while True:
        with counter.get_lock():
            k = counter.value
            counter.value = k + 1
        s = k * chunk
        if s >= n_pix:
            return
        yield s, min(s + chunk, n_pix)
