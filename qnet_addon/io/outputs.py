"""The files one command writes: checked before the work starts, then written all or none.

::

    out = Outputs(inputs=[args.input])
    out.plan(args.output, "output", (".exr", ".npy"))      # refused now, before any work
    out.plan(args.preview, "preview", (".png",))           # ... also when it collides with the output
    ...                                                    # the work
    with out:                                              # nothing is left behind on an error
        out.stage(args.output, write_tau)                  # a temp file beside the target
        out.stage(args.preview, write_png)
        out.commit()                                       # every target replaced, or none

:meth:`Outputs.plan` refuses, with one sentence naming the path and the option: a wrong
extension, a directory, a parent that is a file, a folder that cannot be written (read-only
file system, permissions), a path planned twice (``-o same.npy --preview same.npy``), and an
output that is one of the command's inputs.  :meth:`Outputs.commit` moves each existing target
aside before it replaces it and puts them all back if any replacement fails, so the files that
were there before a failed command are byte for byte what they were.
"""
from __future__ import annotations

import errno
import os
import tempfile

from ..errors import OutputError


def temp_beside(path):
    """``(fd, name)`` of a new temp file in ``path``'s folder (made if missing), named like it:
    renamed onto ``path`` it replaces the file atomically.  Raises the OSError as it comes."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    return tempfile.mkstemp(prefix=".tmp-", suffix=os.path.splitext(path)[1], dir=directory)


def plain_permissions(name):
    """Give a temp file the permissions a plain ``open()`` would (mkstemp makes it private, 0600)."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(name, 0o666 & ~umask)


def _remove_quietly(paths):
    """Remove each file of ``paths`` that can be removed (clean-up: a failure here changes nothing)."""
    for path in paths:
        try:
            os.unlink(path)
        except OSError:
            pass


def _key(path):
    return os.path.normcase(os.path.realpath(os.path.abspath(path)))


def _reason(exc):
    return exc.strerror or type(exc).__name__


def _probe(directory):
    """Create and remove a temp file in ``directory``: the one test that a write there works
    (permissions, a read-only file system, a full inode table...)."""
    fd, tmp = tempfile.mkstemp(prefix=".qnet-probe-", dir=directory)
    os.close(fd)
    os.unlink(tmp)


def check_writable(path, role="output"):
    """One sentence (:class:`OutputError`) unless a file can be written at ``path``."""
    if not isinstance(path, (str, os.PathLike)) or not os.fspath(path):
        raise OutputError(f"The {role} path is {path!r}; give a file name.")
    path = os.fspath(path)
    if os.path.isdir(path):
        raise OutputError(f"The {role} {path!r} is a directory; give a file name (e.g. {os.path.join(path, 'out')}"
                          f"{os.path.splitext(path)[1] or ''}).")
    if os.path.lexists(path) and not os.path.isfile(path):
        raise OutputError(f"The {role} {path!r} exists and is not a regular file; give another file name.")
    parent = os.path.dirname(os.path.abspath(path))
    ancestor = parent
    while not os.path.exists(ancestor):
        up = os.path.dirname(ancestor)
        if up == ancestor:
            break
        ancestor = up
    if not os.path.isdir(ancestor):
        raise OutputError(f"The {role} {path!r} cannot be written: {ancestor!r} is a file, not a folder; "
                          "pick another path.")
    try:
        _probe(ancestor)
    except OSError as exc:
        where = "its folder" if ancestor == parent else f"{ancestor!r}, where its folder would be made"
        hint = "on a writable file system" if exc.errno == errno.EROFS else "in a folder you can write to"
        raise OutputError(f"The {role} {path!r} cannot be written ({_reason(exc)} in {where}); give a path "
                          f"{hint}.") from None
    return path


