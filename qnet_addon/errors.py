"""Every exception the core raises.  Each message is one sentence a user can act on.

``QNetError`` is a ``ValueError`` (bad input is what most of them are about).
Everything a caller can stop early derives from :class:`Cancelled`, so a cancel
check is one ``isinstance`` test, whatever was cancelled.  Worker processes
that end without a result raise :class:`WorkerDied`.
"""


class QNetError(ValueError):
    """Base class: the message names the problem and what to do about it."""


class VolumeError(QNetError):
    """A volume, cache or grid that cannot be used."""


class CacheError(VolumeError):
    """A smoke domain cache that is missing, of the wrong format, or incomplete."""


class CameraError(QNetError):
    """A camera description that cannot be used; the message says what to fix."""


class ProxyError(QNetError):
    """A proxy file or proxy object that cannot be used."""


class FitError(QNetError):
    """A volume or a setting that cannot be fitted."""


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


def is_cancel(exc) -> bool:
    """Whether ``exc`` means "stopped because the caller asked": one rule for every caller."""
    return isinstance(exc, Cancelled)
