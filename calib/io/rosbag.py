"""UWB ranges from ROS 1 bags, ROS 2 bags (sqlite3 or MCAP storage) and bare MCAP files, as a :class:`UwbTable`.

Which topics and which message fields hold the measurement is a :class:`FieldMap`; the built-in shapes:

- ``sensor_msgs/Range`` (ROS 1 or 2): the anchor id in ``header.frame_id``, the range in ``range`` (metres);
- any other message type (a UWB range message): the first field present of each list in :data:`GENERIC_FIELDS`
  (``anchor_id``/``anchor``, ``range``/``range_m``/``distance``, ``rss``/``rss_dbm``, ``fppl``/``fppl_dbm``,
  ``tag_id``/``tag``), top level.

``t`` is ``header.stamp`` where the message has a header, else the time the bag logged the message. Values stored as
float32 (``sensor_msgs/Range.range``) are read as the shortest decimal that float32 holds (8.792, not
8.79199981689453), so that a range the radio reported with 3 decimals comes back as written.
"""

from __future__ import annotations

import json
import logging
import math
import re
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from calib.errors import InputError
from calib.io.uwbcsv import LIMITS
from calib.records.measurement import UwbTable

log = logging.getLogger(__name__)

# The table's columns a mapping may fill, and the message field paths tried for each when none is given.
COLUMNS = ("t", "anchor", "range_m", "rss_dbm", "fppl_dbm", "tag")
GENERIC_FIELDS: dict[str, tuple[str, ...]] = {
    "anchor": ("anchor_id", "anchor", "anchorId"),
    "range_m": ("range_m", "range", "distance"),
    "rss_dbm": ("rss_dbm", "rss", "rx_power_dbm", "rx_power"),
    "fppl_dbm": ("fppl_dbm", "fppl", "fp_power_dbm", "fp_power"),
    "tag": ("tag_id", "tag", "tagId"),
}
RANGE_TYPE_FIELDS: dict[str, str] = {"anchor": "header.frame_id", "range_m": "range"}
LOG_TIME = "log_time"  # a ``t`` path: the time the bag logged the message
_REQUIRED = ("anchor", "range_m")
_FLOAT32_MAX = float(np.finfo(np.float32).max)
_CONTROL = re.compile(r"[\x00-\x1f\x7f]")


@dataclass(frozen=True)
class FieldMap:
    """Where each column comes from: topics (empty: every topic whose messages fit the mapping), a dotted field path
    per column (None: the built-in shape's), ``range_scale`` (range_m = field * scale, e.g. 0.001 for mm) and ``tag``
    (the tag id when no field gives one)."""

    topics: tuple[str, ...] = ()
    fields: dict[str, str] = field(default_factory=dict)
    range_scale: float = 1.0
    tag: str = ""

    def __post_init__(self) -> None:
        unknown = set(self.fields) - set(COLUMNS)
        if unknown:
            raise ValueError(f"unknown column(s) {sorted(unknown)}: one of {', '.join(COLUMNS)}")
        if not (math.isfinite(self.range_scale) and self.range_scale > 0):
            raise ValueError(f"range_scale must be a positive number, got {self.range_scale}")


@dataclass(frozen=True)
class BagMessage:
    """One decoded message: topic, message type (``pkg/msg/Type`` or ``pkg/Type``), log time (ns) and the message
    (a rosbags dataclass or, for JSON channels, a dict)."""

    topic: str
    msgtype: str
    log_time_ns: int
    msg: Any


def bag_format(path: Path) -> str:
    """'ros1' (``*.bag``), 'ros2' (a folder with ``metadata.yaml``, or a file in one) or 'mcap' (``*.mcap``)."""
    if path.is_dir():
        if (path / "metadata.yaml").exists():
            return "ros2"
        raise InputError("a folder that is not a ROS 2 bag (no metadata.yaml)", path=path)
    if not path.exists():
        raise InputError("no such file", path=path)
    if path.suffix == ".bag":
        return "ros1"
    if (path.parent / "metadata.yaml").exists():
        return "ros2"
    if path.suffix == ".mcap":
        return "mcap"
    raise InputError("not a bag: expected a ROS 1 *.bag, a ROS 2 bag folder or an *.mcap file", path=path)


def _type_key(msgtype: str) -> str:
    """``sensor_msgs/msg/Range`` and ``sensor_msgs/Range`` alike."""
    parts = msgtype.split("/")
    return f"{parts[0]}/{parts[-1]}" if len(parts) >= 2 else msgtype


