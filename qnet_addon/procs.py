"""One way to run a core module in a child Python process: the fit worker and the .blend reader use it.

A child keeps heavy or fragile work out of the caller's process: a fit (and the
multi-second ``import torch``) never holds Blender's GIL, and a bpy process that
aborts at exit cannot take the CLI down.  The render pool starts its workers
with :mod:`multiprocessing` (they share memory), but takes the interpreter
(:func:`python_executable`), the import path (:data:`CORE_PARENT`), the
cancel rule (:func:`errors.cancel_test`) and the error words
(:func:`errors.report`, :func:`errors.from_name`, :func:`errors.worker_died`)
from the same places.

Parent: :func:`run` starts ``python -m MODULE`` with the interpreter that can
run workers (Blender's bundled Python when ``sys.executable`` is the Blender
binary), ``CORE_PARENT`` first on the import path, so the child imports the
core as top-level ``qnet_addon`` (never the extension package, whose
``__init__`` imports bpy), and this process's import folders plus
:data:`EXTRA_PATHS` (where PyTorch was installed) after the child's own.

Child: the module calls :func:`serve` with its ``work(request, progress,
cancel)`` function.

The protocol is JSON lines, both ways:

* parent to child, on stdin: first ``{"request": ..., "orphan_cleanup": PATH or null}``,
  later possibly a line ``cancel``.  Stdin closing (end of file) means the
  parent went away: the child cancels its work, removes ``orphan_cleanup`` and
  leaves, after ``grace`` seconds at the latest.
* child to parent, on stdout: ``{"progress": {...}}`` any number of times, then
  ``{"done": RESULT}`` or ``{"error": SENTENCE, "type": CLASS NAME}``.  Whatever
  else the child prints (Python or C code) goes to its stderr, so that nothing
  but protocol lines reaches the parent's reader; the parent keeps the last
  lines of stderr for the sentence of a child that dies.

The parent always reaps the child, on success, error, cancel (a ``cancel``
line, then a kill after ``grace`` seconds), timeout (a kill) and when the
calling thread is interrupted (a kill): no orphans, no zombies.
"""
from __future__ import annotations

import collections
import contextlib
import json
import os
import queue
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import traceback

from .errors import JobCancelled, QNetError, WorkerTimedOut, cancel_test, from_name, is_cancel, report, worker_died

__all__ = ["run", "serve", "job_dir", "python_executable", "child_env", "CORE_PARENT", "EXTRA_PATHS",
           "CANCEL_GRACE_S"]

#: The folder that holds the core package ``qnet_addon`` (the repository, or the installed extension).
CORE_PARENT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: Folders a child may import from besides the core's parent and this process's ``sys.path``.
EXTRA_PATHS = []
#: How long a cancelled (or orphaned) child gets to stop on its own before it is killed (or leaves).
CANCEL_GRACE_S = 10.0
_PATH_ENV = "QNET_EXTRA_PATH"
_POLL_S = 0.05
_STDERR_LINES = 40


# --------------------------------------------------------------------------
# Interpreter and import path
# --------------------------------------------------------------------------

def python_executable():
    """The Python interpreter that runs children: ``sys.executable``, unless that is the
    Blender binary itself (older releases), then the Python bundled with Blender."""
    exe = sys.executable or ""
    if exe and "blender" not in os.path.basename(exe).lower():
        return exe
    ver = f"{sys.version_info[0]}.{sys.version_info[1]}"
    for cand in (os.path.join(sys.prefix, "bin", f"python{ver}"), os.path.join(sys.prefix, "bin", "python3"),
                 os.path.join(sys.prefix, "bin", "python.exe"), os.path.join(sys.prefix, "python.exe")):
        if os.path.isfile(cand):
            return cand
    raise QNetError("Cannot find a Python interpreter to run worker processes with (Blender's bundled Python "
                    "is missing); reinstall Blender.")


def _import_paths():
    seen, out = {CORE_PARENT}, []
    for p in list(EXTRA_PATHS) + list(sys.path):
        if p and p not in seen and os.path.isdir(p):
            seen.add(p)
            out.append(p)
    return out


