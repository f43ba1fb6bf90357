"""Shared fixtures. Real data lies under OLUC_DATA (default ../shared/data); under CI=true its absence fails."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# A shell that starts pytest in the background (`cmd &`) hands it SIGINT ignored, and every `oluc` the tests start
# would inherit that and survive the Ctrl-C the interrupt tests send. A handled signal resets to the default at exec.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def data_root() -> Path:
    return Path(os.environ.get("OLUC_DATA", REPO.parent / "shared" / "data")).resolve()


def _require(path: Path) -> Path:
    if not path.exists():
        msg = f"real data not found at {path} (set OLUC_DATA)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return path


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The folder of real public data sets."""
    return _require(data_root())


# Fixture name -> the data set's folder under the data root; a test that asks for one skips (fails under CI) without it.
DATA_SETS = {
    "fontaine_dir": "fontaine-idlab",
    "hanyang_dir": "hanyang-outdoor",
    "miluv_dir": "miluv-obstacles",
    "rcv_dir": "rcv-inha",
}


def _data_set_fixture(name: str, folder: str) -> object:
    def data_set(data_dir: Path) -> Path:
        return _require(data_dir / folder)

    data_set.__doc__ = f"The folder of the {folder} data set."
    return pytest.fixture(scope="session", name=name)(data_set)


for _name, _folder in DATA_SETS.items():
    globals()[_name] = _data_set_fixture(_name, _folder)
