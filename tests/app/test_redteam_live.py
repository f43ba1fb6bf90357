"""Found by attacking the live path: each test failed before its fix."""

from __future__ import annotations

import os

import pytest
from live_support import open_raw_pty

from app.live.port_lock import PortBusy, lock_path, lock_port


def test_a_lock_file_planted_as_a_symlink_does_not_truncate_its_target(tmp_path):
    """The lock directory is shared and world-writable (/run/lock, /tmp): a lock file name planted there as a link
    to someone's file must not make the tracker truncate that file and write its PID into it."""
    master, slave, dev = open_raw_pty()
    victim = tmp_path / "precious.txt"
    victim.write_text("keep me\n")
    os.symlink(victim, lock_path(os.path.abspath(dev), tmp_path))
    try:
        with pytest.raises(PortBusy) as exc:
            lock_port(dev, lock_dir=tmp_path)
        assert "\n" not in str(exc.value) and dev in str(exc.value)
    finally:
        os.close(master)
        os.close(slave)
    assert victim.read_text() == "keep me\n"
