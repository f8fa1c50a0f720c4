"""Exceptions whose message is one sentence a user can act on."""


class QNetError(ValueError):
    """Base class: the message names the problem and what to do about it."""


class VolumeError(QNetError):
    """A volume, cache or grid that cannot be used."""


class CacheError(VolumeError):
    """A smoke domain cache that is missing, of the wrong format, or incomplete."""