def _lookup(msg: Any, path: str) -> tuple[bool, Any]:
    cur = msg
    for name in path.split("."):
        if isinstance(cur, dict):
            if name not in cur:
                return False, None
            cur = cur[name]
        elif hasattr(cur, name):
            cur = getattr(cur, name)
        else:
            return False, None
    return True, cur


def resolve_fields(sample: BagMessage, mapping: FieldMap) -> dict[str, str]:
    """The field path of each column for this topic, found on its first message. Missing required field: an
    InputError naming the topic and the field (not raised for paths the user did not give: the caller skips)."""
    paths: dict[str, str] = {}
    if _type_key(sample.msgtype) == "sensor_msgs/Range":
        paths.update(RANGE_TYPE_FIELDS)
    else:
        for col, candidates in GENERIC_FIELDS.items():
            found = next((c for c in candidates if _lookup(sample.msg, c)[0]), None)
            if found is not None:
                paths[col] = found
    if "t" not in mapping.fields:
        paths["t"] = "header.stamp" if _lookup(sample.msg, "header.stamp")[0] else LOG_TIME
    paths.update(mapping.fields)
    return paths


def _seconds(value: Any, where: str) -> float:
    """A ROS time (sec + nanosec / nsec) or a number of seconds."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    ok_s, sec = _lookup(value, "sec")
    ok_n, nsec = _lookup(value, "nanosec")
    if not ok_n:
        ok_n, nsec = _lookup(value, "nsec")
    if not (ok_s and ok_n):
        raise ValueError(f"{where} is not a time (sec and nanosec) nor a number")
    return (int(sec) * 1_000_000_000 + int(nsec)) / 1e9


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{where} is not a number ({type(value).__name__})")
    v = float(value)
    if not abs(v) <= _FLOAT32_MAX:  # beyond float32 (or not finite): no float32 field, and numpy would warn
        return v
    f32 = np.float32(v)
    if float(f32) == v:  # a float32 field: its shortest decimal, as the radio reported it
        v = float(np.format_float_positional(f32, unique=True, trim="-"))
    return v


def _ident(value: Any, where: str) -> str:
    """An anchor or tag id as the UWB CSV holds it: a non-empty string or integer without control characters."""
    if isinstance(value, (bytes, bytearray)):
        value = value.decode("utf-8", "replace")
    if isinstance(value, bool) or not isinstance(value, (str, int, np.integer)):
        raise ValueError(f"{where} is {'a float' if isinstance(value, float) else type(value).__name__}, not an id")
    text = str(value)
    if _CONTROL.search(text):
        raise ValueError(f"{where}: id {text[:40]!r} holds a control character")
    return text


class _Columns:
    def __init__(self, path: Path, mapping: FieldMap) -> None:
        self.path, self.mapping = path, mapping
        self.values: dict[str, list] = {c: [] for c in COLUMNS}
        self.present: set[str] = set()

    def add(self, m: BagMessage, paths: dict[str, str], index: int) -> None:
        row: dict[str, Any] = {}
        for col, fpath in paths.items():
            where = f"topic {m.topic} message {index} field '{fpath}'"
            if col == "t" and fpath == LOG_TIME:
                row["t"] = m.log_time_ns / 1e9
                continue
            ok, value = _lookup(m.msg, fpath)
            if not ok:
                raise InputError(f"topic {m.topic} message {index} ({m.msgtype}) has no field '{fpath}'",
                                 path=self.path, column=col)
            try:
                row[col] = (_seconds(value, where) if col == "t" else
                            _ident(value, where) if col in ("anchor", "tag") else _number(value, where))
            except ValueError as exc:
                raise InputError(str(exc), path=self.path, column=col) from None
        row["range_m"] = row["range_m"] * self.mapping.range_scale
        for col in ("t", "range_m", "rss_dbm", "fppl_dbm"):
            if col in row and not math.isfinite(row[col]):
                raise InputError(f"topic {m.topic} message {index} field '{paths[col]}': {row[col]} is not a "
                                 "finite number", path=self.path, column=col)
            # What the UWB CSV reader refuses is refused here, so that the import writes a file OLUC can read.
            lo, hi, unit = LIMITS.get(col, (-math.inf, math.inf, ""))
            if col in row and not lo <= row[col] <= hi:
                raise InputError(f"topic {m.topic} message {index} field '{paths[col]}': {row[col]:g} is out of "
                                 f"[{lo:g}, {hi:g}] {unit}: not a value a DW1000 reports", path=self.path, column=col)
        if "anchor" in row and not row["anchor"]:
            raise InputError(f"topic {m.topic} message {index} field '{paths['anchor']}': the anchor id is empty",
                             path=self.path, column="anchor")
        if not row.get("tag"):
            row["tag"] = self.mapping.tag
        for col in COLUMNS:
            value = row.get(col, math.nan)
            self.values[col].append(value)
            if col in row:
                self.present.add(col)

    def table(self, source: str) -> UwbTable:
        cols = {c: v for c, v in self.values.items() if c in self.present or c in _REQUIRED}
        if not any(self.values["tag"]):  # one tag, no id: no column, as `oluc import` writes a one-tag walk
            cols.pop("tag", None)
        return UwbTable.from_arrays(extra=None, source=source, **cols)


def read_bag_ranges(path: str | Path, mapping: FieldMap = FieldMap()) -> UwbTable:
    """The UWB ranges of a bag, sorted by t (stable: ties keep the bag's order). Bad input (unreadable or corrupt bag,
    unknown topic, a field the mapping names that a message lacks) is an InputError naming the file and field."""
    p = Path(path)
    fmt = bag_format(p)
    messages = iter_bag_messages(p, fmt, mapping.topics)
    cols = _Columns(p, mapping)
    resolved: dict[str, dict[str, str] | None] = {}
    counts: dict[str, int] = {}
    for m in messages:
        if m.topic not in resolved:
            resolved[m.topic] = _topic_paths(p, m, mapping)
        paths = resolved[m.topic]
        if paths is None:
            continue
        counts[m.topic] = counts.get(m.topic, 0) + 1
        cols.add(m, paths, counts[m.topic])
    if not counts:
        seen = ", ".join(f"{t}" for t in resolved) or "none"
        raise InputError(f"no topic holds UWB range messages the mapping fits (topics with messages: {seen}); "
                         "name one with --topic and its fields with --field", path=p)
    log.info("%s: %s", p, ", ".join(f"{t} {n} messages" for t, n in counts.items()))
    table = cols.table(str(p))
    t = table.t_s
    order = np.argsort(t, kind="stable")
    return table if np.all(order == np.arange(len(t))) else table.select(order)


def _topic_paths(path: Path, sample: BagMessage, mapping: FieldMap) -> dict[str, str] | None:
    paths = resolve_fields(sample, mapping)
    missing = [c for c in _REQUIRED if c not in paths]
    if missing:
        if mapping.topics:  # a topic the user named must fit
            col = missing[0]
            raise InputError(f"topic {sample.topic} ({sample.msgtype}) has no field for '{col}'; tried "
                             f"{', '.join(GENERIC_FIELDS[col])}: give it with --field {col}=PATH", path=path,
                             column=col)
        log.info("%s: topic %s (%s) skipped: no %s field", path, sample.topic, sample.msgtype, " or ".join(missing))
        return None
    return paths


def iter_bag_messages(path: Path, fmt: str, topics: tuple[str, ...]) -> Iterator[BagMessage]:
    """Every message of ``topics`` (all where empty), decoded; a topic the bag lacks is an InputError."""
    if fmt == "mcap":
        return _iter_mcap(path, topics)
    return _iter_rosbags(path, topics)


def _check_topics(path: Path, wanted: tuple[str, ...], have: set[str]) -> None:
    for t in wanted:
        if t not in have:
            raise InputError(f"no topic '{t}' in the bag (topics: {', '.join(sorted(have)) or 'none'})", path=path)


def _iter_rosbags(path: Path, topics: tuple[str, ...]) -> Iterator[BagMessage]:
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    try:
        with AnyReader([path], default_typestore=get_typestore(Stores.LATEST)) as reader:
            have = {c.topic for c in reader.connections}
            _check_topics(path, topics, have)
            conns = [c for c in reader.connections if not topics or c.topic in topics]
            for conn, t_ns, raw in reader.messages(connections=conns):
                yield BagMessage(conn.topic, conn.msgtype, int(t_ns), reader.deserialize(raw, conn.msgtype))
    except InputError:
        raise
    except _corrupt_errors(AnyReaderError) as exc:
        raise InputError(f"cannot read the bag: {_reason(exc)}", path=path) from None


def _corrupt_errors(*own: type[BaseException]) -> tuple[type[BaseException], ...]:
    """What the readers raise on a cut or corrupt file, beside their own error classes ``own``: struct and value
    errors from a record whose lengths lie, rosbags' serde and typesys errors from a message that is not its type."""
    from rosbags.rosbag1 import ReaderError as ReaderError1
    from rosbags.rosbag2 import ReaderError as ReaderError2
    from rosbags.serde import SerdeError
    from rosbags.typesys import TypesysError

    return (*own, ReaderError1, ReaderError2, SerdeError, TypesysError, struct.error, ValueError, KeyError,
            IndexError, EOFError, UnicodeDecodeError)





