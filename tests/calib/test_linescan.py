"""The columnar recording reader gives exactly what the line-by-line rules (protocol.parse_line) give."""

from __future__ import annotations

from collections import Counter

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from calib.io.linescan import scan_block
from calib.io.protocol import readings_to_columns, with_checksum
from calib.io.recording import CUT_REASON, iter_recording, parse_recorded, scan_recording

FUZZ = settings(max_examples=120, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])

TRICKY = [
    b"R,100,A1,3.25,-80.50,-83.00",
    b"R,100,A1,3.25,-80.50,-83.00\r",
    with_checksum("R,100,A2,3.25,-80.50,-83.00").encode(),
    with_checksum("R,100,A2,3.25,-80.50,-83.00").encode() + b"\r",
    with_checksum("R,100,A2,3.25,-80.50,-83.00").encode().lower(),
    b"R,100,A2,3.25,-80.50,-83.00*00",          # bad checksum
    b"R,100,A2,3.25,-80.50,-83.00*G0",          # checksum field not hex
    b"R,100,A2,3.25,-80.50,-83.00* F",          # int(' F', 16) is accepted by the exact rules
    b"R,1_0,A1,3.25,-80.50,-83.00",              # float() takes underscores
    b"R,100, A1 ,3.25,-80.50,-83.00",            # anchor stripped
    b"R,100,,3.25,-80.50,-83.00",
    b"R,100,\xffA,3.25,-80.50,-83.00",
    b"R,100,A1,1e300,-80.50,-83.00",
    b"R,100,A1,-1.5,-80.50,-83.00",
    b"R,100,A1,nan,-80.50,-83.00",
    b"R,100,A1,3.2,-80.50,5",
    b"R,100,A1,3.2,-80.50",
    b"R,100,A1,3.2,-80.50,-81,7",
    b"R,100,A1,3.2,-80.50,-81\r\r",
    b"R,100,A1,3.2,-80.50,-81\x00",
    b"R*,100,A1,3.2,-80.50,-81",
    b"D,300,A3,5.00,8000,9000,7000,6000,1000,64\r",
    b"D,300,A3,5.00,8000,9000,7000,6000,1000,16",
    b"D,300,A3,5.00,8000,9000,7000,0,1000,64",   # zero CIR: NaN RSS, still good
    b"D,300,A3,5.00,8000,9000,7000,6000,0,64",   # rxpacc 0
    b"D,300,A3,5.00,8000,9000,7000,6000,1000,32",
    b"D,300,A3,5.00,-8000,9000,7000,6000,1000,64",
    b"from: 1a2b\t Range: 3.45 m\t RX power: -80.12 dBm",
    b"from: 1a2b\t Range: 3.45 m\t RX power: -80.12 dBm\t FP power: -85.00 dBm\r",
    b"", b"\r", b"   ", b"garbage line", b"\x00\xff\xfe",
    # A gateway's T lines: the tag's id after the time.
    b"T,100,T7,A1,3.25,-80.50,-83.00",
    with_checksum("T,100,T7,A1,3.25,-80.50,-83.00").encode() + b"\r",
    b"T,100,T7,A1,3.25,-80.50,-83.00*00",        # bad checksum
    b"T,100,,A1,3.25,-80.50,-83.00",             # empty tag id
    b"T,100,T7,,3.25,-80.50,-83.00",             # empty anchor id
    b"T,100,T7,A1,x,-80.50,-83.00",
    b"T,100,forklift-12,A1,3.25,-80.50,-83.00",  # a long id: the exact rules take it
    b"T,100,T7,A1,3.25,-80.50",
    b"T,100,T7,A1,1e300,-80.50,-83.00",
]


def _exact(path):
    times, readings, stats = parse_recorded(iter_recording(path))
    return np.asarray(times, dtype=np.float64), readings_to_columns(readings), stats


def _same(table, stats, ref) -> None:
    times, cols, ref_stats = ref
    assert stats.good == ref_stats.good and stats.bad == ref_stats.bad
    np.testing.assert_array_equal(table.t_s, times)
    for name, arr in cols.items():
        got = table.columns[name]
        if arr.dtype.kind == "f":
            np.testing.assert_array_equal(got, arr, err_msg=name)
        else:
            assert got.tolist() == arr.tolist(), name
    assert set(table.columns) == set(cols) | {"t"}


def _write(path, raws, t0=10.0) -> None:
    path.write_bytes(b"".join(f"{t0 + 0.001 * i:.6f} ".encode() + r + b"\n" for i, r in enumerate(raws)))


def test_tricky_lines_read_as_the_exact_rules_read_them(tmp_path):
    path = tmp_path / "r.uwb.log"
    _write(path, TRICKY * 3)
    table, stats = scan_recording(path)
    _same(table, stats, _exact(path))
    assert stats.good > 0 and stats.bad["checksum"] == 12
    assert set(table.tag.tolist()) == {"", "T7", "forklift-12"}


