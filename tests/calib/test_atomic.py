"""calib.io.atomic: a file or a run directory appears whole or not at all; OSErrors become one OutputError line."""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

import numpy as np
import pytest

from calib.errors import OlucError, OutputError
from calib.io.atomic import (
    atomic_dir,
    atomic_file,
    check_output_dir,
    check_output_file,
    output_error,
    partial_path,
    write_text_atomic,
)


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp") or ".partial" in p.name
                  or ".old-" in p.name)


def _failing_fsync(err: int):  # type: ignore[no-untyped-def]
    def fsync(fd: int) -> None:
        raise OSError(err, os.strerror(err))
    return fsync


def test_atomic_file_replaces_only_at_the_end(tmp_path: Path) -> None:
    f = tmp_path / "a.csv"
    f.write_text("old\n")
    with atomic_file(f) as fh:
        fh.write("new\n")
        assert f.read_text() == "old\n"  # not yet: the new text is in a temporary file beside it
    assert f.read_text() == "new\n"
    assert _leftovers(tmp_path) == []


def test_error_inside_the_block_keeps_the_previous_file(tmp_path: Path) -> None:
    f = tmp_path / "a.csv"
    f.write_text("old\n")
    with pytest.raises(KeyboardInterrupt):
        with atomic_file(f) as fh:
            fh.write("half")
            raise KeyboardInterrupt
    assert f.read_text() == "old\n"
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("err, reason", [
    (errno.ENOSPC, "no space left on device"), (errno.EROFS, "read-only file system"),
    (errno.EACCES, "permission denied"), (errno.EDQUOT, "disk quota exceeded"),
])
def test_injected_write_error_is_one_output_error_and_keeps_the_old_file(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, err: int, reason: str) -> None:
    f = tmp_path / "a.csv"
    f.write_text("old\n")
    monkeypatch.setattr(os, "fsync", _failing_fsync(err))
    with pytest.raises(OutputError) as ei:
        write_text_atomic(f, "new\n" * 1000)
    assert str(ei.value) == f"{f}: cannot write: {reason}"
    assert isinstance(ei.value, OlucError) and "\n" not in str(ei.value)
    assert f.read_text() == "old\n"
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("err, reason", [
    (errno.EISDIR, "is a directory"), (errno.ENOTDIR, "is a file, not a directory"),
    (errno.EROFS, "read-only"), (errno.ENOSPC, "no space"), (errno.EACCES, "permission denied"),
])
def test_output_error_reasons(err: int, reason: str) -> None:
    e = output_error(OSError(err, os.strerror(err)), "out/x.csv")
    assert str(e).startswith("out/x.csv: cannot write: ") and reason in str(e)


def test_a_directory_where_a_file_is_expected(tmp_path: Path) -> None:
    (tmp_path / "d").mkdir()
    with pytest.raises(OutputError, match="is a directory"):
        write_text_atomic(tmp_path / "d", "x")
    with pytest.raises(OutputError, match="is a directory"):
        check_output_file(tmp_path / "d")
    with pytest.raises(OutputError, match="is a directory"):
        check_output_file(str(tmp_path / "new") + os.sep)


def test_a_file_where_a_folder_is_expected(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError, match=r"f/sub/a.csv: cannot write: a part of the path is a file"):
        write_text_atomic(tmp_path / "f" / "sub" / "a.csv", "x")
    with pytest.raises(OutputError, match="is a file"):
        check_output_file(tmp_path / "f" / "a.csv")
    with pytest.raises(OutputError, match="exists and is not a directory"):
        check_output_dir(tmp_path / "f")
    with pytest.raises(OutputError, match="exists and is not a directory"):
        with atomic_dir(tmp_path / "f", may_replace=lambda p: True):
            pass


def test_check_output_file_creates_nothing(tmp_path: Path) -> None:
    check_output_file(tmp_path / "a" / "b" / "c.csv")
    check_output_dir(tmp_path / "x" / "y")
    assert list(tmp_path.iterdir()) == []


