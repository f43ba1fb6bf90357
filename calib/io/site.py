"""Site files (``site.toml``, BRIEF sec. 2): anchors, lever arms, tags, surveyed points, evaluation window, and
(BRIEF sec. 6) each anchor's position sigma, constant range offset and range scale, each with its sigma.

The reader checks every value (a ConfigError names the file, line and key); the writer writes only what the
reader reads back to the same site.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import tomli_w
from numpy.typing import NDArray

import calib.io.tomlfile as tf
from calib.io.atomic import write_text_atomic
from calib.io.tomlfile import TomlDoc, load_toml


@dataclass(frozen=True)
class TagSpec:
    height_m: float | None = None  # fixed antenna height for 2-D tracking, site frame z


@dataclass(frozen=True, eq=False)
class Site:
    """Everything known about a venue. Positions: (3,) float64, metres, site frame (ENU unless ``frame`` says)."""

    anchors: Mapping[str, NDArray[np.float64]]
    frame: str = "ENU"
    lever_arms_m: Mapping[str, NDArray[np.float64]] = field(default_factory=dict)
    tags: Mapping[str, TagSpec] = field(default_factory=dict)
    points: Mapping[str, NDArray[np.float64]] = field(default_factory=dict)
    eval_window_s: tuple[float, float] | None = None
    obstacles: Mapping[str, Any] = field(default_factory=dict)
    extra: Mapping[str, Any] = field(default_factory=dict)  # other tables, kept through a round trip
    # BRIEF sec. 6, per anchor id (each one in ``anchors``), metres: how well its position is known, and the
    # constant range offset (antenna delay + LoS bias) to subtract from its raw ranges, with that offset's sigma.
    anchors_sigma_m: Mapping[str, float] = field(default_factory=dict)
    range_offsets_m: Mapping[str, float] = field(default_factory=dict)
    range_offsets_sigma_m: Mapping[str, float] = field(default_factory=dict)
    # Range scale, measured / true (a clock or propagation-speed error): corrected = (raw - offset) / scale. Keys are
    # anchor ids or ``default`` (every anchor without its own entry); the scale is 1 where neither is given.
    range_scale: Mapping[str, float] = field(default_factory=dict)
    range_scale_sigma: Mapping[str, float] = field(default_factory=dict)

    def anchor_ids(self) -> list[str]:
        return list(self.anchors)

    def p_anchors_site(self, ids: list[str] | None = None) -> NDArray[np.float64]:
        """(A, 3) anchor positions in the order of ``ids`` (default: file order)."""
        ids = self.anchor_ids() if ids is None else ids
        return np.array([self.anchors[i] for i in ids], dtype=np.float64).reshape(-1, 3)

    def anchor_sigma_m(self, anchor: str) -> float:
        """1-sigma of the anchor's surveyed position (``[anchors_sigma_m]``, default 0.02 m)."""
        return self.anchors_sigma_m.get(anchor, DEFAULT_ANCHOR_SIGMA_M)

    def range_offset_m(self, anchor: str) -> float:
        """The anchor's constant range offset (``[range_offsets_m]``, default 0)."""
        return self.range_offsets_m.get(anchor, 0.0)

    def range_scale_of(self, anchor: str) -> float:
        """The anchor's range scale (``[range_scale]``: its own entry, else ``default``, else 1)."""
        return self.range_scale.get(anchor, self.range_scale.get(SITE_WIDE_KEY, 1.0))

    def range_scale_sigma_of(self, anchor: str) -> float | None:
        """The 1-sigma of the anchor's range scale (``[range_scale_sigma]``: its own, else ``default``; None: not
        given)."""
        return self.range_scale_sigma.get(anchor, self.range_scale_sigma.get(SITE_WIDE_KEY))

    def tag_height_m(self, tag: str = "") -> float | None:
        if tag in self.tags:
            return self.tags[tag].height_m
        if len(self.tags) == 1:
            return next(iter(self.tags.values())).height_m
        return None


