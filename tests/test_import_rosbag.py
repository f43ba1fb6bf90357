"""``oluc import rosbag``: bags and MCAP files written here with rosbags and mcap from a simulated walk import to the
walk's own measurements, row for row."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest
from mcap.writer import Writer as McapWriter
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from app.cli import main, run_captured
from calib.measurement import UwbTable
from calib.rosbag import FieldMap, read_bag_ranges, read_mapping_file
from calib.site import read_site
from calib.uwbcsv import format_uwb_csv, read_measurements, read_uwb_csv

# A UWB range message as drivers publish it (anchor id, range, powers, tag), registered through rosbags' typesys.
UWB_TYPE = "oluc_test_msgs/msg/UwbRange"
UWB_MSG = """std_msgs/Header header
string anchor_id
string tag_id
float64 range
float64 rss
float64 fppl
"""
COMPARED = ("t", "anchor", "range_m", "rss_dbm", "fppl_dbm")


@pytest.fixture(scope="module")
def walk(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, UwbTable]:
    """A simulated walk (run directory) and its own measurements (read from its recording)."""
    run = tmp_path_factory.mktemp("rosbag") / "walk"
    run_captured(["simulate", "venue-line", "--minutes", "0.5", "--seed", "5", "--out", str(run)])
    return run, read_measurements(run / "uwb.log")


def _store(ros1: bool = False) -> Typestore:
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(UWB_MSG, UWB_TYPE))
    return store


def _ns(t_s: float) -> int:
    return int(round(t_s * 1e9))


def _header(store: Typestore, t_s: float, frame_id: str, ros1: bool = False) -> Any:
    ns = _ns(t_s)
    stamp = store.types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
    kw = {"seq": 0} if ros1 else {}
    return store.types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id, **kw)


def _range_msg(store: Typestore, table: UwbTable, i: int, ros1: bool = False) -> Any:
    return store.types["sensor_msgs/msg/Range"](  # ROS 1's Range has no variance field
        header=_header(store, table.t_s[i], table.anchor[i], ros1), radiation_type=2, field_of_view=6.28,
        min_range=0.0, max_range=100.0, range=float(table.range_m[i]), **({} if ros1 else {"variance": 0.01}))


def _uwb_msg(store: Typestore, table: UwbTable, i: int, tag: str = "") -> Any:
    return store.types[UWB_TYPE](header=_header(store, table.t_s[i], "uwb"), anchor_id=table.anchor[i], tag_id=tag,
                                 range=float(table.range_m[i]), rss=float(table.rss_dbm[i]),
                                 fppl=float(table.fppl_dbm[i]))


def write_ros1_bag(path: Path, table: UwbTable) -> None:
    """sensor_msgs/Range with the anchor in header.frame_id, and a chatter topic the import must skip."""
    store = _store(ros1=True)
    with Writer1(path) as w:
        rng = w.add_connection("/uwb/range", "sensor_msgs/msg/Range", typestore=store)
        chat = w.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
        w.write(chat, _ns(table.t_s[0]), store.serialize_ros1(store.types["std_msgs/msg/String"](data="hi"),
                                                              "std_msgs/msg/String"))
        for i in range(len(table)):
            w.write(rng, _ns(table.t_s[i]), store.serialize_ros1(_range_msg(store, table, i, True),
                                                                 "sensor_msgs/msg/Range"))


def write_ros2_bag(path: Path, table: UwbTable, *, storage: StoragePlugin = StoragePlugin.SQLITE3,
                   tag: str = "") -> None:
    """The custom UWB range type; log times 5 ms after the header stamps (the import takes the stamps)."""
    store = _store()
    with Writer2(path, version=9, storage_plugin=storage) as w:
        conn = w.add_connection("/uwb", UWB_TYPE, typestore=store)
        for i in range(len(table)):
            w.write(conn, _ns(table.t_s[i]) + 5_000_000, store.serialize_cdr(_uwb_msg(store, table, i, tag),
                                                                             UWB_TYPE))


def write_mcap(path: Path, table: UwbTable) -> None:
    """A bare MCAP: the custom type as ROS 2 CDR with its ros2msg schema, as rosbag2 and Foxglove write it."""
    store = _store()
    msgdef, _ = store.generate_msgdef(UWB_TYPE, ros_version=2)
    with open(path, "wb") as fh:
        w = McapWriter(fh)
        w.start(profile="ros2")
        schema = w.register_schema(UWB_TYPE, "ros2msg", msgdef.encode())
        ch = w.register_channel("/uwb", "cdr", schema)
        for i in range(len(table)):
            ns = _ns(table.t_s[i])
            w.add_message(ch, log_time=ns, publish_time=ns, data=store.serialize_cdr(_uwb_msg(store, table, i),
                                                                                     UWB_TYPE))
        w.finish()


def write_mcap_ros1(path: Path, table: UwbTable) -> None:
    """A bare MCAP with ROS 1 serialised sensor_msgs/Range (ros1msg schema), as ROS 1 bag converters write it."""
    store = _store(ros1=True)
    msgdef, _ = store.generate_msgdef("sensor_msgs/msg/Range", ros_version=1)
    with open(path, "wb") as fh:
        w = McapWriter(fh)
        w.start(profile="ros1")
        ch = w.register_channel("/uwb/range", "ros1", w.register_schema("sensor_msgs/Range", "ros1msg",
                                                                          msgdef.encode()))
        for i in range(len(table)):
            ns = _ns(table.t_s[i])
            data = store.serialize_ros1(_range_msg(store, table, i, True), "sensor_msgs/msg/Range")
            w.add_message(ch, log_time=ns, publish_time=ns, data=data)
        w.finish()


def write_mcap_json(path: Path, table: UwbTable) -> None:
    """JSON messages without a header, range in millimetres: t from the log time, a mapping file for the rest."""
    with open(path, "wb") as fh:
        w = McapWriter(fh)
        w.start()
        schema = w.register_schema("uwb.Range", "jsonschema", b'{"type": "object"}')
        ch = w.register_channel("/dw1000", "json", schema)
        for i in range(len(table)):
            ns = _ns(table.t_s[i])
            msg = {"src": table.anchor[i], "dist_mm": float(table.range_m[i]) * 1000.0,
                   "power": {"rx": float(table.rss_dbm[i]), "fp": float(table.fppl_dbm[i])}}
            w.add_message(ch, log_time=ns, publish_time=ns, data=json.dumps(msg).encode())
        w.finish()


def _csv(table: UwbTable, names: tuple[str, ...] = COMPARED) -> str:
    return format_uwb_csv(UwbTable({n: table.columns[n] for n in names}))


def _import(bag: Path, out: Path, *extra: str) -> UwbTable:
    report = json.loads(run_captured(["import", "rosbag", str(bag), "--out", str(out), "--json", *extra]))
    assert report["rows"] == {"uwb.csv": len(read_uwb_csv(out / "uwb.csv"))}
    return read_uwb_csv(out / "uwb.csv")


WRITERS: dict[str, tuple[Callable[[Path, UwbTable], None], str, tuple[str, ...]]] = {
    "ros1": (write_ros1_bag, "walk.bag", ("t", "anchor", "range_m")),  # sensor_msgs/Range has no powers
    "ros2": (write_ros2_bag, "walk_ros2", COMPARED),
    "ros2-mcap": (lambda p, t: write_ros2_bag(p, t, storage=StoragePlugin.MCAP), "walk_ros2_mcap", COMPARED),
    "mcap": (write_mcap, "walk.mcap", COMPARED),
    "mcap-ros1": (write_mcap_ros1, "walk_ros1.mcap", ("t", "anchor", "range_m")),
}


@pytest.mark.parametrize("kind", list(WRITERS))
def test_bag_imports_to_the_walks_own_measurements(walk: tuple[Path, UwbTable], tmp_path: Path, kind: str) -> None:
    run, own = walk
    write, name, compared = WRITERS[kind]
    write(tmp_path / name, own)
    got = _import(tmp_path / name, tmp_path / "out", "--site", str(run / "site.toml"))
    assert len(got) == len(own) > 500
    assert _csv(got, compared) == _csv(own, compared)
    assert set(got.columns) == set(compared)  # no tag column: one tag
    assert read_site(tmp_path / "out" / "site.toml").anchors.keys() == read_site(run / "site.toml").anchors.keys()


def test_json_mcap_with_a_mapping_file(walk: tuple[Path, UwbTable], tmp_path: Path) -> None:
    _, own = walk
    write_mcap_json(tmp_path / "j.mcap", own)
    (tmp_path / "map.toml").write_text('topics = ["/dw1000"]\nrange_scale = 0.001\ntag = "T7"\n[fields]\n'
                                       'anchor = "src"\nrange_m = "dist_mm"\nrss_dbm = "power.rx"\n'
                                       'fppl_dbm = "power.fp"\n')
    got = _import(tmp_path / "j.mcap", tmp_path / "out", "--mapping", str(tmp_path / "map.toml"))
    np.testing.assert_allclose(got.range_m, own.range_m, rtol=0, atol=1e-12)  # mm * 0.001: not always exact
    rounded = UwbTable({**got.columns, "range_m": np.round(got.range_m, 9)})
    assert _csv(rounded) == _csv(own)
    assert set(got.tag.tolist()) == {"T7"}


def test_tag_field_and_log_time(walk: tuple[Path, UwbTable], tmp_path: Path) -> None:
    _, own = walk
    write_ros2_bag(tmp_path / "b", own, tag="T2")
    got = read_bag_ranges(tmp_path / "b", FieldMap(fields={"t": "log_time"}))
    assert set(got.tag.tolist()) == {"T2"}
    np.testing.assert_allclose(got.t_s, own.t_s + 0.005, rtol=0, atol=1e-9)


def test_command_line_overrides_the_mapping_file(tmp_path: Path) -> None:
    (tmp_path / "map.toml").write_text('topics = ["/a"]\nrange_scale = 0.01\n[fields]\nanchor = "x"\n')
    base = read_mapping_file(tmp_path / "map.toml")
    assert base == FieldMap(("/a",), {"anchor": "x"}, 0.01, "")
    (tmp_path / "bad.toml").write_text('[fields]\nanchor = "x"\nspeed = "v"\n')
    assert main(["import", "rosbag", "x.bag", "--out", str(tmp_path / "o"), "--mapping",
                 str(tmp_path / "bad.toml")]) == 2


def _one_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0, err
    return err


def test_bad_input_is_one_line_naming_file_and_field(walk: tuple[Path, UwbTable], tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    _, own = walk
    bag = tmp_path / "walk.bag"
    write_ros1_bag(bag, own.select(np.arange(20)))
    out = str(tmp_path / "out")
    assert main(["import", "rosbag", str(bag), "--out", out, "--topic", "/nope"]) == 2
    err = _one_line(capsys)
    assert "walk.bag" in err and "no topic '/nope'" in err and "/uwb/range" in err
    assert main(["import", "rosbag", str(bag), "--out", out, "--field", "rss_dbm=signal"]) == 2
    err = _one_line(capsys)
    assert "walk.bag column 'rss_dbm'" in err and "no field 'signal'" in err
    assert main(["import", "rosbag", str(bag), "--out", out, "--topic", "/chatter"]) == 2
    assert "no field for 'anchor'" in _one_line(capsys)
    corrupt = tmp_path / "corrupt.bag"
    corrupt.write_bytes(bag.read_bytes()[:600])
    assert main(["import", "rosbag", str(corrupt), "--out", out]) == 2
    assert "corrupt.bag: cannot read the bag" in _one_line(capsys)
    cut = tmp_path / "cut.mcap"
    write_mcap(tmp_path / "whole.mcap", own.select(np.arange(20)))
    cut.write_bytes((tmp_path / "whole.mcap").read_bytes()[:700])
    assert main(["import", "rosbag", str(cut), "--out", out]) == 2
    assert "cut.mcap: cannot read the MCAP file" in _one_line(capsys)
    assert main(["import", "rosbag", str(tmp_path / "none.bag"), "--out", out]) == 2
    assert "none.bag: no such file" in _one_line(capsys)
    assert main(["import", "hanyang", str(tmp_path), "--out", out, "--topic", "/uwb"]) == 2
    assert "are for `import rosbag`" in _one_line(capsys)
    assert not Path(out).exists()
