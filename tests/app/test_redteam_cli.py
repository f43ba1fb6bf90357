"""Found by trying the command line as a hostile user would: each test failed before its fix.

- ``--out`` naming one of the command's own inputs replaced it (``localize --out uwb.log uwb.log`` overwrote the
  recording with a trajectory);
- SIGTERM (``timeout``, ``systemctl stop``, a shutdown) left ``DIR.partial`` or a hidden ``.tmp`` file, with no line;
- a configuration or model file that is a FIFO (or a device) blocked the command for ever;
- ``simulate --seed -1`` was a traceback, ``--minutes inf`` never ended.
"""

from __future__ import annotations

import hashlib
import os
import signal
import time
from pathlib import Path

import pytest
from cli_support import oluc_process, run_bounded

from app.cli import main
from calib.io.uwbcsv import write_uwb_csv
from calib.sim.run import simulate
from models.artifact import save_model
from models.synthetic import random_cascade, synthetic_links


@pytest.fixture
def inputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("rt")  # fresh for each test: one that fails must not spoil the next
    simulate("lab-los", d / "run", seed=3, minutes=0.5)
    save_model(random_cascade(seed=2), d / "model.json")
    write_uwb_csv(synthetic_links(n_links=30, rows_per_link=12, seed=5), d / "lab.uwb.csv")
    return {"run": d / "run", "model": d / "model.json", "data": d / "lab.uwb.csv"}


def _digest(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _one_error_line(capsys: pytest.CaptureFixture, command: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"oluc {command}: error: "), err
    return err[0]


# (argv, the input that --out names)
ONTO_INPUT = {
    "localize-recording": (lambda i: ["localize", str(i["run"] / "uwb.log"), "--site", str(i["run"] / "site.toml"),
                                      "--out", str(i["run"] / "uwb.log")], lambda i: i["run"] / "uwb.log"),
    "localize-site": (lambda i: ["localize", str(i["run"] / "uwb.log"), "--site", str(i["run"] / "site.toml"),
                                 "--out", str(i["run"] / "uwb.log"), "--tum", str(i["run"] / "site.toml")],
                      lambda i: i["run"] / "site.toml"),
    "localize-run-dir": (lambda i: ["localize", str(i["run"]), "--site", str(i["run"] / "site.toml"),
                                    "--out", str(i["run"] / "uwb.log")], lambda i: i["run"] / "uwb.log"),
    "correct-model": (lambda i: ["correct", "--model", str(i["model"]), str(i["run"] / "uwb.log"),
                                 "--out", str(i["model"])], lambda i: i["model"]),
    "correct-data": (lambda i: ["correct", "--model", str(i["model"]), str(i["data"]), "--out", str(i["data"])],
                     lambda i: i["data"]),
    "calib": (lambda i: ["calib", "labels", "--mocap", str(i["run"] / "mocap.csv"), "--uwb",
                         str(i["run"] / "uwb.log"), "--site", str(i["run"] / "site.toml"),
                         "--out", str(i["run"] / "mocap.csv")], lambda i: i["run"] / "mocap.csv"),
    "report": (lambda i: ["report", str(i["run"] / "labels.uwb.csv"), "--out", str(i["run"] / "labels.uwb.csv")],
               lambda i: i["run"] / "labels.uwb.csv"),
}


@pytest.mark.parametrize("case", list(ONTO_INPUT))
def test_out_naming_an_input_is_refused_and_the_input_kept(case: str, inputs: dict[str, Path],
                                                          capsys: pytest.CaptureFixture) -> None:
    argv, victim = ONTO_INPUT[case]
    before = _digest(victim(inputs))
    assert main(argv(inputs)) == 2
    line = _one_error_line(capsys, argv(inputs)[0])
    assert "is also an input of this command" in line
    assert _digest(victim(inputs)) == before


def test_out_onto_an_input_through_a_symlink_is_refused(inputs: dict[str, Path], tmp_path: Path,
                                                        capsys: pytest.CaptureFixture) -> None:
    link = tmp_path / "traj.csv"
    link.symlink_to(inputs["run"] / "uwb.log")
    before = _digest(inputs["run"] / "uwb.log")
    rc = main(["localize", str(inputs["run"] / "uwb.log"), "--site", str(inputs["run"] / "site.toml"),
               "--out", str(link)])
    assert rc == 2
    assert "is also an input of this command" in _one_error_line(capsys, "localize")
    assert _digest(inputs["run"] / "uwb.log") == before


def test_out_beside_an_input_still_written(inputs: dict[str, Path], tmp_path: Path) -> None:
    out = inputs["run"] / "traj.csv"  # a new file inside the run directory read as input is fine
    assert main(["localize", str(inputs["run"]), "--site", str(inputs["run"] / "site.toml"), "--out", str(out)]) == 0
    assert out.stat().st_size > 0
    out.unlink()


@pytest.mark.slow
@pytest.mark.parametrize("delay_s", [0.0, 0.1, 0.3])
def test_sigterm_during_simulate_leaves_nothing_and_says_so(tmp_path: Path, delay_s: float) -> None:
    out = tmp_path / "sim"
    p = oluc_process(["simulate", "lab-los", "--minutes", "4", "--out", str(out)])
    deadline = time.monotonic() + 30.0
    while not (tmp_path / "sim.partial").exists() and p.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)  # the run directory is being written
    time.sleep(delay_s)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    left = sorted(x.name for x in tmp_path.iterdir())
    if p.returncode == 0:  # finished before the signal: whole
        assert left == ["sim"]
        return
    assert p.returncode == 143, err
    assert left == [], left
    lines = err.decode().strip().splitlines()
    assert lines == ["oluc simulate: terminated"], lines


