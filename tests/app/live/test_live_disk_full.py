"""``oluc track`` on a full disk (a tiny tmpfs in a private mount namespace): the full disk is said once per file,
tracking goes on, the recording is retried and catches up when space comes back, the final stats are printed at
Ctrl-C and the exit is 2 with one line saying what each file lost."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from live_support import make_site, open_raw_pty, synthetic_walk, wait_drained, write_all
from test_live_track_pty import StderrWatch

from calib.io.recording import iter_recording
from calib.io.trajectory import read_trajectory

UNSHARE = ["unshare", "-m"] if os.geteuid() == 0 else ["unshare", "-rm"]
DISK_KB, FREE_KB = 512, 32

SCRIPT = r"""
mount -t tmpfs -o size={disk}k tmpfs "$D" || exit 97
head -c {filler} /dev/zero > "$D/filler"
"$@" &
P=$!
echo $P > "$OUT/pid"
while [ ! -e "$OUT/free" ] && [ ! -e "$OUT/keep" ]; do sleep 0.02; done
[ -e "$OUT/free" ] && rm "$D/filler"
wait $P
rc=$?
cp "$D/rec.uwb.log" "$D/traj.csv" "$OUT/" 2>/dev/null
exit $rc
"""


def _tmpfs_allowed(tmp_path: Path) -> str | None:
    if shutil.which("unshare") is None:
        return "no unshare(1)"
    d = tmp_path / "probe"
    d.mkdir()
    r = subprocess.run(UNSHARE + ["sh", "-c", f"mount -t tmpfs -o size=16k tmpfs '{d}'"], capture_output=True)
    return None if r.returncode == 0 else f"the kernel refused a private tmpfs: {r.stderr.decode().strip()}"


def _wait_file(path: Path, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        assert time.monotonic() < deadline, f"no {path}"
        time.sleep(0.02)


def _wait_log(watch: StderrWatch, text: str, n: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while sum(text in ln for ln in watch.lines) < n:
        assert time.monotonic() < deadline, "\n".join(watch.lines[-20:])
        time.sleep(0.02)


@pytest.mark.slow
@pytest.mark.parametrize("space_comes_back", [True, False], ids=["freed", "still-full"])
def test_track_on_a_full_disk_keeps_tracking_retries_prints_its_stats_and_exits_2(tmp_path, space_comes_back):
    if (why := _tmpfs_allowed(tmp_path)) is not None:
        pytest.skip(why)
    make_site(tmp_path / "site.toml")
    disk, out = tmp_path / "disk", tmp_path / "out"
    disk.mkdir()
    out.mkdir()
    master, slave, dev = open_raw_pty()
    track = [sys.executable, "-m", "app.cli", "-v", "track", "--port", dev, "--site", str(tmp_path / "site.toml"),
             "--model", "raw", "--record", str(disk / "rec.uwb.log"), "--out", str(disk / "traj.csv"),
             "--no-viewer", "--no-smoother", "--json"]
    script = SCRIPT.format(disk=DISK_KB, filler=(DISK_KB - FREE_KB) * 1024)
    env = {**os.environ, "D": str(disk), "OUT": str(out), "OLUC_LOCK_DIR": str(tmp_path)}
    proc = subprocess.Popen(UNSHARE + ["sh", "-c", script, "sh", *track], env=env, cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    watch = StderrWatch(proc)
    lines = synthetic_walk(minutes=1.0, seed=3).lines  # 1800 lines: 100 KB of recording, more of trajectory
    try:
        watch.wait_connection(1)
        pid = int((out / "pid").read_text())
        for k in range(0, 1200, 100):  # fills the 32 KB left, then goes on while the disk is full
            write_all(master, b"".join(ln + b"\n" for ln in lines[k:k + 100]))
            time.sleep(0.05)
        _wait_log(watch, "cannot write", 2)  # the recording and the trajectory, each said once
        wait_drained(slave)
        (out / ("free" if space_comes_back else "keep")).touch()
        if space_comes_back:
            _wait_log(watch, "writing again", 1)
        write_all(master, b"".join(ln + b"\n" for ln in lines[1200:]))
        wait_drained(slave)
        time.sleep(0.3)
        os.kill(pid, signal.SIGINT)
        stdout = proc.stdout.read()  # not communicate(): the watch thread reads stderr to its end
        proc.wait(timeout=60)
        watch._t.join(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
        os.close(slave)
    assert proc.returncode == 2, "\n".join(watch.lines[-20:])
    errors = [ln for ln in watch.lines if "error" in ln.lower()]
    assert sum("cannot write" in ln for ln in watch.lines) == 2, errors
    final = watch.lines[-1]
    assert final.startswith("oluc track: error: writing failed (No space left on device)") and "\n" not in final
    # The final stats came, and every line was tracked from memory, full disk or not.
    result = json.loads(stdout)
    (stats,) = result["tags"].values()
    assert stats["lines"] == stats["good"] == len(lines) and stats["drops"] == 0
    assert stats["estimates"] == len(lines) - 5
    recorded = [e.raw for e in iter_recording(out / "rec.uwb.log")]
    outputs = {Path(o["path"]).name: o for o in result["outputs"]}
    assert all(o["failures"] > 0 for o in outputs.values())
    if space_comes_back:
        assert recorded == lines  # caught up: byte for byte, nothing dropped or interleaved
        assert len(read_trajectory(out / "traj.csv")) == stats["estimates"]
        assert outputs["rec.uwb.log"]["lost"] == 0 and "rec.uwb.log: complete after retrying" in final
    else:
        # A prefix of the lines, each whole (the half entry at the end was cut off); the rest counted as lost.
        assert 0 < len(recorded) < len(lines) and recorded == lines[: len(recorded)]
        assert (out / "rec.uwb.log").read_bytes().endswith(b"\n")
        assert outputs["rec.uwb.log"]["lost"] == len(lines) - len(recorded)
        assert f"the last {len(lines) - len(recorded)} of {len(lines)} entries could not be written" in final
