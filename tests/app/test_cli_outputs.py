"""``--out`` that cannot be written: one line naming the path and the reason, exit 2, the previous output intact.

Injected OSErrors always run; the real read-only and full file systems need a mount namespace (``unshare -m``) and
are skipped with the kernel's reason where it refuses one.
"""

from __future__ import annotations

import errno
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import pytest

from app.cli import main
from calib.io.uwbcsv import write_uwb_csv
from calib.sim.run import simulate
from calib.sim.scenarios import get_scenario
from models.artifact import save_model
from models.synthetic import random_cascade, synthetic_links

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("inputs")
    simulate("lab-los", d / "run", seed=3, minutes=0.5)
    save_model(random_cascade(seed=2), d / "model.json")
    write_uwb_csv(synthetic_links(n_links=30, rows_per_link=12, seed=5), d / "lab.uwb.csv")
    return {"run": d / "run", "model": d / "model.json", "data": d / "lab.uwb.csv"}


# Each command with its output under OUT: (argv, what --out names).
Argv = Callable[[dict[str, Path], Path], list[str]]
COMMANDS: dict[str, tuple[Argv, str]] = {
    "simulate": (lambda i, o: ["simulate", "lab-los", "--minutes", "0.5", "--out", str(o / "sim")], "sim"),
    "localize": (lambda i, o: ["localize", str(i["run"] / "uwb.log"), "--site", str(i["run"] / "site.toml"),
                               "--out", str(o / "traj.csv")], "traj.csv"),
    "correct": (lambda i, o: ["correct", "--model", str(i["model"]), str(i["run"] / "uwb.log"),
                              "--out", str(o / "c.uwb.csv")], "c.uwb.csv"),
    "calib": (lambda i, o: ["calib", "labels", "--mocap", str(i["run"] / "mocap.csv"), "--uwb",
                            str(i["run"] / "uwb.log"), "--site", str(i["run"] / "site.toml"),
                            "--out", str(o / "l.uwb.csv")], "l.uwb.csv"),
    "export-c": (lambda i, o: ["export-c", "--model", str(i["model"]), "--out", str(o / "c")], "c"),
    "report": (lambda i, o: ["report", str(i["run"] / "labels.uwb.csv"), "--out", str(o / "r.html")], "r.html"),
    "train": (lambda i, o: ["train", str(i["data"]), "--out", str(o / "m.json"), "--workers", "1"], "m.json"),
    "track": (lambda i, o: ["track", "--port", "/dev/null", "--site", str(i["run"] / "site.toml"), "--model", "raw",
                            "--record", str(o / "rec.uwb.log"), "--no-viewer"], "rec.uwb.log"),
}
FILE_COMMANDS = [c for c in COMMANDS if c not in ("simulate", "export-c")]
# Commands whose output a write (not an open) can find the disk full on; track's is the live helper's part.
WRITING = [c for c in COMMANDS if c != "track"]


def _one_line(capsys: pytest.CaptureFixture, command: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"oluc {command}: error: "), err
    return err[0]


def _failing_fsync(err: int):  # type: ignore[no-untyped-def]
    def fsync(fd: int) -> None:
        raise OSError(err, os.strerror(err))
    return fsync


@pytest.mark.parametrize("command", [pytest.param(c, marks=pytest.mark.slow) if c == "train" else c for c in WRITING])
def test_disk_full_while_writing_is_one_line_exit_2(
        inputs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch,
        command: str) -> None:
    argv, name = COMMANDS[command]
    monkeypatch.setattr(os, "fsync", _failing_fsync(errno.ENOSPC))
    assert main(argv(inputs, tmp_path)) == 2
    line = _one_line(capsys, command)
    # export-c names the file in its folder that could not be written
    assert line.endswith(": cannot write: no space left on device") and f"error: {tmp_path / name}" in line
    # Nothing half-written left behind: no output, no temporary, no partial.
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", WRITING)
@pytest.mark.parametrize("err, reason", [(errno.EROFS, "read-only file system"), (errno.EACCES, "permission denied")])
def test_folder_taking_no_files_is_one_line_exit_2_before_any_work(
        inputs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch,
        command: str, err: int, reason: str) -> None:
    import calib.io.atomic

    def refuse(folder: Path, stem: str) -> tuple[int, str]:
        raise OSError(err, os.strerror(err))
    monkeypatch.setattr(calib.io.atomic, "_open_new", refuse)
    t0 = time.perf_counter()
    assert main(argv_of(command, inputs, tmp_path)) == 2
    assert _one_line(capsys, command).endswith(f"{tmp_path / COMMANDS[command][1]}: cannot write: {reason}")
    assert list(tmp_path.iterdir()) == []
    if command == "train":
        assert time.perf_counter() - t0 < 60.0  # refused up front, not after training


