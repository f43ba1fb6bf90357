"""``clock.toml`` (BRIEF sec. 2): ``offset_s``, ``drift_ppm`` and ``t0_s`` of the clock model
t_host = t_mocap + offset_s + drift_ppm 1e-6 (t_mocap - t0_s); the simulator writes it, ``calib labels --clock``
reads it. Any fault is a ConfigError naming the file, line and key."""

from __future__ import annotations

import tomllib
from pathlib import Path

import tomli_w

import calib.io.tomlfile as tf
from calib.io.atomic import write_text_atomic
from calib.io.tomlfile import TomlDoc, load_toml
from calib.labelling.clock import ClockModel

# Host clocks may count Unix time (1.7e9 s); beyond about 300 years an offset or instant is no clock reading.
TIME_LIMIT_S = 1e10
# Crystals drift by tens of ppm; 1 % is far beyond any, and near -1e6 ppm mocap_from_host would divide by zero.
DRIFT_LIMIT_PPM = 1e4


def read_clock(path: str | Path) -> ClockModel:
    return clock_from_toml(load_toml(path))


def clock_from_toml(doc: TomlDoc) -> ClockModel:
    if "offset_s" not in doc.data:
        raise doc.error("offset_s", "key is missing")
    offset = tf.number(doc, "offset_s", doc.data["offset_s"], limit=TIME_LIMIT_S)
    drift = tf.number(doc, "drift_ppm", doc.data.get("drift_ppm", 0.0), limit=DRIFT_LIMIT_PPM)
    t0 = tf.number(doc, "t0_s", doc.data.get("t0_s", 0.0), limit=TIME_LIMIT_S)
    return ClockModel(offset, drift, t0)


def write_clock(clock: ClockModel, path: str | Path) -> None:
    """Write ``clock.toml``; a clock the reader would refuse is refused here, naming the key."""
    text = tomli_w.dumps({"offset_s": float(clock.offset_s), "drift_ppm": float(clock.drift_ppm),
                          "t0_s": float(clock.t0_s)})
    clock_from_toml(TomlDoc(str(path), text, tomllib.loads(text)))
    write_text_atomic(path, text)
