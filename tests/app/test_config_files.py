"""site.toml and clock.toml: every fault one ConfigError line naming file, line and key (exit 2 through the CLI),
a BOM accepted, the BRIEF sec. 6 per-anchor tables read typed, and reader and writer agreeing."""

from __future__ import annotations

import math
import tempfile
from pathlib import Path
from typing import Callable, TypeVar

import numpy as np
import pytest
import tomli_w
from cli_support import overwrite_bytes, read_or_refuse
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.cli import main
from calib.errors import ConfigError, InputError
from calib.io.clockfile import read_clock, write_clock
from calib.io.site import Site, TagSpec, read_site, site_to_dict, write_site
from calib.labelling.clock import ClockModel

ANCHORS = '[anchors]\nA1 = [0.0, 0.0, 2.1]\nA2 = [5.0, 0.0, 2.1]\nA3 = [0.0, 5.0, 2.1]\n'
SITE = 'frame = "ENU"\n' + ANCHORS
CLOCK = "offset_s = 12.5\ndrift_ppm = 3.0\nt0_s = 100.0\n"
BOM = b"\xef\xbb\xbf"
T = TypeVar("T")


def _write(tmp_path: Path, text: str | bytes, name: str = "site.toml") -> Path:
    p = tmp_path / name
    p.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8"))
    return p


def _cli(capsys: pytest.CaptureFixture[str], *argv: str | Path) -> tuple[int, str]:
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err
    return rc, err


# --- site.toml ---------------------------------------------------------------------------------------------------

@pytest.mark.parametrize(("text", "key", "line"), [
    ("tags = 5\n" + ANCHORS, "tags", 1),
    ("lever_arms_m = 5\n" + ANCHORS, "lever_arms_m", 1),
    ("eval = 5\n" + ANCHORS, "eval", 1),
    ("points = 5\n" + ANCHORS, "points", 1),
    ("obstacles = 5\n" + ANCHORS, "obstacles", 1),
    ("anchors = 5\n", "anchors", 1),
    ("frame = 5\n" + ANCHORS, "frame", 1),
    (ANCHORS + "[tags]\nT1 = 5\n", "tags.T1", 6),
    (ANCHORS + "[eval]\nwindow_s = 5\n", "eval.window_s", 6),
    (ANCHORS + "anchors_sigma_m = 5\n", "anchors.anchors_sigma_m", 5),
])
def test_site_wrong_type_tables_exit_2_with_one_line(tmp_path, capsys, text, key, line):
    site = _write(tmp_path, text)
    rc, err = _cli(capsys, "localize", tmp_path / "none.csv", "--site", site, "--out", tmp_path / "t.csv")
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert f"{site}:{line} key '{key}'" in err, err


def _assert_bad_site_value(tmp_path: Path, body: str, key: str, line: int) -> None:
    p = _write(tmp_path, "[anchors]\n" + body)
    with pytest.raises(ConfigError) as exc:
        read_site(p)
    assert exc.value.key == key and exc.value.line == line and str(p) in str(exc.value)
    assert isinstance(exc.value, InputError) and exc.value.column == key  # what callers of InputError read
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("position", ["[1e308, 0.0, 2.1]", "[nan, 0.0, 2.1]", "[0.0, inf, 2.1]", "[0.0, 0.0, -inf]",
                                      "[0.0, 0.0, true]", "[0.0, 0.0, 1979-05-27]", "'0 0 0'"])
def test_site_bad_anchor_position_names_file_line_and_key(tmp_path, position):
    _assert_bad_site_value(tmp_path, f"A1 = {position}\n", "anchors.A1", 2)


@pytest.mark.parametrize(("table", "key"), [
    ("[tags.T]\nheight_m = nan\n", "tags.T.height_m"),
    ("[eval]\nwindow_s = [0.0, inf]\n", "eval.window_s"),
    ("[points]\nP1 = [1e300, 0, 0]\n", "points.P1"),
    ("[lever_arms_m]\nTag = [0, 0, 'x']\n", "lever_arms_m.Tag"),
])
def test_site_bad_values_in_other_tables_name_file_line_and_key(tmp_path, table, key):
    _assert_bad_site_value(tmp_path, "A1 = [0, 0, 1]\n" + table, key, 4)