def child_env(extra=None):
    """The environment of a child: the core's parent first on ``PYTHONPATH``, this process's
    import folders for the child to append (:func:`serve`), UTF-8 pipes, no start-up script."""
    env = dict(os.environ)
    env.pop("PYTHONSTARTUP", None)
    env["PYTHONPATH"] = os.pathsep.join([CORE_PARENT] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env[_PATH_ENV] = os.pathsep.join(_import_paths())
    env["PYTHONIOENCODING"] = "utf-8"
    env.update(extra or {})
    return env


# --------------------------------------------------------------------------
# Job folders
# --------------------------------------------------------------------------

_LOCKS = {}          # job folder -> the fd holding its lock


@contextlib.contextmanager
def job_dir(prefix):
    """A fresh folder ``<tmp>/<prefix>...`` for one child's files, removed afterwards.

    Its lock is held while this process, or a child that :func:`run` started on
    it (which inherits the lock), is alive.  Making one first removes the
    folders of this prefix whose lock nobody holds: what a parent killed with
    SIGKILL left behind when its child had gone too (a child that outlives its
    parent removes its folder itself).  Locks need ``fcntl``; elsewhere only the
    child's own clean-up applies."""
    _sweep(prefix)
    path = tempfile.mkdtemp(prefix=f"{prefix}{os.getpid()}_")
    fd = _lock(path, create=True)
    if fd is not None:
        _LOCKS[path] = fd
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)
        _LOCKS.pop(path, None)
        if fd is not None:
            os.close(fd)


def _lock(path, create):
    """An fd holding the lock of job folder ``path``; None without ``fcntl``, or (not
    ``create``) when it has no lock file or someone alive holds it."""
    try:
        import fcntl
    except ImportError:
        return None
    try:
        fd = os.open(os.path.join(path, ".lock"), os.O_RDWR | (os.O_CREAT if create else 0), 0o600)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | (0 if create else fcntl.LOCK_NB))
    except OSError:
        os.close(fd)
        return None
    return fd


def _sweep(prefix):
    root = tempfile.gettempdir()
    try:
        names = [n for n in os.listdir(root) if n.startswith(prefix)]
    except OSError:
        return
    for name in names:
        path = os.path.join(root, name)
        fd = _lock(path, create=False) if os.path.isdir(path) else None
        if fd is not None:                  # nobody alive holds it: its owners are gone
            try:
                shutil.rmtree(path, ignore_errors=True)
            finally:
                os.close(fd)


# --------------------------------------------------------------------------
# Parent side
# --------------------------------------------------------------------------

def _send(proc, line):
    try:
        proc.stdin.write(line + "\n")
        proc.stdin.flush()
    except (OSError, ValueError):        # the child has gone; its exit code tells why
        pass


def _read_messages(stream, put):
    try:
        for line in stream:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            if isinstance(msg, dict):
                put(msg)
    except (OSError, ValueError):
        pass
    finally:
        put(None)


def _read_tail(stream, tail):
    with contextlib.suppress(OSError, ValueError):
        for line in stream:
            if line.strip():
                tail.append(line.strip())


def _reap(proc):
    """Kill ``proc`` if it still runs, wait for it and close its pipes."""
    if proc.poll() is None:
        with contextlib.suppress(OSError):
            proc.kill()
    proc.wait()
    for stream in (proc.stdin, proc.stdout, proc.stderr):
        with contextlib.suppress(OSError, ValueError):
            stream.close()


def run(module, request, what, advice, progress=None, cancel=None, timeout=None, grace=CANCEL_GRACE_S,
        job=None, env=None, python=None):
    """Run ``python -m module`` on ``request`` (JSON-able) and return the result it sends.

    what : the child in words, the subject of its sentences ("The fit worker").
    advice : what to do when it dies or times out ("fit again, with ...").
    progress : ``progress(dict)``, called on this thread for each progress line.
    cancel : None, a ``threading.Event`` or a callable (:func:`errors.cancel_test`);
        when set, a ``cancel`` line goes to the child, which is killed if it has
        not ended ``grace`` seconds later.
    timeout : seconds until the child is killed (None: no limit).
    job : a folder from :func:`job_dir`: the child shares its lock and removes it
        if this process goes away.
    env : extra environment variables.
    python : the interpreter to run the child with (None: :func:`python_executable`), such as a
        Python environment that has PyTorch for the fit worker.

    Raises the error the child reported, as the same :class:`QNetError` subclass
    (:func:`errors.from_name`); a :class:`Cancelled` when cancelled before a result;
    :class:`WorkerTimedOut`; :class:`WorkerDied` when the child ended without a result.
    """
    is_cancelled = cancel_test(cancel)
    flags = ["-P"] if sys.version_info >= (3, 11) else []     # no working folder on the child's path
    proc = subprocess.Popen([python or python_executable(), *flags, "-m", module], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=child_env(env), text=True,
                            encoding="utf-8", errors="replace", bufsize=1,
                            pass_fds=(_LOCKS[job],) if job in _LOCKS else ())
    messages = queue.Queue()
    tail = collections.deque(maxlen=_STDERR_LINES)
    readers = [threading.Thread(target=_read_messages, args=(proc.stdout, messages.put), daemon=True,
                                name="qnet-proc-out"),
               threading.Thread(target=_read_tail, args=(proc.stderr, tail), daemon=True, name="qnet-proc-err")]
    done = error = None
    cancel_at = None
    timed_out = False
    deadline = None if timeout is None else time.monotonic() + float(timeout)
    try:
        for r in readers:
            r.start()
        _send(proc, json.dumps({"request": request, "orphan_cleanup": job}))
        while True:
            if cancel_at is None and is_cancelled():
                cancel_at = time.monotonic()
                _send(proc, "cancel")
            now = time.monotonic()
            if proc.poll() is None and ((cancel_at is not None and now - cancel_at > grace)
                                        or (deadline is not None and now > deadline)):
                timed_out = cancel_at is None
                proc.kill()
            try:
                msg = messages.get(timeout=_POLL_S)
            except queue.Empty:
                continue
            if msg is None:                   # stdout closed: the child is leaving
                break
            if "progress" in msg:
                if progress is not None:
                    progress(msg["progress"])
            elif "done" in msg:
                done = msg
            elif "error" in msg:
                error = msg
        try:
            code = proc.wait(grace)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
    finally:
        _reap(proc)
        for r in readers:
            if r.ident is not None:
                r.join(5.0)
    if done is not None:
        return done["done"]
    exc = from_name(error.get("type"), str(error.get("error"))) if error is not None else None
    if cancel_at is not None and (exc is None or not is_cancel(exc)):
        exc = JobCancelled(f"{what} was cancelled; nothing was returned.")
    if exc is not None:
        raise exc
    if timed_out:
        raise WorkerTimedOut(f"{what} took longer than {float(timeout):g} s and was stopped; {advice}.")
    raise worker_died(what, code, advice, detail=tail[-1] if (tail and code > 0) else "")