def _reason(exc: BaseException) -> str:
    text = " ".join(str(a) for a in exc.args) or type(exc).__name__
    return text.splitlines()[0] if text else type(exc).__name__


def _iter_mcap(path: Path, topics: tuple[str, ...]) -> Iterator[BagMessage]:
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            summary = reader.get_summary()
            if summary is not None and topics:
                _check_topics(path, topics, {c.topic for c in summary.channels.values()})
            decoder = _McapDecoder(path)
            seen: set[str] = set()
            for schema, channel, message in reader.iter_messages(topics=list(topics) or None, log_time_order=True):
                seen.add(channel.topic)
                msgtype, msg = decoder.decode(schema, channel, message.data)
                yield BagMessage(channel.topic, msgtype, int(message.log_time), msg)
            if summary is None and topics:
                _check_topics(path, tuple(t for t in topics if t not in seen), seen)
    except InputError:
        raise
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror}", path=path) from None
    except _corrupt_errors(McapError) as exc:
        raise InputError(f"cannot read the MCAP file: {_reason(exc)}", path=path) from None


class _McapDecoder:
    """MCAP channels: ROS 2 CDR (ros2msg schema), ROS 1 (ros1msg schema) through a rosbags typestore built from the
    file's own schemas, and JSON."""

    def __init__(self, path: Path) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        self.store = get_typestore(Stores.EMPTY)
        self.registered: set[int] = set()

    def decode(self, schema: Any, channel: Any, data: bytes) -> tuple[str, Any]:
        from rosbags.typesys import get_types_from_msg

        enc = channel.message_encoding
        name = schema.name if schema is not None else ""
        if enc == "json":
            return name, json.loads(data)
        if enc not in ("cdr", "ros1") or schema is None or schema.encoding not in ("ros2msg", "ros1msg"):
            raise InputError(f"topic {channel.topic}: message encoding '{enc}' is not read (ROS 2 CDR, ROS 1 or "
                             "JSON)", path=self.path)
        msgtype = name if "/msg/" in name else name.replace("/", "/msg/", 1)
        if schema.id not in self.registered:
            self.store.register(get_types_from_msg(schema.data.decode(), msgtype))
            self.registered.add(schema.id)
        if enc == "cdr":
            return msgtype, self.store.deserialize_cdr(data, msgtype)
        return msgtype, self.store.deserialize_ros1(data, msgtype)


