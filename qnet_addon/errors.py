"""Every exception the core raises.  Each message is one sentence a user can act on.

``QNetError`` is a ``ValueError`` (bad input is what most of them are about).
Everything a caller can stop early derives from :class:`Cancelled`, so a cancel
check is one ``isinstance`` test, whatever was cancelled, and every ``cancel=``
argument (an event or a callable) is read through :func:`cancel_test`.  Worker
processes that end without a result raise :class:`WorkerDied` (:func:`worker_died`
words it); errors a worker reports come back as the same class by name
(:func:`from_name`).
"""


class QNetError(ValueError):
    """Base class: the message names the problem and what to do about it."""


class VolumeError(QNetError):
    """A volume, cache or grid that cannot be used."""


class CacheError(VolumeError):
    """A smoke domain cache that is missing, of the wrong format, or incomplete."""


class CameraError(QNetError):
    """A camera description that cannot be used; the message says what to fix."""


class CameraInside(CameraError):
    """The camera sits inside the smoke volume's bounds (the message names the CLI's and the API's way
    round it; the operators, which have none, say their own sentence)."""


class ProxyError(QNetError):
    """A proxy file or proxy object that cannot be used."""


class FitError(QNetError):
    """A volume or a setting that cannot be fitted."""


class OutputError(QNetError):
    """An output path that cannot be written (a directory, a read-only folder, a clash with another
    output or an input); nothing was written."""


class Cancelled(QNetError):
    """The caller asked to stop; nothing half-finished was returned or written."""


class FitCancelled(Cancelled):
    """The fit was cancelled by the caller."""


class RenderCancelled(Cancelled):
    """The render was cancelled by the caller; no image was produced."""


class JobCancelled(Cancelled):
    """A background job (fit, render, turntable, installation) was cancelled."""


class WorkerDied(QNetError):
    """A worker process (render, fit or .blend reader) ended without a result:
    killed, crashed or out of memory."""


class WorkerTimedOut(QNetError):
    """A worker process ran past its time limit and was stopped."""


def is_cancel(exc) -> bool:
    """Whether ``exc`` means "stopped because the caller asked": one rule for every caller."""
    return isinstance(exc, Cancelled)


def cancel_test(cancel):
    """``cancel`` as a function of no arguments that says whether to stop.

    ``cancel`` is None (never), anything with ``is_set()`` (a ``threading.Event``)
    or a callable returning true to stop: the one reading of every ``cancel=``."""
    if cancel is None:
        return lambda: False
    if callable(getattr(cancel, "is_set", None)):
        return lambda: bool(cancel.is_set())
    if callable(cancel):
        return lambda: bool(cancel())
    raise QNetError(f"cancel is a {type(cancel).__name__}; pass a callable or a threading.Event.")


def worker_died(what, code, advice, detail=""):
    """The :class:`WorkerDied` of a process that ended without a result, as one sentence:
    ``what`` died (its exit code, and ``detail``, e.g. its last line of stderr); ``advice``."""
    detail = " ".join(str(detail).split())[:200]
    return WorkerDied(f"{what} died (exit code {code}{': ' + detail if detail else ''}); {advice}.")


def report(exc, what, memory_advice):
    """What a worker sends back for ``exc``: (class name, one sentence), read by :func:`from_name`.

    A :class:`QNetError` keeps its class and sentence; running out of memory says
    ``memory_advice``; anything else is a bug in ``what`` (e.g. "The fit worker"),
    named by its type and first line; an interrupt is a cancel."""
    if isinstance(exc, QNetError):
        return type(exc).__name__, str(exc)
    if isinstance(exc, MemoryError):
        return "QNetError", f"{what} ran out of memory; {memory_advice}."
    if not isinstance(exc, Exception):          # KeyboardInterrupt, SystemExit
        return "JobCancelled", f"{what} was interrupted ({type(exc).__name__}); nothing was returned."
    return "QNetError", f"{what} failed ({describe(exc)}); please report this as a bug."


def describe(exc) -> str:
    """An unexpected exception in a few words: its type and the first line of its message."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{type(exc).__name__}{': ' + text if text else ''}"


def from_name(kind, message):
    """The exception a worker reported as (class name, sentence): that class of this module
    when it is a :class:`QNetError`, else :class:`QNetError`."""
    cls = globals().get(kind)
    if not (isinstance(cls, type) and issubclass(cls, QNetError)):
        cls = QNetError
    return cls(message)
