"""Fault injection for the render pool's workers, through the pool's documented
``worker_init`` (the core knows nothing of it).

A :class:`Faults` holds switches shared with the workers.  :func:`install` runs in
every worker (``**faults.pool_options()``: ``worker_init=install`` and its
arguments) and wraps
``CameraSpec.rays_for_pixels``, which a worker calls once per chunk, so that the
test decides, render by render, what a chunk does:

``NONE``   compute as usual;
``HOLD``   announce the worker (a file ``held-<pid>``) and wait until the test calls
           :meth:`Faults.release`: the worker is busy mid-render for as long as the
           test needs (``HOLD_S`` only guards against a hang, and is recorded when it
           runs out);
``ERROR``  raise a :class:`QNetError` (what a worker reports for bad input);
``CRASH``  raise a ``RuntimeError`` (a bug in a worker).

Only lock-free shared values and files are used: a worker killed mid-hold must not
leave a lock held (a killed waiter of ``multiprocessing.Event`` makes ``set()``
block for ever).
"""
import importlib
import os
import sys
import threading
import time

NONE, HOLD, ERROR, CRASH = range(4)
ERROR_TEXT = "The density grid of the test volume is broken; re-bake it."
CRASH_TEXT = "boom"
HOLD_S = 60.0


class Faults:
    def __init__(self, start_method, folder):
        import multiprocessing

        ctx = multiprocessing.get_context(start_method)
        self.start_method = start_method
        self.mode = ctx.RawValue("i", NONE)
        self.released = ctx.RawValue("b", 0)
        self.expired = ctx.RawValue("i", 0)          # holds that ran out (HOLD_S) instead of being released
        self.folder = str(folder)
        os.makedirs(self.folder, exist_ok=True)

    def pool_options(self):
        """The ``pool.render`` / ``RenderPool`` options that install these faults in the workers."""
        return dict(start_method=self.start_method, worker_init=install,
                    worker_init_args=(self.mode, self.released, self.expired, self.folder))

    def arm(self, mode):
        """What the chunks of the next render do."""
        for name in os.listdir(self.folder):
            os.remove(os.path.join(self.folder, name))
        self.released.value = 0
        self.mode.value = mode

    def release(self):
        self.released.value = 1

    def held(self):
        """Process ids of the workers holding now (or that held since :meth:`arm`)."""
        return sorted(int(n.split("-")[1]) for n in os.listdir(self.folder) if n.startswith("held-"))

    def wait_held(self, timeout=60.0):
        """The pid of a held worker, once there is one (the timeout guards against a hang)."""
        end = time.monotonic() + timeout
        while not self.held():
            assert time.monotonic() < end, "no render worker started a chunk"
            time.sleep(0.005)
        return self.held()[0]


def install(mode, released, expired, folder):
    """worker_init: wrap ``rays_for_pixels`` in the copy of the core whose pool runs this worker
    (top-level ``qnet_addon`` when spawned; every loaded copy when forked from a process that
    also has the extension's)."""
    for name in [n for n in sys.modules if n.endswith("qnet_addon.pool")]:
        package = name[:-len("pool")]
        cls = importlib.import_module(package + "io.camera").CameraSpec
        qnet_error = importlib.import_module(package + "errors").QNetError
        cls.rays_for_pixels = _faulty(cls.rays_for_pixels, qnet_error, mode, released, expired, folder)


def _faulty(real, qnet_error, mode, released, expired, folder):
    def rays_for_pixels(self, *args, **kwargs):
        m = mode.value
        if m == HOLD and not released.value:
            tmp = os.path.join(folder, f".held-{os.getpid()}")
            with open(tmp, "w") as fh:
                fh.write(str(os.getpid()))
            os.replace(tmp, os.path.join(folder, f"held-{os.getpid()}"))
            end = time.monotonic() + HOLD_S
            while not released.value:
                if time.monotonic() > end:
                    expired.value += 1
                    break
                time.sleep(0.005)
        elif m == ERROR:
            raise qnet_error(ERROR_TEXT)
        elif m == CRASH:
            raise RuntimeError(CRASH_TEXT)
        return real(self, *args, **kwargs)

    return rays_for_pixels


def kill_one_held(faults, sent, timeout=60.0):
    """A started thread that SIGKILLs the first held worker (its pid goes to ``sent``), waits
    until the pool has noticed (it reaped the process), then releases the others.

    The others are held until then, so a pool that waited for them before reporting the
    death would let their holds run out (``faults.expired``)."""
    import signal

    def run():
        pid = faults.wait_held(timeout)
        os.kill(pid, signal.SIGKILL)
        sent.append(pid)
        end = time.monotonic() + timeout
        while os.path.exists(f"/proc/{pid}") and time.monotonic() < end:
            time.sleep(0.005)
        faults.release()

    t = threading.Thread(target=run, name="kill-one-held", daemon=True)
    t.start()
    return t


class ReleasingCancel:
    """A cancel flag (``is_set``) that releases held workers the moment the pool sees it set:
    the render is still mid-way then, so the cancel provably took effect before the work ended."""

    def __init__(self, event, faults):
        self.event, self.faults = event, faults

    def set(self):
        self.event.set()

    def is_set(self):
        if self.event.is_set():
            self.faults.release()
            return True
        return False


def touch_pid(folder):
    """worker_init: leave a file named after this worker's pid in ``folder``."""
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, str(os.getpid())), "w"):
        pass


def fail_init(message):
    """worker_init that fails (a plug-in that cannot load)."""
    raise ValueError(message)