def test_non_utf8_site_and_clock_exit_2_naming_the_line(tmp_path, capsys):
    site = _write(tmp_path, SITE.encode() + b'[tags.T1]\nnote = "caf\xe9"\n')
    rc, err = _cli(capsys, "localize", tmp_path / "none.csv", "--site", site, "--out", tmp_path / "t.csv")
    assert rc == 2 and f"{site}:7: not UTF-8 text: byte 0xe9 at column 12" in err and len(err.strip().splitlines()) == 1
    clock = _write(tmp_path, b"offset_s = 1.0 # \xff\n", "clock.toml")
    rc, err = _cli(capsys, "calib", "labels", "--mocap", tmp_path / "m.csv", "--uwb", tmp_path / "u.csv",
                   "--site", _write(tmp_path, SITE, "good.toml"), "--clock", clock, "--out", tmp_path / "l.csv")
    assert rc == 2 and f"{clock}:1: not UTF-8 text: byte 0xff" in err and len(err.strip().splitlines()) == 1


def test_a_bom_is_accepted_in_site_and_clock(tmp_path, capsys):
    site = _write(tmp_path, BOM + SITE.encode())
    assert read_site(site).anchor_ids() == ["A1", "A2", "A3"]
    clock = _write(tmp_path, BOM + CLOCK.encode(), "clock.toml")
    assert read_clock(clock) == ClockModel(12.5, 3.0, 100.0)
    # through the CLI: the site is read, the error is about the missing measurements
    rc, err = _cli(capsys, "localize", tmp_path / "none.csv", "--site", site, "--out", tmp_path / "t.csv")
    assert rc == 2 and "none.csv" in err and "site.toml" not in err


def test_too_deep_or_too_large_config_is_one_line(tmp_path):
    with pytest.raises(ConfigError, match="nested too deeply"):
        read_site(_write(tmp_path, "x = " + "[" * 5000 + "]" * 5000 + "\n" + ANCHORS))


# --- BRIEF sec. 6 per-anchor tables ----------------------------------------------------------------------------

SEC6 = (SITE + "[anchors_sigma_m]\nA1 = 0.3\n[range_offsets_m]\nA1 = 0.21\nA2 = -0.05\n"
        "[range_offsets_sigma_m]\nA1 = 0.01\n")


def test_sec6_tables_are_read_typed_and_round_trip(tmp_path):
    s = read_site(_write(tmp_path, SEC6))
    assert s.anchors_sigma_m == {"A1": 0.3} and s.range_offsets_m == {"A1": 0.21, "A2": -0.05}
    assert s.range_offsets_sigma_m == {"A1": 0.01}
    assert s.anchor_sigma_m("A1") == 0.3 and s.anchor_sigma_m("A2") == 0.02  # BRIEF default
    assert s.range_offset_m("A2") == -0.05 and s.range_offset_m("A3") == 0.0
    assert not set(s.extra) & {"anchors_sigma_m", "range_offsets_m", "range_offsets_sigma_m"}
    write_site(s, tmp_path / "back.toml")
    back = read_site(tmp_path / "back.toml")
    assert (back.anchors_sigma_m, back.range_offsets_m, back.range_offsets_sigma_m) == (
        s.anchors_sigma_m, s.range_offsets_m, s.range_offsets_sigma_m)


@pytest.mark.parametrize(("table", "anchor", "value", "reason"), [
    ("anchors_sigma_m", "A9", "0.3", r"not in \[anchors\]"),
    ("anchors_sigma_m", "A1", "0.0", "must be positive"),
    ("anchors_sigma_m", "A1", "-0.1", "must be positive"),
    ("anchors_sigma_m", "A1", "nan", "not a finite number"),
    ("range_offsets_m", "A1", "inf", "not a finite number"),
    ("range_offsets_m", "A1", "1e6", "out of range"),
    ("range_offsets_m", "A1", "'0.2'", "must be a number"),
    ("range_offsets_sigma_m", "A2", "0", "must be positive"),
    ("range_scale", "A1", "0", "must be positive"),
    ("range_scale", "default", "-1.0", "must be positive"),
    ("range_scale", "A1", "3.0", "out of range"),
    ("range_scale", "A9", "1.0", r"not in \[anchors\]"),
    ("range_scale_sigma", "default", "0", "must be positive"),
])
def test_sec6_tables_are_checked(tmp_path, table, anchor, value, reason):
    with pytest.raises(ConfigError, match=reason) as exc:
        read_site(_write(tmp_path, SITE + f"[{table}]\n{anchor} = {value}\n"))
    assert exc.value.key == f"{table}.{anchor}" and exc.value.line is not None


