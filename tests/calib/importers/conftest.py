"""Writable copies of the real data sets, at ``tmp_path / "src"``, for the tests that corrupt them."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

MILUV_EXPERIMENT = "cirObstacles_1_random3_0"
RCV_SEQUENCE = "sequence4"  # a hover, the smallest sequence


@pytest.fixture
def miluv_copy(miluv_dir: Path, tmp_path: Path) -> Path:
    """config/ and the first lines of one robot's files, a small real MILUV layout: the robot's folder."""
    dst = tmp_path / "src"
    shutil.copytree(miluv_dir / "config", dst / "config")
    (dst / MILUV_EXPERIMENT / "ifo001").mkdir(parents=True)
    shutil.copy(miluv_dir / MILUV_EXPERIMENT / "timeshift.yaml", dst / MILUV_EXPERIMENT / "timeshift.yaml")
    for name, n in (("uwb_range.csv", 40), ("mocap.csv", 400)):
        lines = (miluv_dir / MILUV_EXPERIMENT / "ifo001" / name).read_text().splitlines(keepends=True)[:n]
        (dst / MILUV_EXPERIMENT / "ifo001" / name).write_text("".join(lines))
    return dst / MILUV_EXPERIMENT / "ifo001"


@pytest.fixture
def rcv_copy(rcv_dir: Path, tmp_path: Path) -> Path:
    """One RCV-INHA sequence: its folder."""
    dst = tmp_path / "src" / RCV_SEQUENCE
    shutil.copytree(rcv_dir / RCV_SEQUENCE, dst)
    for p in dst.iterdir():
        p.chmod(0o644)  # the shared data is read-only; its copy must be writable to corrupt it
    return dst