def argv_of(command: str, inputs: dict[str, Path], out: Path) -> list[str]:
    return COMMANDS[command][0](inputs, out)


@pytest.mark.parametrize("err, reason", [(errno.EROFS, "read-only file system"), (errno.EACCES, "permission denied")])
def test_track_record_that_cannot_be_opened_is_one_line_exit_2(
        inputs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch,
        err: int, reason: str) -> None:
    import calib.io.recording

    def refuse(*a: object, **k: object) -> None:
        raise OSError(err, os.strerror(err))
    # The live recording appends through an Appender (retry on a full disk); other writers use open().
    monkeypatch.setattr(calib.io.recording, "open", refuse, raising=False)
    monkeypatch.setattr(calib.io.recording, "Appender", refuse)
    assert main(argv_of("track", inputs, tmp_path)) == 2
    assert _one_line(capsys, "track").endswith(f"{tmp_path / 'rec.uwb.log'}: cannot write: {reason}")


@pytest.mark.parametrize("command", ["localize", "correct", "calib", "report"])
def test_failed_write_keeps_the_previous_file(
        inputs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch,
        command: str) -> None:
    argv, name = COMMANDS[command]
    (tmp_path / name).write_text("previous\n")
    monkeypatch.setattr(os, "fsync", _failing_fsync(errno.ENOSPC))
    assert main(argv(inputs, tmp_path)) == 2
    _one_line(capsys, command)
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]
    assert (tmp_path / name).read_text() == "previous\n"