def test_range_scale_is_per_anchor_or_site_wide_and_round_trips(tmp_path):
    s = read_site(_write(tmp_path, SITE + "[range_scale]\ndefault = 1.063\nA2 = 0.99\n"
                                          "[range_scale_sigma]\ndefault = 0.002\n"))
    assert s.range_scale_of("A1") == 1.063 and s.range_scale_of("A2") == 0.99
    assert s.range_scale_sigma_of("A1") == 0.002
    assert read_site(_write(tmp_path, SITE)).range_scale_of("A1") == 1.0  # no table: 1
    write_site(s, tmp_path / "back.toml")
    back = read_site(tmp_path / "back.toml")
    assert (back.range_scale, back.range_scale_sigma) == (s.range_scale, s.range_scale_sigma)


def test_an_anchor_called_default_cannot_take_a_scale_of_its_own(tmp_path):
    text = 'frame = "ENU"\n[anchors]\ndefault = [0.0, 0.0, 1.0]\n[range_scale]\ndefault = 1.01\n'
    with pytest.raises(ConfigError, match="site-wide"):
        read_site(_write(tmp_path, text))


def test_a_sec6_key_that_is_not_a_table_is_an_error(tmp_path):
    with pytest.raises(ConfigError, match="must be a table") as exc:
        read_site(_write(tmp_path, "range_offsets_sigma_m = 0.1\n" + SITE))
    assert exc.value.key == "range_offsets_sigma_m" and exc.value.line is not None


def test_writer_refuses_a_site_the_reader_would_refuse(tmp_path):
    bad = Site({"A1": np.array([0.0, math.nan, 1.0])})
    with pytest.raises(ConfigError, match="anchors.A1"):
        write_site(bad, tmp_path / "s.toml")
    assert not (tmp_path / "s.toml").exists()
    with pytest.raises(ConfigError, match="range_offsets_m.A9"):
        write_site(Site({"A1": np.zeros(3)}, range_offsets_m={"A9": 0.1}), tmp_path / "s.toml")


_finite = st.floats(-1e5, 1e5, allow_nan=False)
_ids = st.text("ABCXYZ0123_-. ", min_size=1, max_size=6)


@st.composite
def _sites(draw: st.DrawFn) -> Site:
    ids = draw(st.lists(_ids, min_size=1, max_size=4, unique=True))
    anchors = {a: np.array(draw(st.lists(_finite, min_size=3, max_size=3))) for a in ids}
    some = st.lists(st.sampled_from(ids), unique=True)
    t0 = draw(_finite)
    return Site(
        anchors,
        frame=draw(st.sampled_from(["ENU", "local"])),
        lever_arms_m={k: np.array(draw(st.lists(_finite, min_size=3, max_size=3))) for k in draw(st.lists(_ids))},
        tags={k: TagSpec(draw(st.none() | _finite)) for k in draw(st.lists(_ids, max_size=3))},
        eval_window_s=draw(st.none() | st.just((t0, t0 + 1.5))),
        anchors_sigma_m={a: draw(st.floats(1e-6, 10.0)) for a in draw(some)},
        range_offsets_m={a: draw(st.floats(-5.0, 5.0)) for a in draw(some)},
        range_offsets_sigma_m={a: draw(st.floats(1e-6, 1.0)) for a in draw(some)},
        extra={"mocap": {"up_axis": "Y"}} if draw(st.booleans()) else {},
    )


@settings(max_examples=60, deadline=None, derandomize=True)
@given(site=_sites())
def test_site_writer_and_reader_round_trip(site):
    with tempfile.TemporaryDirectory() as d:
        write_site(site, Path(d) / "site.toml")
        back = read_site(Path(d) / "site.toml")
    assert tomli_w.dumps(site_to_dict(back)) == tomli_w.dumps(site_to_dict(site))


