"""The README's workflows for a new site run as written: every `oluc` line of its ``workflow`` blocks, in order, with
``$W`` a fresh folder and ``/dev/ttyUSB0`` a pty that the test feeds with the walk's recorded lines."""

from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from live_support import open_raw_pty, stopped, write_all

REPO = Path(__file__).resolve().parents[2]
BLOCK = re.compile(r"<!-- workflow: (?P<name>[\w-]+) -->\s*```sh\n(?P<body>.*?)```", re.S)
PORT = "/dev/ttyUSB0"


def workflows() -> dict[str, list[str]]:
    """name -> its `oluc` command lines (comments and blank lines dropped)."""
    text = (REPO / "README.md").read_text(encoding="utf-8")
    out = {}
    for m in BLOCK.finditer(text):
        lines = [ln.split("  #")[0].strip() for ln in m["body"].splitlines()]
        out[m["name"]] = [ln for ln in lines if ln and not ln.startswith("#")]
    return out


def test_the_readme_has_both_workflows_and_nothing_but_oluc_commands_in_them():
    flows = workflows()
    assert set(flows) == {"with-mocap", "without-mocap"}
    for lines in flows.values():
        assert lines and all(ln.startswith("oluc ") for ln in lines), lines
        assert sum(ln.startswith("oluc track ") for ln in lines) == 1


def _argv(line: str, work: Path) -> list[str]:
    return [w.replace("$W", str(work)) for w in shlex.split(line)][1:]


def _track(argv: list[str], walk_log: Path, env: dict[str, str]) -> None:
    """`oluc track` on a pty fed with the walk's lines, stopped with Ctrl-C once every line is in."""
    master, slave, path = open_raw_pty()
    argv = [path if a == PORT else a for a in argv]
    out = Path(argv[argv.index("--out") + 1])
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", *argv, "--record", str(out) + ".uwb.log"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        with stopped(proc):
            time.sleep(3.0)  # the tracker opens the port and loads the model
            entries = [ln.split(b" ", 1) for ln in walk_log.read_bytes().splitlines() if b" " in ln]
            raw = [e[1] for e in entries]
            t0_s, start = float(entries[0][0]), time.monotonic()
            for (t_s, line) in entries:  # at ten times the walk's pace: the smoother keeps up, as it does live
                lag_s = (float(t_s) - t0_s) / 10.0 - (time.monotonic() - start)
                if lag_s > 0:
                    time.sleep(lag_s)
                write_all(master, line + b"\n")
            deadline = time.monotonic() + 60.0
            while time.monotonic() < deadline:
                rec = Path(str(out) + ".uwb.log")
                if rec.exists() and rec.read_bytes().count(b"\n") >= len(raw):
                    break
                time.sleep(0.2)
            time.sleep(1.0)
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=60)
    finally:
        os.close(master)
        os.close(slave)
    assert proc.returncode == 0, err.decode()
    rows = out.read_text().splitlines()
    assert len(rows) > 50, f"{out}: {len(rows)} lines"


@pytest.mark.slow
def test_the_readme_workflows_run_as_written(tmp_path):
    """With mocap first (it makes the model and the walk), then without mocap at the walk's site."""
    flows = workflows()
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for line in flows["with-mocap"] + flows["without-mocap"]:
        argv = _argv(line, tmp_path)
        if argv[0] == "track":
            _track(argv, tmp_path / "walk" / "uwb.log", env)
            continue
        done = subprocess.run([sys.executable, "-m", "app.cli", *argv], env=env, capture_output=True, timeout=900)
        assert done.returncode == 0, f"{line}\n{done.stderr.decode()}"