def test_new_file_mode_follows_the_umask(tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        write_text_atomic(tmp_path / "a.txt", "x")
    finally:
        os.umask(old)
    # As open() would make it (a private 0600 temporary file must not leak its mode into the output).
    assert stat.S_IMODE((tmp_path / "a.txt").stat().st_mode) == 0o644


def test_an_existing_file_keeps_its_mode_and_a_symlink_its_target(tmp_path: Path) -> None:
    f = tmp_path / "private.csv"
    f.write_text("old")
    f.chmod(0o600)
    write_text_atomic(f, "new")
    assert stat.S_IMODE(f.stat().st_mode) == 0o600 and f.read_text() == "new"
    link = tmp_path / "link.csv"
    link.symlink_to(f)
    write_text_atomic(link, "through")
    assert link.is_symlink() and f.read_text() == "through"
    assert _leftovers(tmp_path) == []


def test_atomic_file_binary_with_numpy(tmp_path: Path) -> None:
    with atomic_file(tmp_path / "a.npz", "wb") as fh:
        np.savez(fh, x=np.arange(3))
    with np.load(tmp_path / "a.npz") as z:
        assert z["x"].tolist() == [0, 1, 2]


def _write_run(d: Path, text: str) -> None:
    (d / "a.txt").write_text(text)
    (d / "sub").mkdir()
    (d / "sub" / "b.txt").write_text(text)


def test_atomic_dir_appears_whole(tmp_path: Path) -> None:
    target = tmp_path / "run"
    with atomic_dir(target, may_replace=lambda p: False) as d:
        assert d == partial_path(target) and not target.exists()
        _write_run(d, "1")
    assert (target / "sub" / "b.txt").read_text() == "1"
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("exc", [KeyboardInterrupt, RuntimeError, OSError])
def test_atomic_dir_error_leaves_the_previous_run_and_no_partial(tmp_path: Path, exc: type) -> None:
    target = tmp_path / "run"
    target.mkdir()
    _write_run(target, "old")
    with pytest.raises((exc, OutputError)):
        with atomic_dir(target, may_replace=lambda p: True) as d:
            _write_run(d, "new")
            raise exc(errno.ENOSPC, "full") if exc is OSError else exc()
    assert (target / "a.txt").read_text() == "old" and (target / "sub" / "b.txt").read_text() == "old"
    assert _leftovers(tmp_path) == []


def test_atomic_dir_replaces_an_earlier_run_at_the_end(tmp_path: Path) -> None:
    target = tmp_path / "run"
    target.mkdir()
    _write_run(target, "old")
    (target / "added-later.csv").write_text("stale")
    with atomic_dir(target, may_replace=lambda p: (p / "a.txt").exists()) as d:
        (d / "a.txt").write_text("new")
        assert (target / "a.txt").read_text() == "old"
    assert sorted(p.name for p in target.iterdir()) == ["a.txt"]
    assert (target / "a.txt").read_text() == "new"
    assert _leftovers(tmp_path) == []


def test_atomic_dir_refuses_a_folder_of_other_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "mine"
    target.mkdir()
    (target / "thesis.tex").write_text("keep me")
    with pytest.raises(OutputError, match="holds files this command did not write"):
        with atomic_dir(target, may_replace=lambda p: False):
            raise AssertionError("must not be reached")
    assert (target / "thesis.tex").read_text() == "keep me"
    monkeypatch.chdir(target)
    with pytest.raises(OutputError, match="current folder"):
        with atomic_dir(".", may_replace=lambda p: True):
            raise AssertionError("must not be reached")
    assert _leftovers(tmp_path) == []


def test_atomic_dir_removes_a_stale_partial(tmp_path: Path) -> None:
    target = tmp_path / "run"
    stale = partial_path(target)
    stale.mkdir()
    (stale / "half.csv").write_text("1,2,")
    with atomic_dir(target, may_replace=lambda p: False) as d:
        assert list(d.iterdir()) == []
        (d / "a.txt").write_text("x")
    assert sorted(p.name for p in target.iterdir()) == ["a.txt"] and not stale.exists()


def test_atomic_dir_write_error_names_the_target_not_the_partial(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "run"
    with pytest.raises(OutputError) as ei:
        with atomic_dir(target, may_replace=lambda p: False) as d:
            monkeypatch.setattr(os, "fsync", _failing_fsync(errno.ENOSPC))
            write_text_atomic(d / "a.txt", "x")
    assert str(ei.value) == f"{target}: cannot write: no space left on device"
    assert not target.exists() and _leftovers(tmp_path) == []