# --- clock.toml --------------------------------------------------------------------------------------------------

@pytest.mark.parametrize(("text", "key", "line"), [
    ("offset_s = 1e308\n", "offset_s", 1),
    ("offset_s = nan\n", "offset_s", 1),
    ("offset_s = 1.0\ndrift_ppm = -1e6\n", "drift_ppm", 2),
    ("offset_s = 1.0\ndrift_ppm = inf\n", "drift_ppm", 2),
    ("offset_s = 1.0\nt0_s = 'noon'\n", "t0_s", 2),
    ("offset_s = [1.0]\n", "offset_s", 1),
    ("offset_s = {a = 1}\n", "offset_s", 1),
    ("drift_ppm = 1.0\n", "offset_s", None),
])
def test_clock_bad_values_exit_2_naming_the_key(tmp_path, capsys, text, key, line):
    clock = _write(tmp_path, text, "clock.toml")
    with pytest.raises(ConfigError) as exc:
        read_clock(clock)
    assert exc.value.key == key and exc.value.line == line
    rc, err = _cli(capsys, "calib", "labels", "--mocap", tmp_path / "m.csv", "--uwb", tmp_path / "u.csv",
                   "--site", _write(tmp_path, SITE), "--clock", clock, "--out", tmp_path / "l.csv")
    assert rc == 2 and len(err.strip().splitlines()) == 1 and f"key '{key}'" in err, err


@settings(max_examples=60, deadline=None, derandomize=True)
@given(offset=st.floats(-1e9, 1e9), drift=st.floats(-200.0, 200.0), t0=st.floats(0, 1e9))
def test_clock_writer_and_reader_round_trip(offset, drift, t0):
    with tempfile.TemporaryDirectory() as d:
        write_clock(ClockModel(offset, drift, t0), Path(d) / "clock.toml")
        assert read_clock(Path(d) / "clock.toml") == ClockModel(offset, drift, t0)


# --- fuzz: any mutation reads as a valid object or fails as an OlucError ---------------------------------------

_toml_scalars = (st.integers(-(2**63), 2**63 - 1) | st.floats() | st.booleans() | st.text(max_size=8)
                 | st.dates() | st.just(1e308) | st.just(-1e308))
_toml_values = st.recursive(_toml_scalars, lambda c: st.lists(c, max_size=4) | st.dictionaries(_ids, c, max_size=3),
                            max_leaves=8)
_SITE_DOC = {"frame": "ENU", "anchors": {"A1": [0.0, 0.0, 2.1], "A2": [5.0, 0.0, 2.1]},
             "lever_arms_m": {"Tag": [0.0, 0.0, 0.03]}, "tags": {"T1": {"height_m": 1.1}},
             "points": {"P1": [1.0, 2.0, 1.5]}, "eval": {"window_s": [1.0, 20.0]}, "obstacles": {"b": {"m": "wood"}},
             "anchors_sigma_m": {"A1": 0.3}, "range_offsets_m": {"A1": 0.2}, "range_offsets_sigma_m": {"A1": 0.01},
             "mocap": {"up_axis": "Y"}}


def _paths(doc: object, prefix: tuple = ()) -> list[tuple]:
    out = [prefix] if prefix else []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += _paths(v, prefix + (i,))
    return out


def _mutate(doc: dict, path: tuple, value: object, delete: bool) -> dict:
    import copy

    doc = copy.deepcopy(doc)
    node = doc
    for k in path[:-1]:
        node = node[k]
    if delete and isinstance(node, dict):
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return doc


def _read_written(doc: dict, name: str, read: Callable[[Path], T], *, damage: tuple[int, bytes] | None) -> T | None:
    """``doc`` written as TOML, its bytes overwritten by ``damage`` (offset, junk) where given, and read back:
    what the reader made of it, or None where it refused it in one line."""
    data = tomli_w.dumps(doc).encode()
    return read_or_refuse(data if damage is None else overwrite_bytes(data, *damage), name, read)