def read_mapping_file(path: str | Path) -> FieldMap:
    """A mapping file (TOML): ``topics = [..]``, ``range_scale = 0.001``, ``tag = "T1"`` and a ``[fields]`` table
    ``column = "field.path"`` (columns: t, anchor, range_m, rss_dbm, fppl_dbm, tag; ``t = "log_time"`` for the bag's
    own time). Bad keys and values are a ConfigError naming the file, line and key."""
    from calib.io import tomlfile

    doc = tomlfile.load_toml(path)
    known = ("topics", "range_scale", "tag", "fields")
    for key in doc.data:
        if key not in known:
            raise doc.error(key, f"unknown key (one of {', '.join(known)})")
    fields = {}
    for col, value in tomlfile.table(doc, "fields", doc.data.get("fields", {})).items():
        if col not in COLUMNS:
            raise doc.error(f"fields.{col}", f"unknown column (one of {', '.join(COLUMNS)})")
        fields[col] = tomlfile.string(doc, f"fields.{col}", value)
    topics = doc.data.get("topics", [])
    if not isinstance(topics, list):
        raise doc.error("topics", "must be a list of topic names")
    scale = tomlfile.number(doc, "range_scale", doc.data.get("range_scale", 1.0), positive=True)
    return FieldMap(tuple(tomlfile.string(doc, "topics", t) for t in topics), fields, scale,
                    tomlfile.string(doc, "tag", doc.data.get("tag", "")))


def with_overrides(base: FieldMap, *, topics: tuple[str, ...] = (), fields: dict[str, str] | None = None,
                   range_scale: float | None = None, tag: str | None = None) -> FieldMap:
    """``base`` (a mapping file's) with what the command line gives on top."""
    return replace(
        base,
        topics=topics or base.topics,
        fields={**base.fields, **(fields or {})},
        range_scale=base.range_scale if range_scale is None else range_scale,
        tag=base.tag if tag is None else tag,
    )
