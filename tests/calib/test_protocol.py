from __future__ import annotations

import math

import pytest

from calib.io.protocol import BadLine, checksum, parse_line, with_checksum
from calib.records import dw1000


def test_r_line_with_and_without_checksum_and_crlf():
    r = parse_line(b"R,1234,A1,3.25,-80.50,-83.00\r\n")
    assert (r.t_dev_ms, r.anchor, r.range_m, r.rss_dbm, r.fppl_dbm) == (1234.0, "A1", 3.25, -80.5, -83.0)
    assert r.pm_db == pytest.approx(2.5)
    line = with_checksum("R,1234,A1,3.25,-80.50,-83.00")
    assert parse_line(line.encode() + b"\n") == r


def test_bad_checksum_is_counted_as_checksum():
    line = with_checksum("R,1,A1,3.25,-80.50,-83.00")
    broken = line[:-2] + ("00" if line[-2:] != "00" else "01")
    with pytest.raises(BadLine) as exc:
        parse_line(broken.encode())
    assert exc.value.reason == "checksum"


def test_checksum_is_xor_of_bytes_before_star():
    assert checksum(b"AB") == 0x41 ^ 0x42
    assert with_checksum("AB") == "AB*03"


def test_d_line_derives_powers_from_registers():
    r = parse_line(b"D,10,A2,4.00,8000,9000,7000,6000,1000,64")
    assert r.rss_dbm == pytest.approx(float(dw1000.rss_dbm(6000, 1000, 64)))
    assert r.fppl_dbm == pytest.approx(float(dw1000.fppl_dbm(8000, 9000, 7000, 1000, 64)))
    assert r.registers == (8000.0, 9000.0, 7000.0, 6000.0, 1000.0, 64.0)


def test_arduino_dw1000_ranging_output_with_and_without_fp_power():
    r = parse_line(b"from: 1a2b\t Range: 3.45 m\t RX power: -80.12 dBm\r\n")
    assert (r.anchor, r.range_m, r.rss_dbm) == ("1A2B", 3.45, -80.12)
    assert math.isnan(r.fppl_dbm)
    r2 = parse_line(b"from: 1A2B\t Range: 3.45 m\t RX power: -80.12 dBm\t FP power: -85.00 dBm")
    assert r2.fppl_dbm == -85.0


# Lines that are not readings: the reason a reader counts them under.
GARBAGE = [
    (b"", "empty"),
    (b"\r\n", "empty"),
    (b"hello, world", "format"),
    (b"R,1,A1,3.2,-80", "format"),
    (b"R,1,A1,abc,-80,-81", "number"),
    (b"R,1,A1,nan,-80,-81", "number"),
    (b"D,1,A1,3,1,1,1,1,1,32", "number"),
    (b"\xff\xfe\x00garbage", "format"),
    (b"R,1,,3.2,-80,-81", "format"),
    (b"from: zz\t Range: 1 m", "format"),
]
# Values a DW1000 cannot report: bad lines too, with the rule they break.
IMPOSSIBLE = [
    (b"R,1,A1,1e300,-80,-81", "range_m out of [-1, 1000] m"),
    (b"R,1,A1,1000.5,-80,-81", "range_m out of [-1, 1000] m"),
    (b"R,1,A1,-1.01,-80,-81", "range_m out of [-1, 1000] m"),
    (b"R,1,A1,3.2,12,-81", "rss_dbm out of [-150, 0] dBm"),
    (b"R,1,A1,3.2,-80,-151", "fppl_dbm out of [-150, 0] dBm"),
    (b"R,1,A1,3.2,-80,1e300", "fppl_dbm out of [-150, 0] dBm"),
    (b"D,1,A1,1e300,8000,9000,7000,6000,1000,64", "range_m out of [-1, 1000] m"),
    (b"D,1,A1,3.0,8000,9000,7000,6000,0,64", "rxpacc below 1"),
    (b"D,1,A1,3.0,8000,9000,7000,6000,-5,64", "rxpacc below 1"),
    (b"D,1,A1,3.0,8000,-9000,7000,6000,1000,64", "register below 0"),
    (b"D,1,A1,3.0,8000,9000,7000,1e9,1,16", "rss_dbm out of [-150, 0] dBm"),
    (b"from: 1A2B\t Range: 1e300 m\t RX power: -80.12 dBm", "range_m out of [-1, 1000] m"),
    (b"from: 1A2B\t Range: 3 m\t RX power: -80.12 dBm\t FP power: 5 dBm", "fppl_dbm out of [-150, 0] dBm"),
]


