"""One tracker per port: the lock file (app.live.port_lock) and pyserial's exclusive open, on ptys."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
import serial
from live_support import make_site, open_raw_pty, point_link, stopped, synthetic_walk, write_all
from test_live_track_pty import StderrWatch

from app.live.port_lock import PortBusy, lock_port
from app.live.serial_reader import open_pyserial
from calib.io.recording import iter_recording


def test_a_second_lock_on_a_port_names_the_port_and_the_holder(tmp_path):
    master, slave, dev = open_raw_pty()
    link = tmp_path / "ttyUSB0"
    point_link(link, dev)
    try:
        with lock_port(str(link), lock_dir=tmp_path):
            # The device itself and the link to it are the same port.
            for name in (dev, str(link)):
                with pytest.raises(PortBusy) as exc:
                    lock_port(name, lock_dir=tmp_path)
                msg = str(exc.value)
                assert name in msg and f"process {os.getpid()}" in msg and "\n" not in msg
        # Released (or its holder dead): the next tracker takes it.
        lock_port(dev, lock_dir=tmp_path).release()
    finally:
        os.close(master)
        os.close(slave)


def test_the_serial_port_is_opened_exclusively():
    master, slave, dev = open_raw_pty()
    first = open_pyserial(dev, 115200, 0.1)
    try:
        with pytest.raises(serial.SerialException, match="exclusively lock"):
            open_pyserial(dev, 115200, 0.1)
    finally:
        first.close()
        os.close(master)
        os.close(slave)


@pytest.mark.slow
def test_a_second_track_on_a_busy_port_exits_2_naming_the_port_and_the_first_tracker(tmp_path):
    make_site(tmp_path / "site.toml")
    master, slave, dev = open_raw_pty()
    link = tmp_path / "ttyUSB0"
    point_link(link, dev)
    env = {**os.environ, "OLUC_LOCK_DIR": str(tmp_path)}
    base = [sys.executable, "-m", "app.cli", "-v", "track", "--site", str(tmp_path / "site.toml"), "--model", "raw",
            "--no-viewer", "--no-smoother", "--json"]
    rec1, rec2 = tmp_path / "one.uwb.log", tmp_path / "two.uwb.log"
    first = subprocess.Popen(base + ["--port", str(link), "--record", str(rec1)], cwd=tmp_path, env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    with stopped(first, lambda: (master, slave)):
        StderrWatch(first).wait_connection(1)
        # The same device under its own name: refused at once, before anything is opened or written.
        second = subprocess.run(base + ["--port", dev, "--record", str(rec2)], cwd=tmp_path, env=env,
                                capture_output=True, timeout=60)
        assert second.returncode == 2
        err = second.stderr.decode().strip().splitlines()
        assert len([ln for ln in err if "error" in ln]) == 1
        assert dev in err[-1] and f"process {first.pid}" in err[-1], err
        assert not rec2.exists()
        lines = synthetic_walk(minutes=0.05).lines
        write_all(master, b"".join(ln + b"\n" for ln in lines))
        deadline = time.monotonic() + 20
        while (not rec1.exists() or rec1.read_bytes().count(b"\n") < len(lines)) and time.monotonic() < deadline:
            time.sleep(0.02)
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=60)
    assert first.returncode == 0
    assert [e.raw for e in iter_recording(rec1)] == lines  # the first tracker got every byte