def test_failed_simulate_keeps_the_previous_run(
        inputs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture,
        monkeypatch: pytest.MonkeyPatch) -> None:
    shutil.copytree(inputs["run"], tmp_path / "sim")
    before = {p.name: p.read_bytes() for p in (tmp_path / "sim").iterdir()}
    monkeypatch.setattr(os, "fsync", _failing_fsync(errno.ENOSPC))
    assert main(COMMANDS["simulate"][0](inputs, tmp_path)) == 2
    _one_line(capsys, "simulate")
    assert {p.name: p.read_bytes() for p in (tmp_path / "sim").iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sim"]


@pytest.mark.parametrize("command", FILE_COMMANDS)
def test_out_naming_a_directory_is_one_line_exit_2(
        inputs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture, command: str) -> None:
    argv, name = COMMANDS[command]
    (tmp_path / name).mkdir()
    assert main(argv(inputs, tmp_path)) == 2
    assert _one_line(capsys, command).endswith(f"{tmp_path / name}: cannot write: is a directory (a file is expected)")


@pytest.mark.parametrize("command", list(COMMANDS))
def test_out_under_a_file_is_one_line_exit_2(
        inputs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture, command: str) -> None:
    argv, name = COMMANDS[command]
    (tmp_path / "f").write_text("not a folder")
    assert main(argv(inputs, tmp_path / "f")) == 2
    assert _one_line(capsys, command).endswith(
        f"{tmp_path / 'f' / name}: cannot write: a part of the path is a file, not a directory")


@pytest.mark.parametrize("command", ["simulate", "export-c"])
def test_out_naming_a_file_where_a_directory_is_expected(
        inputs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture, command: str) -> None:
    argv, name = COMMANDS[command]
    (tmp_path / name).write_text("a file")
    assert main(argv(inputs, tmp_path)) == 2
    assert _one_line(capsys, command).endswith(f"{tmp_path / name}: exists and is not a directory")
    assert (tmp_path / name).read_text() == "a file"


def test_simulate_refuses_a_folder_of_other_files(
        inputs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "sim").mkdir()
    (tmp_path / "sim" / "notes.txt").write_text("mine")
    assert main(COMMANDS["simulate"][0](inputs, tmp_path)) == 2
    assert "holds files this command did not write" in _one_line(capsys, "simulate")
    assert sorted(p.name for p in (tmp_path / "sim").iterdir()) == ["notes.txt"]


def test_simulate_replaces_an_earlier_run_whole(
        inputs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    shutil.copytree(inputs["run"], tmp_path / "sim")
    (tmp_path / "sim" / "estimates").mkdir()
    (tmp_path / "sim" / "estimates" / "raw+rls.csv").write_text("t,x,y,z\n")  # derived from the old data
    assert main(COMMANDS["simulate"][0](inputs, tmp_path)) == 0
    assert sorted(p.name for p in (tmp_path / "sim").iterdir()) == sorted(
        ["uwb.log", "mocap.csv", "site.toml", "labels.uwb.csv", "truth.csv", "clock.toml"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sim"]


# --- too short a session ---

def test_simulate_too_short_is_an_error_naming_the_shortest(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["simulate", "lab-stationary", "--minutes", "1", "--out", str(tmp_path / "st")]) == 2
    line = _one_line(capsys, "simulate")
    assert "lab-stationary needs at least 2 minutes" in line and "got 1" in line
    assert not (tmp_path / "st").exists()
    with pytest.raises(ValueError, match="at least 2 minutes"):
        simulate("lab-stationary", tmp_path / "st", minutes=1.0)


@pytest.mark.parametrize("scenario", ["lab-los", "lab-stationary", "office-loop", "venue-line-1"])
def test_the_shortest_session_logs_ranges(tmp_path: Path, scenario: str) -> None:
    sc = get_scenario(scenario)
    s = simulate(sc, tmp_path / "run", seed=1, minutes=sc.min_minutes)
    assert s.n_lines > 0 and s.n_labelled > 0
    if sc.walk == "stationary":
        # Every tripod placement is logged, not only some.
        from calib.io.uwbcsv import read_uwb_csv
        groups = {g.split("|")[0] for g in read_uwb_csv(tmp_path / "run" / "labels.uwb.csv").group.tolist()}
        assert len(groups) == sc.stationary_points


# --- Ctrl-C during simulate ---

def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO)}


@pytest.mark.slow
def test_sigint_during_simulate_leaves_the_previous_run_and_no_partial(inputs: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "sim"
    shutil.copytree(inputs["run"], out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    partial = tmp_path / "sim.partial"
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "simulate", "lab-los", "--minutes", "20", "--out",
                             str(out)], env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60.0
    old_log = (out / "uwb.log").stat()

    def writing() -> bool:  # into the partial directory, or (as it used to) over the previous run's files
        try:
            now = (out / "uwb.log").stat()
        except FileNotFoundError:
            return True
        return (partial / "uwb.log").exists() or (now.st_ino, now.st_mtime_ns) != (old_log.st_ino, old_log.st_mtime_ns)
    # Interrupt once it has started writing files.
    while not writing() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.002)
    assert proc.poll() is None, "simulate ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert err.strip().splitlines() == ["oluc simulate: interrupted"]
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sim"]


# --- real read-only and full file systems, in a private mount namespace ---

def _namespace_or_skip() -> None:
    if shutil.which("unshare") is None:
        pytest.skip("no unshare(1)")
    r = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=4k tmpfs /mnt"], capture_output=True,
                       text=True)
    if r.returncode != 0:
        pytest.skip(f"the kernel refuses a mount namespace with tmpfs: {r.stderr.strip()}")


def _run_in_namespace(setup: str, argv: list[str], d: Path) -> subprocess.CompletedProcess:
    """Run ``oluc ARGV`` in a private mount namespace after ``setup``; stdout ends with what ``d`` then holds."""
    cmd = " ".join(_quote(a) for a in [sys.executable, "-m", "app.cli", *argv])
    script = f"{setup} || exit 99; {cmd}; rc=$?; echo LEFT:; ls -A {_quote(str(d))}; exit $rc"
    return subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, env=_env(),
                          timeout=120)


def _left(r: subprocess.CompletedProcess) -> list[str]:
    return sorted(r.stdout.split("LEFT:", 1)[1].split())


def _quote(s: str) -> str:
    return "'" + s.replace("'", "'\\''") + "'"


def _assert_one_line(r: subprocess.CompletedProcess, command: str, path: Path, reason: str) -> None:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr
    # export-c names the file of its folder that could not be written
    paths = [path / f"oluc_cascade.{x}" for x in "hc"] if command == "export-c" and "space" in reason else [path]
    assert lines in [[f"oluc {command}: error: {p}: cannot write: {reason}"] for p in paths], r.stderr


def _read_only(d: Path) -> str:
    return f"mount --bind {d} {d} && mount -o remount,ro,bind {d} {d}"


def _full(d: Path) -> str:
    # A tiny tmpfs, then filled: every later write finds no space.
    return f"mount -t tmpfs -o size=16k tmpfs {d} && (head -c 1M /dev/zero > {d}/fill 2>/dev/null; true)"