@settings(max_examples=300, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(which=st.integers(0, 10**6), value=_toml_values, delete=st.booleans(), at=st.integers(0, 10**6),
       junk=st.binary(max_size=4) | st.sampled_from([b"\xff", b"\xef\xbb\xbf", b"\x00", b"[", b"=", b"\n"]),
       raw=st.booleans())
def test_fuzzed_site_files_read_or_fail_as_oluc_errors(which, value, delete, at, junk, raw):
    paths = _paths(_SITE_DOC)
    doc = _mutate(_SITE_DOC, paths[which % len(paths)], value, delete)
    site = _read_written(doc, "site.toml", read_site, damage=(at, junk) if raw else None)
    if site is None:
        return
    with tempfile.TemporaryDirectory() as d:  # what it read, it writes and reads back to the same site
        write_site(site, Path(d) / "back.toml")
        back = read_site(Path(d) / "back.toml")
    assert tomli_w.dumps(site_to_dict(back)) == tomli_w.dumps(site_to_dict(site))
    assert all(np.all(np.isfinite(v)) for v in site.anchors.values())


@settings(max_examples=200, deadline=None, derandomize=True)
@given(key=st.sampled_from(["offset_s", "drift_ppm", "t0_s", "other"]), value=_toml_values, delete=st.booleans(),
       at=st.integers(0, 10**6), junk=st.binary(max_size=4), raw=st.booleans())
def test_fuzzed_clock_files_read_or_fail_as_oluc_errors(key, value, delete, at, junk, raw):
    doc = {"offset_s": 12.5, "drift_ppm": 3.0, "t0_s": 100.0}
    if delete:
        doc.pop(key, None)
    else:
        doc[key] = value
    clock = _read_written(doc, "clock.toml", read_clock, damage=(at, junk) if raw else None)
    if clock is None:
        return
    assert all(math.isfinite(v) for v in (clock.offset_s, clock.drift_ppm, clock.t0_s))
    assert math.isfinite(float(clock.mocap_from_host(clock.host_from_mocap(1.0))))


def test_cli_error_is_one_line_even_for_a_file_name_with_a_newline(tmp_path, capsys):
    rc, err = _cli(capsys, "localize", tmp_path / "none.csv", "--site", tmp_path / "bad\nname\x1b[31m.toml",
                   "--out", tmp_path / "t.csv")
    assert rc == 2 and len(err.splitlines()) == 1 and "bad\\x0aname\\x1b[31m.toml" in err, err


# --- train --grid-file (a JSON configuration file) --------------------------------------------------------------

@pytest.mark.parametrize(("text", "reason"), [
    (b'{"units": [NaN]}', "must be an integer"),
    (b'{"lr_factor": [1e400]}', "must be a number in"),
    (b'{"lr_factor": [Infinity]}', "must be a number in"),
    (b'{"units": [100000000]}', "must be an integer in [1, 1024]"),
    (b'{"layers": [2.5]}', "must be an integer"),
    (b'{"layers": [true]}', "must be an integer"),
    (b'{"activation": ["swish"]}', "is not one of"),
    (b'{"speed": [1]}', "unknown grid key"),
    (b'{"units": 5}', "non-empty lists"),
    (b'{"units": [1' + b"\xff" + b']}', "not UTF-8"),
    (b"[" * 200_000 + b"]" * 200_000, "too deeply nested"),
])
def test_bad_grid_files_are_one_config_error_line(tmp_path, text, reason):
    import argparse

    from app.commands.train import _grid

    p = _write(tmp_path, text, "grid.json")
    with pytest.raises(ConfigError) as exc:
        _grid(argparse.Namespace(grid_file=str(p), grid=False), {})
    assert reason in str(exc.value) and str(p) in str(exc.value) and "\n" not in str(exc.value)


def test_a_grid_file_with_a_bom_is_read(tmp_path):
    import argparse

    from app.commands.train import _grid

    p = _write(tmp_path, BOM + b'{"units": [10, 18], "activation": ["relu"], "lr_factor": [1, 0.2]}', "grid.json")
    assert _grid(argparse.Namespace(grid_file=str(p), grid=False), {}) == {
        "units": [10, 18], "activation": ["relu"], "lr_factor": [1, 0.2]}
