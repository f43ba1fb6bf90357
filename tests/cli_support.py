"""Helpers for tests that run ``oluc`` as a process or feed its readers damaged files."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Callable, TypeVar

import pytest

from calib.errors import OlucError

REPO = Path(__file__).resolve().parents[1]

T = TypeVar("T")


def oluc_process(argv: list[str]) -> subprocess.Popen[bytes]:
    """``python -m app.cli ARGV`` of this checkout, started from the repository root, stdout and stderr piped."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-m", "app.cli", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env=env, cwd=REPO)


def run_bounded(argv: list[str], timeout_s: float = 30.0) -> tuple[int, list[str]]:
    """Exit status and stderr lines of ``oluc ARGV``; a run still blocked after ``timeout_s`` fails the test."""
    p = oluc_process(argv)
    try:
        _, err = p.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        p.kill()
        p.communicate()
        pytest.fail(f"oluc {' '.join(argv)} still blocked after {timeout_s} s")
    return p.returncode, err.decode().strip().splitlines()


def overwrite_bytes(data: bytes, at: int, junk: bytes) -> bytes:
    """``data`` with ``junk`` written over it from offset ``at`` (taken modulo the length + 1)."""
    at %= len(data) + 1
    return data[:at] + junk + data[at + len(junk):]


def read_or_refuse(data: bytes, name: str, read: Callable[[Path], T]) -> T | None:
    """``read`` of ``data`` saved as a file ``name``: what it read, or None where it refused the file with an
    :class:`OlucError` of one line (any other exception, or a message of several lines, fails the test)."""
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / name
        p.write_bytes(data)
        try:
            return read(p)
        except OlucError as exc:
            assert "\n" not in str(exc)
            return None