# Site coordinates are metres in a local frame: a value beyond 1,000 km is a typo or an attack, and squared
# (multilateration, the smoother) anything near 1e308 overflows to inf.
POSITION_LIMIT_M = 1e6
RANGE_OFFSET_LIMIT_M = 1000.0  # a DW1000 reports ranges up to about 1 km; a larger offset cannot be one
DEFAULT_ANCHOR_SIGMA_M = 0.02  # BRIEF sec. 6: anchors measured with a tape
RANGE_SCALE_LIMIT = 2.0  # measured / true, either way: a radio twice off in scale is a misconfiguration, not a scale
SIGMA_FLOOR = 1e-9  # the smallest sigma a site table takes (metres, or a scale's): a nanometre, a part per billion
SITE_WIDE_KEY = "default"  # in [range_scale] and [range_scale_sigma]: every anchor without an entry of its own
_PER_ANCHOR_TABLES = ("anchors_sigma_m", "range_offsets_m", "range_offsets_sigma_m", "range_scale",
                      "range_scale_sigma")


def read_site(path: str | Path) -> Site:
    """Read and check ``site.toml``; any fault is a ConfigError naming the file, line and key."""
    return site_from_toml(load_toml(path))


def site_from_toml(doc: TomlDoc) -> Site:
    data = dict(doc.data)
    frame = tf.string(doc, "frame", data.pop("frame", "ENU"))
    anchors = _positions(doc, "anchors", data.pop("anchors", None))
    if not anchors:
        raise doc.error("anchors", "needs an [anchors] table with at least one anchor")
    levers = _positions(doc, "lever_arms_m", data.pop("lever_arms_m", {}))
    points = _positions(doc, "points", data.pop("points", {}))
    tags = _tags(doc, data.pop("tags", {}))
    window = _eval_window(doc, data.pop("eval", {}))
    obstacles = tf.table(doc, "obstacles", data.pop("obstacles", {}))
    per_anchor = {
        name: _per_anchor(doc, name, data.pop(name, {}), anchors, positive=name != "range_offsets_m")
        for name in _PER_ANCHOR_TABLES
    }
    _refuse_near_misses(doc, data)
    return Site(anchors, frame, levers, tags, points, window, obstacles, data, **per_anchor)


_KNOWN_KEYS = ("frame", "anchors", "lever_arms_m", "tags", "points", "eval", "obstacles") + _PER_ANCHOR_TABLES
_NEAR_MISS_RATIO = 0.8  # difflib ratio: range_scales, range_offset_m (0.9+); rcv, miluv, demo (an importer's) far off


def _refuse_near_misses(doc: TomlDoc, unknown: Mapping[str, Any]) -> None:
    """Unknown keys are kept (an importer's own tables), but one a letter or two off a key the reader knows is a
    typo: kept, it would leave the ranges uncalibrated without a word."""
    for key in unknown:
        close = difflib.get_close_matches(key, _KNOWN_KEYS, n=1, cutoff=_NEAR_MISS_RATIO)
        if close:
            raise doc.error(key, f"'{key}' is not a site key (did you mean '{close[0]}'?)")


def _positions(doc: TomlDoc, name: str, value: Any) -> dict[str, NDArray[np.float64]]:
    if value is None:
        raise doc.error(name, "needs an [anchors] table with at least one anchor")
    items = tf.table(doc, name, value)
    return {str(k): tf.vec3(doc, f"{name}.{k}", v, limit=POSITION_LIMIT_M) for k, v in items.items()}


def _tags(doc: TomlDoc, value: Any) -> dict[str, TagSpec]:
    tags: dict[str, TagSpec] = {}
    for k, v in tf.table(doc, "tags", value).items():
        spec = tf.table(doc, f"tags.{k}", v)
        for unknown in set(spec) - {"height_m"}:
            # Keys after a [tags.X] header belong to it: a site table's key written there would be read as nothing.
            raise doc.error(f"tags.{k}.{unknown}", f"a tag's table takes only height_m, not '{unknown}'")
        h = spec.get("height_m")
        height = None if h is None else tf.number(doc, f"tags.{k}.height_m", h, limit=POSITION_LIMIT_M)
        tags[str(k)] = TagSpec(height)
    return tags


