from __future__ import annotations

import numpy as np
import pytest

from calib.errors import InputError
from calib.io.protocol import with_checksum
from calib.io.recording import RecordingWriter, iter_recording, scan_recording
from calib.io.uwbcsv import read_measurements

LINES = [
    with_checksum("R,100,A1,3.25,-80.50,-83.00").encode() + b"\r",
    b"\x00\xffgarbage\x01",
    b"R,200,A2,4.00,-81.00,-90.00",
    b"D,300,A3,5.00,8000,9000,7000,6000,1000,64\r",
    b"R,400,A1,3.3",  # cut off by a disconnect
]


def test_recording_keeps_every_byte_and_reads_as_measurements(tmp_path):
    path = tmp_path / "walk.uwb.log"
    with RecordingWriter(path) as w:
        for i, raw in enumerate(LINES):
            w.write(10.0 + i * 0.1, raw)
    entries = iter_recording(path)
    assert [e.raw for e in entries] == LINES
    np.testing.assert_allclose([e.t_host_s for e in entries], [10.0, 10.1, 10.2, 10.3, 10.4])
    table = read_measurements(path)
    assert table.anchor.tolist() == ["A1", "A2", "A3"]
    np.testing.assert_allclose(table.t_s, [10.0, 10.2, 10.3])
    np.testing.assert_allclose(table.t_dev_ms, [100, 200, 300])
    assert np.isfinite(table.rss_dbm).all() and np.isfinite(table.fppl_dbm).all()


def test_recording_appends(tmp_path):
    path = tmp_path / "r.log"
    with RecordingWriter(path) as w:
        w.write(1.0, b"a")
    with RecordingWriter(path) as w:
        w.write(2.0, b"b")
    assert [e.raw for e in iter_recording(path)] == [b"a", b"b"]


def test_entry_cut_mid_write_is_kept(tmp_path):
    path = tmp_path / "r.log"
    path.write_bytes(b"1.0 R,1,A1,1.00,-80,-81\n2.0 R,2,A1,1.0")
    assert [e.raw for e in iter_recording(path)] == [b"R,1,A1,1.00,-80,-81", b"R,2,A1,1.0"]


@pytest.mark.parametrize(
    ("data", "line"),
    [(b"1.0 ok\nnotime\n", 2), (b"1.0 ok\nabc line\n", 2), (b"2.0 a\n1.0 b\n", 2), (b"inf x\n", 1), (b"nan x\n", 1),
     (b"1 a\n\n", 2), (b"1.0 a\n2.0 b\n1.5 c", 3)],
)
def test_bad_time_prefix_names_the_line(tmp_path, data, line):
    path = tmp_path / "r.log"
    path.write_bytes(data)
    with pytest.raises(InputError) as exc:
        scan_recording(path)
    assert exc.value.line == line and exc.value.column == "t"
