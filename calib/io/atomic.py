"""Atomic outputs: a file or a run directory appears whole or not at all.

A file is written to a temporary name in its own folder (same file system, so the rename is atomic), flushed,
fsynced and ``os.replace``-d onto its name; an interrupt, a full disk or any error leaves the previous file or
nothing. A run directory is written as ``DIR.partial`` and renamed to ``DIR`` at the end; on an error or Ctrl-C the
partial is removed (a ``kill -9`` can leave it, clearly named, and the next run removes it).

Every OSError met while writing (read-only file system, permission, full disk, a directory where a file is wanted
or the reverse) becomes one :class:`~calib.errors.OutputError` naming the path the user gave.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import secrets
import shutil
import signal
import stat
import threading
from pathlib import Path
from typing import IO, Any, Callable, Iterator

from calib.errors import OutputError

log = logging.getLogger(__name__)

_REASONS = {
    errno.EROFS: "read-only file system",
    errno.EACCES: "permission denied",
    errno.EPERM: "permission denied",
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EISDIR: "is a directory (a file is expected)",
    errno.ENOTDIR: "a part of the path is a file, not a directory",
    errno.ENOENT: "no such directory",
    errno.EFBIG: "file too large",
    errno.ENAMETOOLONG: "file name too long",
}


def output_error(exc: OSError, path: str | Path) -> OutputError:
    """The one-line error for ``exc``, met while writing ``path``."""
    reason = _REASONS.get(exc.errno or 0) or (exc.strerror or str(exc)).lower()
    return OutputError(f"cannot write: {reason}", path=path)


@contextlib.contextmanager
def output_errors(path: str | Path) -> Iterator[None]:
    """Inside the block, an OSError is an :class:`OutputError` naming ``path``."""
    try:
        yield
    except OSError as exc:
        raise output_error(exc, path) from exc


def make_dirs(path: str | Path, *, shown: str | Path | None = None) -> Path:
    """``mkdir -p`` whose failure is one :class:`OutputError` line naming ``shown`` (default ``path``): the output
    the folder is made for."""
    p = Path(path)
    name = p if shown is None else shown
    if p.exists() and not p.is_dir():
        if shown is None:
            raise OutputError("exists and is not a directory", path=p)
        raise output_error(OSError(errno.ENOTDIR, "not a directory"), shown)
    with output_errors(name):
        try:
            p.mkdir(parents=True, exist_ok=True)
        except FileExistsError as exc:  # a file where a folder of the path should be
            raise NotADirectoryError(errno.ENOTDIR, "not a directory") from exc
    return p


@contextlib.contextmanager
def new_dirs(path: str | Path, *, shown: str | Path | None = None) -> Iterator[Path]:
    """:func:`make_dirs` for the block's outputs; the folders it made are removed again (if still empty) when the
    block fails, so a failed command leaves nothing behind."""
    p = Path(path)
    missing = []
    q = p
    while not q.exists() and q != q.parent:
        missing.append(q)  # deepest first
        q = q.parent
    make_dirs(p, shown=shown)
    try:
        yield p
    except BaseException:
        for m in missing:
            with contextlib.suppress(OSError):
                m.rmdir()
        raise


def _nearest_existing(p: Path) -> Path:
    q = p
    while not q.exists() and q != q.parent:
        q = q.parent
    return q


def _probe(folder: Path, shown: Path) -> None:
    """Create and remove an empty file in ``folder``: the cheapest honest test that it takes new files."""
    if not folder.is_dir():
        raise output_error(OSError(errno.ENOTDIR, "not a directory"), shown)
    with output_errors(shown):
        fd, name = _open_new(folder, ".oluc-probe")
        os.close(fd)
        os.unlink(name)


def check_output_file(path: str | Path) -> None:
    """Fail now, before any work, if ``path`` cannot become a file: it is a directory, a parent is a file, or the
    folder it would go into does not take new files (read-only, permission). Creates nothing."""
    text = os.fspath(path)
    p = Path(text)
    if text.endswith(os.sep) or p.is_dir():
        raise output_error(OSError(errno.EISDIR, "is a directory"), p)
    _probe(_nearest_existing(p.parent), p)


def check_output_dir(path: str | Path) -> None:
    """Fail now if ``path`` cannot become a directory (a file is there, or its folder takes no new entries)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError("exists and is not a directory", path=p)
    _probe(_nearest_existing(p), p)


def _open_new(folder: Path, stem: str) -> tuple[int, str]:
    """A new file in ``folder`` under a random hidden name, mode 0666 less the umask (as ``open`` would)."""
    for _ in range(100):
        name = os.path.join(folder, f"{stem}.{secrets.token_hex(4)}.tmp")
        try:
            return os.open(name, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666), name
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, "no free temporary name", str(folder))