@pytest.mark.parametrize(("raw", "reason"), GARBAGE + IMPOSSIBLE)
def test_a_bad_line_raises_badline_with_its_reason(raw, reason):
    with pytest.raises(BadLine) as exc:
        parse_line(raw)
    assert exc.value.reason == reason


def test_limits_are_inclusive_and_missing_fp_power_is_no_fault():
    assert parse_line(b"R,1,A1,-1.00,-150.00,0.00").range_m == -1.0
    assert parse_line(b"R,1,A1,1000.00,-80,-81").range_m == 1000.0
    assert math.isnan(parse_line(b"from: 1A2B\t Range: 3 m\t RX power: -80.12 dBm").fppl_dbm)
    # A zero CIR_PWR register means "not measured" (IIoT20 has such rows): NaN RSS, the line stays good.
    assert math.isnan(parse_line(b"D,1,A1,3.0,8000,9000,7000,0,1000,64").rss_dbm)


def test_t_line_round_trip_with_checksum_and_crlf():
    payload = "T,61908,T12,A3,18.293,-102.30,-114.03"
    r = parse_line(with_checksum(payload).encode() + b"\r\n")
    assert (r.t_dev_ms, r.tag, r.anchor, r.range_m, r.rss_dbm, r.fppl_dbm, r.kind) == (
        61908.0, "T12", "A3", 18.293, -102.3, -114.03, "T")
    assert parse_line(payload.encode()) == r
    # The line the reading came from, rebuilt, is the line (what a gateway emulator would send).
    again = f"T,{r.t_dev_ms:.0f},{r.tag},{r.anchor},{r.range_m:.3f},{r.rss_dbm:.2f},{r.fppl_dbm:.2f}"
    assert again == payload
    # A line of the port's own tag names none.
    assert parse_line(b"R,1,A1,3.25,-80.50,-83.00").tag == ""


def test_t_line_with_a_bad_checksum_is_dropped_as_checksum():
    line = with_checksum("T,1,T2,A1,3.25,-80.50,-83.00")
    with pytest.raises(BadLine) as exc:
        parse_line((line[:-2] + ("00" if line[-2:] != "00" else "01")).encode())
    assert exc.value.reason == "checksum"


@pytest.mark.parametrize(("raw", "reason", "field"), [
    (b"T,1,T2,A1,x.5,-80.50,-83.00", "number", "range"),
    (b"T,1x,T2,A1,3.5,-80.50,-83.00", "number", "t_ms"),
    (b"T,1,T2,A1,3.5,-80.50,inf", "number", "fppl"),
    (b"T,1,,A1,3.5,-80.50,-83.00", "format", "tag"),
    (b"T,1,T2, ,3.5,-80.50,-83.00", "format", "anchor"),
    (b"T,1,\xffT,A1,3.5,-80.50,-83.00", "format", "tag"),
    (b"T,1,T2,A1,3.5,-80.50", "format", "unknown line"),
])
def test_a_bad_t_line_is_one_line_naming_its_field(raw, reason, field):
    with pytest.raises(BadLine) as exc:
        parse_line(raw)
    assert exc.value.reason == reason
    msg = str(exc.value)
    assert field in msg and "\n" not in msg
