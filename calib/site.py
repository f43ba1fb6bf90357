"""Site files (``site.toml``, BRIEF sec. 2): anchors, lever arms, tags, surveyed points, evaluation window."""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import tomli_w
from numpy.typing import NDArray

from calib.atomic import write_text_atomic
from calib.errors import InputError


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

    def anchor_ids(self) -> list[str]:
        return list(self.anchors)

    def p_anchors_site(self, ids: list[str] | None = None) -> NDArray[np.float64]:
        """(A, 3) anchor positions in the order of ``ids`` (default: file order)."""
        ids = self.anchor_ids() if ids is None else ids
        return np.array([self.anchors[i] for i in ids], dtype=np.float64).reshape(-1, 3)

    def tag_height_m(self, tag: str = "") -> float | None:
        if tag in self.tags:
            return self.tags[tag].height_m
        if len(self.tags) == 1:
            return next(iter(self.tags.values())).height_m
        return None


def _vec3(value: Any, *, path: str, key: str) -> NDArray[np.float64]:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise InputError("must be a list of 3 numbers [x, y, z]", path=path, column=key)
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InputError(f"{v!r} is not a finite number", path=path, column=key)
        out.append(float(v))
    return np.array(out)


def read_site(path: str | Path) -> Site:
    path_s = str(path)
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror}", path=path_s) from None
    except tomllib.TOMLDecodeError as exc:
        # Python 3.11's tomllib puts the position only in the message: "... (at line 3, column 6)".
        m = re.search(r"\(at line (\d+), column (\d+)\)", str(exc))
        line = int(m.group(1)) if m else None
        reason = re.sub(r"\s*\(at line \d+, column \d+\)", "", str(exc))
        col = f" (column {m.group(2)})" if m else ""
        raise InputError(f"not valid TOML: {reason}{col}", path=path_s, line=line) from None
    frame = doc.pop("frame", "ENU")
    if not isinstance(frame, str):
        raise InputError("must be a string", path=path_s, column="frame")
    anchors_raw = doc.pop("anchors", None)
    if not isinstance(anchors_raw, dict) or not anchors_raw:
        raise InputError("needs an [anchors] table with at least one anchor", path=path_s, column="anchors")
    anchors = {str(k): _vec3(v, path=path_s, key=f"anchors.{k}") for k, v in anchors_raw.items()}
    levers = {str(k): _vec3(v, path=path_s, key=f"lever_arms_m.{k}") for k, v in doc.pop("lever_arms_m", {}).items()}
    points = {str(k): _vec3(v, path=path_s, key=f"points.{k}") for k, v in doc.pop("points", {}).items()}
    tags: dict[str, TagSpec] = {}
    for k, v in doc.pop("tags", {}).items():
        if not isinstance(v, dict):
            raise InputError("must be a table", path=path_s, column=f"tags.{k}")
        h = v.get("height_m")
        if h is not None and (isinstance(h, bool) or not isinstance(h, (int, float)) or not math.isfinite(h)):
            raise InputError(f"{h!r} is not a finite number", path=path_s, column=f"tags.{k}.height_m")
        tags[str(k)] = TagSpec(None if h is None else float(h))
    window = None
    ev = doc.pop("eval", {})
    if "window_s" in ev:
        w = ev["window_s"]
        if (
            not isinstance(w, list) or len(w) != 2
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in w) or not w[0] < w[1]
        ):
            raise InputError("must be [t_start, t_end] with t_start < t_end", path=path_s, column="eval.window_s")
        window = (float(w[0]), float(w[1]))
    obstacles = doc.pop("obstacles", {})
    return Site(anchors, frame, levers, tags, points, window, obstacles, doc)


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
    for k, v in site.extra.items():
        doc.setdefault(k, v)
    return doc


def write_site(site: Site, path: str | Path) -> None:
    write_text_atomic(path, tomli_w.dumps(site_to_dict(site)))