def test_sigterm_inside_an_atomic_file_removes_the_temporary(tmp_path: Path) -> None:
    """In-process: SIGTERM while the block writes leaves no hidden temporary and the old file."""
    from app.cli import install_termination_handler
    from calib.io.atomic import atomic_file

    target = tmp_path / "f.txt"
    target.write_text("old")
    previous = install_termination_handler()
    try:
        with pytest.raises(KeyboardInterrupt):
            with atomic_file(target) as fh:
                fh.write("new, half")
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(1.0)  # the handler runs here
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["f.txt"]
    assert target.read_text() == "old"


@pytest.fixture
def fifo(tmp_path: Path) -> Path:
    p = tmp_path / "cfg.fifo"
    os.mkfifo(p)
    return p


def test_site_toml_that_is_a_fifo_is_one_line(inputs: dict[str, Path], fifo: Path, tmp_path: Path) -> None:
    rc, err = run_bounded(["localize", str(inputs["run"] / "uwb.log"), "--site", str(fifo),
                            "--out", str(tmp_path / "t.csv")])
    assert rc == 2 and len(err) == 1, err
    assert str(fifo) in err[0] and "not a regular file" in err[0]


def test_model_file_that_is_a_fifo_is_one_line(inputs: dict[str, Path], fifo: Path, tmp_path: Path) -> None:
    rc, err = run_bounded(["correct", "--model", str(fifo), str(inputs["run"] / "uwb.log"),
                            "--out", str(tmp_path / "c.csv")])
    assert rc == 2 and len(err) == 1, err
    assert str(fifo) in err[0] and "not a regular file" in err[0]


def test_grid_file_that_is_a_fifo_is_one_line(inputs: dict[str, Path], fifo: Path, tmp_path: Path) -> None:
    rc, err = run_bounded(["train", str(inputs["data"]), "--grid-file", str(fifo), "--out",
                            str(tmp_path / "m.json")])
    assert rc == 2 and len(err) == 1, err
    assert str(fifo) in err[0] and "not a regular file" in err[0]


@pytest.mark.parametrize("argv", [
    ["--seed", "-1"],
    ["--minutes", "inf"],
    ["--minutes", "1e9"],
])
def test_simulate_impossible_numbers_are_one_line(argv: list[str], tmp_path: Path,
                                                   capsys: pytest.CaptureFixture) -> None:
    assert main(["simulate", "lab-los", *argv, "--out", str(tmp_path / "s")]) == 2
    _one_error_line(capsys, "simulate")
    assert not (tmp_path / "s").exists()