# --------------------------------------------------------------------------
# Child side
# --------------------------------------------------------------------------

def _jsonable(obj):
    """numpy scalars and arrays as Python values; anything else as text."""
    tolist = getattr(obj, "tolist", None)
    return tolist() if callable(tolist) else str(obj)


def serve(work, what, memory_advice, grace=CANCEL_GRACE_S):
    """The child's side of :func:`run`: ``work(request, progress, cancel)`` and its result, then exit.

    ``progress(dict)`` sends a progress line; ``cancel`` is a ``threading.Event``
    set by a ``cancel`` line or by stdin closing.  The return value (JSON-able)
    goes back as ``done``; an exception as ``error`` (:func:`errors.report`, with
    ``what`` and ``memory_advice``).  Leaves with ``os._exit`` (no interpreter
    shutdown, which bpy can turn into an abort); never returns."""
    out = os.fdopen(os.dup(1), "w", encoding="utf-8")
    os.dup2(2, 1)                        # anything else printed goes to stderr
    for p in os.environ.get(_PATH_ENV, "").split(os.pathsep):
        if p and p not in sys.path:
            sys.path.append(p)
    lock = threading.Lock()

    def emit(obj):
        with lock:
            with contextlib.suppress(OSError, ValueError):    # the parent went away
                out.write(json.dumps(obj, default=_jsonable) + "\n")
                out.flush()

    cancel, orphaned, finished = threading.Event(), threading.Event(), threading.Event()
    cleanup = None
    code = 1
    try:
        first = sys.stdin.readline()
        if not first:
            orphaned.set()
            raise JobCancelled(f"{what} got no request; its parent went away.")
        envelope = json.loads(first)
        cleanup = envelope.get("orphan_cleanup")
        threading.Thread(target=_watch_stdin, args=(cancel, orphaned, finished, cleanup, grace), daemon=True,
                         name="qnet-proc-stdin").start()
        result = work(envelope.get("request"), lambda info: emit({"progress": info}), cancel)
        emit({"done": result})
        code = 0
    except BaseException as exc:  # noqa: BLE001 -- every failure goes back to the parent as one line
        if not isinstance(exc, QNetError):
            traceback.print_exc()        # for whoever reads the child's stderr
        kind, sentence = report(exc, what, memory_advice)
        emit({"error": sentence, "type": kind})
    finally:
        finished.set()
        if orphaned.is_set() and cleanup:
            shutil.rmtree(cleanup, ignore_errors=True)
        for stream in (out, sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        os._exit(code)


def _watch_stdin(cancel, orphaned, finished, cleanup, grace):
    """Set ``cancel`` on a ``cancel`` line; on end of file (the parent went away) also
    ``orphaned``, and leave after ``grace`` seconds if the work has not stopped by then."""
    with contextlib.suppress(OSError, ValueError):
        for line in sys.stdin:
            if line.strip() == "cancel":
                cancel.set()
    orphaned.set()
    cancel.set()
    if not finished.wait(grace):
        if cleanup:
            shutil.rmtree(cleanup, ignore_errors=True)
        os._exit(1)