def _eval_window(doc: TomlDoc, value: Any) -> tuple[float, float] | None:
    ev = tf.table(doc, "eval", value)
    if "window_s" not in ev:
        return None
    w = ev["window_s"]
    if not isinstance(w, list) or len(w) != 2:
        raise doc.error("eval.window_s", "must be [t_start, t_end] with t_start < t_end")
    t0, t1 = (tf.number(doc, "eval.window_s", x) for x in w)
    if not t0 < t1:
        raise doc.error("eval.window_s", "must be [t_start, t_end] with t_start < t_end")
    return (t0, t1)


def _per_anchor(doc: TomlDoc, name: str, value: Any, anchors: Mapping[str, Any], *,
                positive: bool) -> dict[str, float]:
    """A table of one number per anchor (BRIEF sec. 6); every anchor it names must be in ``[anchors]``."""
    out: dict[str, float] = {}
    limit = {"anchors_sigma_m": POSITION_LIMIT_M, "range_scale": RANGE_SCALE_LIMIT,
             "range_scale_sigma": RANGE_SCALE_LIMIT}.get(name, RANGE_OFFSET_LIMIT_M)
    # The scale's bound below is the one above's reciprocal: 0.001 would stretch every range a thousandfold (and
    # 1e-300 beyond what a square can hold); a sigma's is what no survey or clock can claim, and 1e-300's
    # precision (1 / sigma^2) overflows.
    floor = 1.0 / RANGE_SCALE_LIMIT if name == "range_scale" else SIGMA_FLOOR if "sigma" in name else -math.inf
    site_wide = name.startswith("range_scale")
    for k, v in tf.table(doc, name, value).items():
        if site_wide and k == SITE_WIDE_KEY:
            if k in anchors:
                raise doc.error(f"{name}.{k}", f"'{k}' names the site-wide value here: rename anchor '{k}'")
        elif k not in anchors:
            raise doc.error(f"{name}.{k}", f"anchor '{k}' is not in [anchors]")
        value_k = tf.number(doc, f"{name}.{k}", v, limit=limit, positive=positive)
        if value_k < floor:
            raise doc.error(f"{name}.{k}", f"{v!r} is out of range ({floor:g} <= value <= {limit:g})")
        out[str(k)] = value_k
    return out


def site_to_dict(site: Site) -> dict[str, Any]:
    doc: dict[str, Any] = {"frame": site.frame}
    doc["anchors"] = {k: [float(x) for x in v] for k, v in site.anchors.items()}
    if site.lever_arms_m:
        doc["lever_arms_m"] = {k: [float(x) for x in v] for k, v in site.lever_arms_m.items()}
    if site.tags:
        doc["tags"] = {k: ({} if t.height_m is None else {"height_m": t.height_m}) for k, t in site.tags.items()}
    if site.points:
        doc["points"] = {k: [float(x) for x in v] for k, v in site.points.items()}
    if site.eval_window_s is not None:
        doc["eval"] = {"window_s": [float(site.eval_window_s[0]), float(site.eval_window_s[1])]}
    if site.obstacles:
        doc["obstacles"] = dict(site.obstacles)
    for name in _PER_ANCHOR_TABLES:
        values = getattr(site, name)
        if values:
            doc[name] = {k: float(v) for k, v in values.items()}
    for k, v in site.extra.items():
        doc.setdefault(k, v)
    return doc


def write_site(site: Site, path: str | Path) -> None:
    """Write ``site.toml``; a site the reader would refuse (an anchor at NaN, say) is refused here, naming the key."""
    text = tomli_w.dumps(site_to_dict(site))
    site_from_toml(TomlDoc(str(path), text, tomllib.loads(text)))
    write_text_atomic(path, text)