def test_simulate_on_a_read_only_and_on_a_full_file_system(inputs: dict[str, Path], tmp_path: Path) -> None:
    _namespace_or_skip()
    argv, name = COMMANDS["simulate"]
    r = _run_in_namespace(_read_only(tmp_path), argv(inputs, tmp_path), tmp_path)
    _assert_one_line(r, "simulate", tmp_path / name, "read-only file system")
    r = _run_in_namespace(_full(tmp_path), argv(inputs, tmp_path), tmp_path)
    _assert_one_line(r, "simulate", tmp_path / name, "no space left on device")
    assert _left(r) == ["fill"]  # no sim, no sim.partial


# The file system each case mounts, and the one line's reason; every command's output on a read-only one, every
# writing command's on a full one (where nothing but the filler may be left behind).
_FILE_SYSTEMS = {"read-only": (_read_only, "read-only file system"), "full": (_full, "no space left on device")}


@pytest.mark.slow
@pytest.mark.parametrize(("command", "fs"), [(c, "read-only") for c in COMMANDS if c != "simulate"]
                         + [(c, "full") for c in WRITING if c != "simulate"])
def test_out_on_a_read_only_or_full_file_system(inputs: dict[str, Path], tmp_path: Path, command: str,
                                                fs: str) -> None:
    _namespace_or_skip()
    mount, reason = _FILE_SYSTEMS[fs]
    argv, name = COMMANDS[command]
    r = _run_in_namespace(mount(tmp_path), argv(inputs, tmp_path), tmp_path)
    _assert_one_line(r, command, tmp_path / name, reason)
    if fs == "full":
        assert _left(r) == ["fill"]


# --- every writer of the library goes through calib.io.atomic ---

def _writers(inputs: dict[str, Path]) -> dict[str, tuple[str, Callable[[Path], object]]]:
    import numpy as np

    from calib.io.site import read_site, write_site
    from calib.io.trajectory import read_trajectory, write_trajectory, write_tum
    from calib.io.uwbcsv import read_uwb_csv
    from calib.records.pose import PoseTrack, write_pose_csv
    from models.ann_fusion import AnnFusion
    from models.artifact import load_model
    from models.export_c import export_c

    run = inputs["run"]
    site, truth = read_site(run / "site.toml"), read_trajectory(run / "truth.csv")
    table = read_uwb_csv(run / "labels.uwb.csv")
    pose = PoseTrack(truth.t_s, truth.p_site, np.tile([0.0, 0.0, 0.0, 1.0], (len(truth), 1)))
    net = AnnFusion((np.eye(2),), (np.zeros(2),), np.zeros(2), np.ones(2), 1.0)
    model = load_model(inputs["model"])
    return {
        "write_site": ("site.toml", lambda p: write_site(site, p)),
        "write_uwb_csv": ("u.uwb.csv", lambda p: write_uwb_csv(table, p)),
        "write_trajectory": ("t.csv", lambda p: write_trajectory(truth, p)),
        "write_tum": ("t.tum", lambda p: write_tum(truth, p)),
        "write_pose_csv": ("b.pose.csv", lambda p: write_pose_csv(pose, p)),
        "save_model": ("m.json", lambda p: save_model(model, p)),
        "AnnFusion.save": ("f.npz", lambda p: net.save(p)),
        "export_c": ("oluc_cascade.c", lambda p: export_c(model, p.parent)),
    }


WRITERS = ["write_site", "write_uwb_csv", "write_trajectory", "write_tum", "write_pose_csv", "save_model",
           "AnnFusion.save", "export_c"]


@pytest.mark.parametrize("writer", WRITERS)
def test_library_writer_is_atomic(inputs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                  writer: str) -> None:
    from calib.errors import OutputError

    name, write = _writers(inputs)[writer]
    target = tmp_path / name
    write(target)
    assert target.stat().st_size > 0
    target.write_bytes(b"previous")
    monkeypatch.setattr(os, "fsync", _failing_fsync(errno.ENOSPC))
    with pytest.raises(OutputError, match="no space left on device"):
        write(target)
    assert target.read_bytes() == b"previous"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_import_out_that_takes_no_files_is_one_line_exit_2_before_reading(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "ro").write_text("a file")
    assert main(["import", "fontaine", str(tmp_path), "--out", str(tmp_path / "ro" / "out")]) == 2
    assert _one_line(capsys, "import").endswith(
        f"{tmp_path / 'ro' / 'out'}: cannot write: a part of the path is a file, not a directory")