@FUZZ
@given(st.lists(st.one_of(st.sampled_from(TRICKY), st.binary(max_size=30).map(lambda b: b.replace(b"\n", b""))),
                max_size=40),
       st.integers(1, 5))
def test_random_lines_read_as_the_exact_rules_read_them(tmp_path_factory, raws, block_kib):
    path = tmp_path_factory.mktemp("fuzz") / "r.uwb.log"
    _write(path, raws)
    import calib.io.recording as rec

    old = rec.BLOCK_BYTES
    rec.BLOCK_BYTES = block_kib * 64  # blocks of a few lines: the carry between blocks is exercised
    try:
        table, stats = scan_recording(path)
    finally:
        rec.BLOCK_BYTES = old
    _same(table, stats, _exact(path))


def test_plain_r_and_d_lines_take_the_columnar_path(monkeypatch):
    import calib.io.linescan as ls

    calls: list[bytes] = []
    exact = ls.parse_line
    monkeypatch.setattr(ls, "parse_line", lambda raw: calls.append(raw) or exact(raw))
    lines = [TRICKY[0], TRICKY[1], TRICKY[2], TRICKY[3], TRICKY[21], TRICKY[22], TRICKY[23], b"hello"]
    block = ls.scan_block(b"".join(f"{i}.0 ".encode() + r + b"\n" for i, r in enumerate(lines)))
    assert calls == [b"hello"] and len(block.range_m) == 7


def test_plain_t_lines_take_the_columnar_path_with_their_tags(monkeypatch):
    import calib.io.linescan as ls

    calls: list[bytes] = []
    exact = ls.parse_line
    monkeypatch.setattr(ls, "parse_line", lambda raw: calls.append(raw) or exact(raw))
    lines = [with_checksum(f"T,{i},T{i % 3},A{i % 8},{2 + i / 10:.3f},-80.00,-82.50").encode() + b"\r"
             for i in range(12)] + [b"R,5,A1,1.000,-80.00,-81.00"]
    block = ls.scan_block(b"".join(f"{i}.0 ".encode() + r + b"\n" for i, r in enumerate(lines)))
    assert calls == []
    assert block.tag.tolist() == [f"T{i % 3}" for i in range(12)] + [""]
    assert block.anchor.tolist()[:3] == ["A0", "A1", "A2"]


def test_block_boundaries_keep_every_line(tmp_path, monkeypatch):
    import calib.io.recording as rec

    path = tmp_path / "r.uwb.log"
    raws = [f"R,{i},A{i % 3},{1 + i % 7}.25,-80.00,-83.00".encode() for i in range(500)]
    _write(path, raws)
    monkeypatch.setattr(rec, "BLOCK_BYTES", 97)
    table, stats = scan_recording(path)
    assert stats.good == 500 and len(table) == 500
    np.testing.assert_array_equal(table.t_dev_ms, np.arange(500.0))


def test_a_cut_last_entry_is_a_bad_line_not_a_short_reading(tmp_path):
    path = tmp_path / "r.uwb.log"
    path.write_bytes(b"1.0 R,1,A1,1.25,-80,-81\n2.0 R,2,A1,4.")
    table, stats = scan_recording(path)
    assert table.range_m.tolist() == [1.25]
    assert stats.bad == Counter({CUT_REASON: 1})
    assert [e.raw for e in iter_recording(path)][-1] == b"R,2,A1,4."  # the bytes themselves are kept


def test_empty_block_and_empty_file(tmp_path):
    assert len(scan_block(b"").range_m) == 0
    path = tmp_path / "r.log"
    path.write_bytes(b"")
    table, stats = scan_recording(path)
    assert len(table) == 0 and stats.good == 0


def test_a_block_of_plain_r_lines_is_read_whole_as_the_exact_rules_read_it(tmp_path, monkeypatch):
    import calib.io.linescan as ls

    rng = np.random.default_rng(3)
    raws = []
    for i in range(400):
        payload = f"R,{i * 7},A{i % 5},{rng.uniform(-1, 999):.3f},{rng.uniform(-150, 0):.2f},-{rng.uniform(0, 150):.4f}"
        line = with_checksum(payload).encode() if i % 3 else payload.encode()
        raws.append(line + (b"\r" if i % 2 else b""))
    path = tmp_path / "r.uwb.log"
    _write(path, raws, t0=1_734_430_000.0)
    whole = []
    exact_whole = ls._whole_r_block
    monkeypatch.setattr(ls, "_whole_r_block", lambda *a: whole.append(1) or exact_whole(*a))
    table, stats = scan_recording(path)
    assert whole and stats.good == 400
    _same(table, stats, _exact(path))
