"""A device's greeting (the simulator's ``OLUC DWM1000 tag fw 1.2 ready``) is a banner, counted apart from bad
lines, by the parser, the recording readers and the live path."""

from __future__ import annotations

import json

import pytest

from app.cli import main
from calib.io.protocol import BadLine, Banner, is_banner, parse_line, with_checksum
from calib.io.recording import iter_recording, parse_recorded, scan_recording


@pytest.mark.parametrize("line", [b"OLUC DWM1000 tag fw 1.2 ready", b"### TAG ###", b"hello world",
                                  b"device address: 7D:00:22:EA:82:60:3B:9C"])
def test_greetings_and_boot_messages_are_banners(line):
    assert is_banner(line)
    with pytest.raises(Banner) as exc:
        parse_line(line + b"\r\n")
    assert exc.value.reason == "banner" and exc.value.text == line.decode()


@pytest.mark.parametrize("line,reason", [
    (b"R(100,A1,3.2,-80.0,-82.0", "format"),              # a reading with one garbled byte
    (with_checksum("R,100,A1,3.20,-80.00,-82.00")[:-1].encode() + b"0", "checksum"),
    (b"from: 1A2B\t Range: x m\t RX power: -80 dBm", "number"),
    (b"\x00\xff noise words", "format"),
    (b"12345", "format"),
])
def test_damaged_readings_stay_bad_lines(line, reason):
    assert not is_banner(line)
    with pytest.raises(BadLine) as exc:
        parse_line(line)
    assert not isinstance(exc.value, Banner) and exc.value.reason == reason


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("banner") / "run"
    assert main(["simulate", "lab-los", "--out", str(d), "--minutes", "0.5"]) == 0
    return d


def test_the_recording_readers_count_the_simulators_banner_apart(run):
    table, stats = scan_recording(run / "uwb.log")
    assert stats.banners == 1 and "format" not in stats.bad and "banner" not in stats.bad
    _, readings, stats2 = parse_recorded(list(iter_recording(run / "uwb.log")))
    assert (stats2.banners, dict(stats2.bad), stats2.good) == (1, dict(stats.bad), len(table))


def test_replay_counts_the_banner_apart_from_bad_lines(run, capsys):
    assert main(["replay", str(run), "--site", str(run / "site.toml"), "--model", "raw", "--no-viewer",
                 "--speed", "inf", "--no-smoother", "--json"]) == 0
    (tag,) = json.loads(capsys.readouterr().out)["tags"].values()
    assert tag["banners"] == 1 and "format" not in tag["bad"]
    assert tag["lines"] == tag["good"] + tag["n_bad"] + tag["banners"]
    assert main(["replay", str(run), "--site", str(run / "site.toml"), "--model", "raw", "--no-viewer",
                 "--speed", "inf", "--no-smoother"]) == 0
    assert ", 1 device banner;" in capsys.readouterr().out
