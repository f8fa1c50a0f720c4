"""Background jobs: heavy work off Blender's main thread, results collected on it.

bpy-free.  A :class:`BackgroundJob` runs ``target(progress, cancel)`` in a
daemon thread; ``progress(dict)`` and the final result or exception go into a
queue that the main thread drains with :meth:`BackgroundJob.poll` (from a
modal operator's timer, or a ``bpy.app.timers`` callback).  Nothing in the
thread touches bpy: the operator collects plain data (dicts, arrays) before
starting the job and writes the result into Blender data after ``poll``
reports it finished.

Every job is kept in a module-level registry until it has finished and been
collected, so ``cancel_all`` (called from ``unregister``) can stop and join
whatever is still running: disabling the extension leaves no thread behind.
"""
from __future__ import annotations

import queue
import threading
import time

from .errors import JobCancelled, is_cancel  # noqa: F401  (JobCancelled: what job targets raise)

RUNNING, DONE, CANCELLED, FAILED = "RUNNING", "DONE", "CANCELLED", "FAILED"

_JOBS = []
_LOCK = threading.Lock()




class BackgroundJob:
    """One piece of work in a daemon thread, observed from the main thread.

    ``kind`` is a short label ("fit", "render", "turntable") for the panel;
    ``target(progress, cancel)`` does the work and returns its result;
    ``progress`` takes a dict (merged into :attr:`progress`); ``cancel`` is a
    ``threading.Event`` the target polls (and passes to the core's ``cancel=``).
    """

    def __init__(self, kind, target, label=""):
        self.kind = kind
        self.label = label or kind
        self.cancel_event = threading.Event()
        self.state = RUNNING
        self.result = None
        self.error = None
        self.progress = {}
        self.started = time.perf_counter()
        self.finished = None
        self._target = target
        self._queue = queue.Queue()
        self._thread = threading.Thread(target=self._run, name=f"qnet-{kind}", daemon=True)

    # ------------------------------------------------------------ thread side
    def _report(self, info):
        self._queue.put(("progress", dict(info)))

    def _run(self):
        try:
            result = self._target(self._report, self.cancel_event)
        except BaseException as exc:  # noqa: BLE001 -- everything goes back to the main thread
            kind = "cancelled" if (is_cancel(exc) or self.cancel_event.is_set()) else "error"
            self._queue.put((kind, exc))
        else:
            # A target that returns despite a cancel request returns what it finished (a turntable's views).
            self._queue.put(("done", result))

    # -------------------------------------------------------------- main side
    def start(self):
        with _LOCK:
            _JOBS.append(self)
        self._thread.start()
        return self

    def cancel(self):
        self.cancel_event.set()

    @property
    def running(self):
        return self.state == RUNNING

    def poll(self):
        """Drain the queue (never blocks); return the state."""
        while True:
            try:
                kind, payload = self._queue.get_nowait()
            except queue.Empty:
                break
            if kind == "progress":
                self.progress.update(payload)
            elif kind == "done":
                self.result, self.state = payload, DONE
            elif kind == "cancelled":
                self.error, self.state = payload, CANCELLED
            else:
                self.error, self.state = payload, FAILED
        if self.state != RUNNING:
            if self.finished is None:
                self.finished = time.perf_counter()
            self._thread.join(timeout=1.0)
            with _LOCK:
                if self in _JOBS:
                    _JOBS.remove(self)
        return self.state

    def wait(self, timeout=None, interval=0.02):
        """Poll until finished (used by synchronous/batch callers and tests)."""
        end = None if timeout is None else time.perf_counter() + timeout
        while self.poll() == RUNNING:
            if end is not None and time.perf_counter() > end:
                break
            time.sleep(interval)
        return self.state

    def fraction(self):
        p = self.progress
        if "fraction" in p:
            return max(0.0, min(1.0, float(p["fraction"])))
        el, eta = p.get("elapsed"), p.get("eta")
        try:
            if el is not None and eta is not None and el + eta > 0:
                return max(0.0, min(1.0, float(el) / float(el + eta)))
        except (TypeError, ValueError):
            pass
        return 0.0

    def join(self, timeout=None):
        self._thread.join(timeout)
        return not self._thread.is_alive()


def run_sync(kind, target):
    """Run ``target(progress, cancel)`` on this thread (batch mode); return its result."""
    return target(lambda info: None, threading.Event())


def active(kind=None):
    """The running job (of ``kind``), or None.  Polls, so a job nobody watches any more
    (its modal operator went away with a file load) does not look busy forever."""
    for job in all_jobs():
        if job.poll() == RUNNING and (kind is None or job.kind == kind):
            return job
    return None


def all_jobs():
    with _LOCK:
        return list(_JOBS)


def cancel_all(timeout=10.0):
    """Cancel every job and join its thread (``unregister``)."""
    jobs = all_jobs()
    for job in jobs:
        job.cancel()
    end = time.perf_counter() + timeout
    for job in jobs:
        job.join(max(0.0, end - time.perf_counter()))
        job.poll()
    with _LOCK:
        _JOBS.clear()
