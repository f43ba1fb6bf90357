"""One tracker per serial port: a lock file per port, held (``flock``) for the tracker's life, with its PID inside.

Two trackers on one port would each read about half the bytes, and neither recording would be complete. pyserial's
``exclusive=True`` (a ``flock`` on the device) keeps a second reader off the port itself; the lock file, taken
before the port is first opened, lets the second tracker say at once who holds the port, and covers the names a
port goes by: a symlink (a udev ``/dev/serial/by-id`` name, a re-plugged tag's stable link) and the device it
points at are both locked, so ``track --port LINK`` and ``track --port DEVICE`` exclude each other.

The lock files are never deleted: unlinking a lock file that another process has just opened lets two processes
hold "the" lock at once. The kernel releases a ``flock`` when its holder dies, so a stale file is harmless: the next
tracker takes it and writes its own PID.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import tempfile
from pathlib import Path
from urllib.parse import quote

from calib.errors import OlucError

log = logging.getLogger(__name__)

_LOCK_DIRS = ("/run/lock", "/var/lock")


class PortBusy(OlucError):
    """The port is held by another process."""


def default_lock_dir() -> Path:
    """``$OLUC_LOCK_DIR``, else the system's lock directory where this user may write, else the temp directory."""
    env = os.environ.get("OLUC_LOCK_DIR")
    if env:
        return Path(env)
    for d in _LOCK_DIRS:
        if os.access(d, os.W_OK | os.X_OK):
            return Path(d)
    return Path(tempfile.gettempdir())


def lock_path(name: str, lock_dir: Path) -> Path:
    """The lock file of one name of a port (an absolute path), e.g. ``oluc-port-%2Fdev%2Fpts%2F3.lock``."""
    return lock_dir / f"oluc-port-{quote(name, safe='')}.lock"


def _holder(path: Path) -> str:
    try:
        pid = path.read_text(encoding="ascii", errors="replace").strip()
    except OSError:
        return "another process"
    return f"process {pid}" if pid.isdigit() else "another process"


class PortLock:
    """The locks of one port; :meth:`release` (or process exit) frees them."""

    def __init__(self, port: str, fds: list[int]) -> None:
        self.port = port
        self._fds = fds

    def release(self) -> None:
        fds, self._fds = self._fds, []
        for fd in fds:
            os.close(fd)  # closing the last descriptor releases its flock

    def __enter__(self) -> "PortLock":
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def lock_port(port: str, *, lock_dir: Path | None = None) -> PortLock:
    """Lock ``port`` under each of its names (as given, made absolute, and the device it resolves to). PortBusy,
    naming the port and the holder's PID, when another process holds any of them."""
    lock_dir = default_lock_dir() if lock_dir is None else lock_dir
    names = list(dict.fromkeys([os.path.abspath(port), os.path.realpath(port)]))
    fds: list[int] = []
    try:
        for name in names:
            fds.append(_lock_one(port, name, lock_path(name, lock_dir)))
    except BaseException:
        for fd in fds:
            os.close(fd)
        raise
    return PortLock(port, fds)


# The lock directory is world-writable: a lock file planted there as a symlink must not be followed (the PID write
# would truncate whatever it points at).
_OPEN_FLAGS = os.O_CLOEXEC | os.O_NOFOLLOW


def _open_lock_file(port: str, path: Path) -> tuple[int, bool]:
    try:
        try:
            return os.open(path, os.O_RDWR | os.O_CREAT | _OPEN_FLAGS, 0o644), True
        except PermissionError:  # another user's lock file: locking it still works read-only
            return os.open(path, os.O_RDONLY | _OPEN_FLAGS), False
    except OSError as exc:
        why = "it is a symbolic link, not a lock file" if exc.errno == errno.ELOOP else exc.strerror
        raise PortBusy(f"cannot create the lock file {path} for port {port}: {why}") from None


def _lock_one(port: str, name: str, path: Path) -> int:
    fd, writable = _open_lock_file(port, path)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        os.close(fd)
        if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
            raise PortBusy(f"cannot lock {path} for port {port}: {exc.strerror}") from None
        alias = "" if name == os.path.abspath(port) else f" (device {name})"
        raise PortBusy(f"port {port}{alias} is in use by {_holder(path)} (another oluc track?); "
                       f"lock file {path}") from None
    if writable:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode("ascii"))
    return fd