class Outputs:
    """Output paths of one command (see the module docstring)."""

    def __init__(self, inputs=()):
        self._inputs = {}
        for role, p in (inputs.items() if isinstance(inputs, dict) else (("input", p) for p in inputs)):
            if isinstance(p, (str, os.PathLike)) and os.fspath(p):
                self._inputs[_key(p)] = (role, os.fspath(p))
        self._planned = {}          # key -> (role, path)
        self._staged = []           # (tmp, path)

    # ------------------------------------------------------------------ plan
    def plan(self, path, role, extensions=None):
        """Check ``path`` (the ``role`` option, e.g. "--preview") now; return it."""
        if not isinstance(path, (str, os.PathLike)) or not os.fspath(path):
            raise OutputError(f"The {role} path is {path!r}; give a file name.")
        path = os.fspath(path)
        key = _key(path)
        if key in self._planned:
            other, other_path = self._planned[key]
            raise OutputError(f"The {role} {path!r} is the same file as the {other} {other_path!r}; give "
                              "each output its own file name.")
        if key in self._inputs:
            other, other_path = self._inputs[key]
            raise OutputError(f"The {role} {path!r} is the {other} {other_path!r}; writing it would destroy the "
                              "input, so give another file name.")
        if extensions:
            ext = os.path.splitext(path)[1].lower()
            if ext not in extensions:
                raise OutputError(f"The {role} {path!r} must end in {' or '.join(extensions)}, which is the "
                                  f"format it is written in.")
        check_writable(path, role)
        self._planned[key] = (role, path)
        return path

    @property
    def paths(self):
        return [p for _, p in self._planned.values()]

    # ----------------------------------------------------------------- write
    def stage(self, path, write):
        """Write ``path``'s new content with ``write(file)`` (or bytes) into a temp file beside it."""
        path = os.fspath(path)
        role = self._planned.get(_key(path), ("output", path))[0]
        try:
            fd, tmp = temp_beside(path)
        except OSError as exc:
            raise OutputError(f"The {role} {path!r} cannot be written ({_reason(exc)}); nothing was written, "
                              "give a path in a folder you can write to.") from None
        self._staged.append((tmp, path))
        try:
            with os.fdopen(fd, "wb") as f:
                if isinstance(write, (bytes, bytearray, memoryview)):
                    f.write(write)
                else:
                    write(f)
            plain_permissions(tmp)
        except OSError as exc:
            raise OutputError(f"Writing the {role} {path!r} failed ({_reason(exc)}); nothing was written.") \
                from None

    def commit(self):
        """Replace every staged target, or (on any failure) none: the old files stay as they were."""
        moved = []        # (backup, path) of targets moved aside
        done = []         # paths replaced
        try:
            for tmp, path in self._staged:
                if os.path.lexists(path):
                    fd, backup = tempfile.mkstemp(prefix=".old-", dir=os.path.dirname(os.path.abspath(path)))
                    os.close(fd)
                    os.replace(path, backup)
                    moved.append((backup, path))
                os.replace(tmp, path)
                done.append(path)
        except OSError as exc:
            _remove_quietly(done)
            for backup, path in moved:
                try:
                    os.replace(backup, path)
                except OSError:
                    pass
            failed = next((p for t, p in self._staged if p not in done), "?")
            self.discard()
            raise OutputError(f"Writing {failed!r} failed ({_reason(exc)}); no output was changed.") from None
        _remove_quietly(backup for backup, _ in moved)
        self._staged = []

    def discard(self):
        """Remove every staged temp file (the targets are untouched)."""
        _remove_quietly(tmp for tmp, _ in self._staged)
        self._staged = []

    def __enter__(self):
        return self

    def __exit__(self, kind, exc, tb):
        self.discard()
        return False


def save_elsewhere(data, path, role="model"):
    """Write ``data`` (bytes) beside ``path``, else in the temp folder, under a new name; that name.

    For results that took long to make (a fit) whose own path failed at the end."""
    stem, ext = os.path.splitext(os.path.basename(os.fspath(path)))
    for directory in (os.path.dirname(os.path.abspath(path)), tempfile.gettempdir(), os.getcwd()):
        try:
            fd, tmp = tempfile.mkstemp(prefix=f"{stem}.recovered-", suffix=ext or ".npz", dir=directory)
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            return tmp
        except OSError:
            continue
    return None
