"""Reading an input file (a configuration, a model, a CSV) without being held up by what the path really is.

``open()`` on a named pipe blocks until a writer comes, for ever where none does; a device (``/dev/zero``,
``/dev/urandom``) never ends. Both are refused before a byte is read, as an OSError the caller turns into its own
one-line error.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path
from typing import BinaryIO


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a named pipe"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return "not a plain file"


def open_regular(path: str | Path) -> BinaryIO:
    """The regular file ``path`` opened for binary reading. Anything else (a named pipe, a device, a directory) is
    an OSError whose ``strerror`` says what it is, raised before a byte is read."""
    # O_NONBLOCK: opening a FIFO for reading returns at once instead of waiting for a writer.
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise OSError(errno.EINVAL, f"not a regular file ({_kind(mode)})", str(path))
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_regular(path: str | Path, max_bytes: int) -> bytes:
    """Up to ``max_bytes + 1`` bytes of the regular file ``path`` (one more than the limit, so that the caller can
    tell a file that is too large). Anything else is an OSError whose ``strerror`` says what it is."""
    with open_regular(path) as fh:
        chunks, left = [], max_bytes + 1
        while left > 0:
            chunk = fh.read(min(left, 1 << 20))
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
        return b"".join(chunks)