def _fsync_dir(folder: Path) -> None:
    # The rename itself is only durable once the folder's entry is on disk; not every file system allows it.
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_file(path: str | Path, mode: str = "w", *, encoding: str | None = "utf-8",
                newline: str | None = None) -> Iterator[IO[Any]]:
    """Open ``path`` for writing (``mode`` "w" or "wb"); it takes the new content only when the block ends without
    an error. Parent folders are created. The block only writes to the file: an OSError in it is an output error."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_file writes whole files: mode 'w' or 'wb', not {mode!r}")
    p = Path(path)
    if p.is_dir():
        raise output_error(OSError(errno.EISDIR, "is a directory"), p)
    # Through a symlink, as open() would write: the link stays and its target gets the new content.
    real = Path(os.path.realpath(p)) if p.is_symlink() else p
    with new_dirs(real.parent, shown=p) as folder:
        with _temporary(folder, real, p, mode, encoding, newline) as fh:
            yield fh


@contextlib.contextmanager
def _temporary(folder: Path, real: Path, p: Path, mode: str, encoding: str | None,
               newline: str | None) -> Iterator[IO[Any]]:
    """Write a temporary file in ``folder``, then rename it onto ``real``; errors name ``p`` (the user's path)."""
    with output_errors(p):
        fd, tmp = _open_new(folder, f".{real.name}")
        with contextlib.suppress(FileNotFoundError):
            os.chmod(tmp, stat.S_IMODE(os.stat(real).st_mode))  # an existing file keeps its mode, as with open()
    try:
        with output_errors(p):
            fh = os.fdopen(fd, mode, encoding=None if "b" in mode else encoding,
                           newline=None if "b" in mode else newline)
        # An OSError inside the block is the block's writing to ``fh`` failing (a full disk, mostly).
        with output_errors(p), fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        with output_errors(p):
            os.replace(tmp, real)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(folder)


def write_text_atomic(path: str | Path, text: str, *, encoding: str = "utf-8") -> None:
    with atomic_file(path, "w", encoding=encoding, newline="") as fh:
        fh.write(text)


@contextlib.contextmanager
def _sigint_deferred() -> Iterator[None]:
    """Ctrl-C and SIGTERM wait until the block is done (a rename pair or a clean-up must not be cut in half), then
    the signal's own handler runs (raising KeyboardInterrupt for Ctrl-C)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got: list[signal.Signals] = []
    before = {sig: signal.signal(sig, lambda signum, frame: got.append(signal.Signals(signum)))
              for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)
    if not got:
        return
    sig = got[0]
    handler = before[sig]
    if handler is signal.SIG_IGN:
        return
    if callable(handler):
        handler(sig, None)
    if sig == signal.SIGINT:
        raise KeyboardInterrupt
    os.kill(os.getpid(), sig)  # SIG_DFL: delivered again now that the block is done


def _fsync_tree(root: Path) -> None:
    for folder, _dirs, files in os.walk(root):
        for name in files:
            fd = os.open(os.path.join(folder, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        _fsync_dir(Path(folder))


def partial_path(path: str | Path) -> Path:
    p = Path(path)
    return p.with_name(p.name + ".partial")


@contextlib.contextmanager
def atomic_dir(path: str | Path, *, may_replace: Callable[[Path], bool]) -> Iterator[Path]:
    """Yield ``DIR.partial`` to write a run directory into; it becomes ``path`` when the block ends without an
    error, and is removed otherwise (Ctrl-C included).

    The rule for an existing ``path``: it is replaced, as a whole and only at the end, when it is empty or
    ``may_replace(path)`` says it is an earlier output of the same command; any other directory (one that holds
    the user's own files, the current folder) is refused before any work is done, as is a file of that name.
    """
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise OutputError("exists and is not a directory", path=p)
        cwd = Path.cwd().resolve()
        real = p.resolve()
        if real == cwd or real in cwd.parents:
            raise OutputError("is the current folder or holds it; give a new directory", path=p)
        if any(p.iterdir()) and not may_replace(p):
            raise OutputError("exists and holds files this command did not write; give a new directory or "
                              "remove it", path=p)
    partial = partial_path(p)
    with output_errors(p):
        if partial.is_dir() and not partial.is_symlink():
            log.info("%s: removing the partial directory an interrupted run left", partial)
            shutil.rmtree(partial)
        elif partial.exists() or partial.is_symlink():
            partial.unlink()
    with new_dirs(p.parent, shown=p):
        with output_errors(p):
            partial.mkdir()
        with _committed(partial, p) as d:
            yield d


@contextlib.contextmanager
def _committed(partial: Path, p: Path) -> Iterator[Path]:
    try:
        yield partial
        with output_errors(p):
            _fsync_tree(partial)
        with _sigint_deferred():
            _commit(partial, p)
    except OutputError as exc:
        _remove(partial)
        if exc.path == str(partial) or exc.path.startswith(str(partial) + os.sep):
            # Name what the user asked for, not the scaffolding.
            raise OutputError(exc.reason, path=p) from exc
        raise
    except BaseException:
        _remove(partial)
        raise


def _remove(partial: Path) -> None:
    with _sigint_deferred():
        shutil.rmtree(partial, ignore_errors=True)


def _commit(partial: Path, target: Path) -> None:
    """``partial`` -> ``target``; an existing ``target`` is moved aside first and removed after."""
    old = None
    with output_errors(target):
        if target.exists():
            old = target.with_name(f".{target.name}.old-{secrets.token_hex(4)}")
            os.rename(target, old)
        try:
            os.rename(partial, target)
        except BaseException:
            if old is not None:
                os.rename(old, target)
            raise
    _fsync_dir(target.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
