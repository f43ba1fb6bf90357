"""Training labels from motion capture: the true antenna-to-antenna distance of every UWB range (paper sec. III-B).

Pipeline (:func:`label_measurements`): bind each UWB tag and anchor to a mocap rigid body and its antenna lever arm
(:func:`resolve_rig`), align the clocks (:mod:`calib.labelling.clock`, or a given offset or clock), interpolate the tag's pose
at each range's measurement instant on the mocap clock (linear position, slerp orientation, never extrapolated; a
sample inside a mocap gap longer than ``max_gap_s`` is dropped and counted), and label ``true_range_m``, ``nlos``
(0 or 1 per session as in the paper, or from the site's obstacle boxes) and ``group``. With obstacle geometry, the
clock is aligned a second time without the ranges that cross a box.

Binding a UWB id X (tag or anchor) to a body, first match wins:

1. an explicit ``bodies`` entry ``X -> body``, else the site's ``[mocap]`` table (``anchor_bodies = {X = body}``,
   ``tag_bodies = {X = body}``, or ``tag_body = body`` for a session with one tag), as the simulator writes it;
2. a ``[lever_arms_m]`` key ``"<body>/X"`` naming a body of the take (one body carrying several radios, as MILUV's
   quadrotors carry two tags);
3. a body named X, or ``Tag X`` / ``Anchor X`` in any spacing and case (``TagT1``, ``Anchor_1``, ``anchor 1``);
4. for a session with one tag: a body named ``Tag``, else the one body left once the anchors took theirs.

The antenna sits at ``[lever_arms_m]["<body>/X"]``, else ``[lever_arms_m]["<body>"]``, else the body's pivot.
Anchors with a body are surveyed: their antenna position is the median over the take (they stand still), and that
survey can be written into the site file (:func:`site_with_survey`); anchors without a body come from ``[anchors]``.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field, replace
from typing import Literal, Mapping

import numpy as np
from numpy.typing import NDArray

from calib.errors import AlignmentError, InputError
from calib.io.mocap import MocapTake
from calib.io.site import Site
from calib.labelling.clock import AlignmentResult, ClockModel, LinkRanges, align_clocks
from calib.records.measurement import UwbTable
from calib.records.pose import PoseTrack, rotate

log = logging.getLogger(__name__)

NlosMode = Literal[0, 1, "geometry"]
# An anchor that drifts more than this over the take was bumped or is not an anchor: worth a warning.
_ANCHOR_SPREAD_WARN_M = 0.01


@dataclass(frozen=True, eq=False)
class AntennaTrack:
    """One radio's antenna on a rigid body: the body's track and the lever arm (3,) m in the body frame."""

    body: str
    track: PoseTrack
    lever_arm_m: NDArray[np.float64]

    def positions_at(self, t_mocap_s: NDArray[np.float64], *, max_gap_s: float) -> tuple[NDArray, NDArray]:
        """Antenna positions (M, 3), site frame, at mocap times (M,), and a validity mask (M,).

        Invalid (NaN rows): outside the track's span (no extrapolation), or between two tracked frames further
        apart than ``max_gap_s``.
        """
        t = np.asarray(t_mocap_s, dtype=np.float64).reshape(-1)
        p = np.full((len(t), 3), np.nan)
        valid = gap_mask(self.track.t_s, t, max_gap_s=max_gap_s)
        if np.any(valid):
            at = self.track.interpolate(t[valid])
            p[valid] = at.points_site(self.lever_arm_m)
        return p, valid


def gap_mask(t_track_s: NDArray[np.float64], t_s: NDArray[np.float64], *, max_gap_s: float) -> NDArray[np.bool_]:
    """True where ``t_s`` lies inside the track's span and its bracketing frames are at most ``max_gap_s`` apart."""
    t = np.asarray(t_s, dtype=np.float64)
    n = len(t_track_s)
    if n < 2:
        return np.zeros(len(t), dtype=bool)
    inside = np.isfinite(t) & (t >= t_track_s[0]) & (t <= t_track_s[-1])
    hi = np.clip(np.searchsorted(t_track_s, np.where(inside, t, t_track_s[0]), side="right"), 1, n - 1)
    lo = hi - 1
    exact = t_track_s[lo] == t  # a sample on a tracked frame needs no neighbour
    return inside & (exact | (t_track_s[hi] - t_track_s[lo] <= max_gap_s))


@dataclass(frozen=True)
class AnchorSurvey:
    """An anchor's antenna from its rigid body: median position (3,) m, site frame; spread = max distance of the
    per-frame positions from the median (m); n = tracked frames used."""

    body: str
    p_site: NDArray[np.float64]
    spread_m: float
    n: int


@dataclass(frozen=True, eq=False)
class Rig:
    """Where every radio's antenna is: tags move (tracks), anchors stand (positions, site frame, metres)."""

    tags: Mapping[str, AntennaTrack]
    anchors_site: Mapping[str, NDArray[np.float64]]
    survey: Mapping[str, AnchorSurvey] = field(default_factory=dict)


@dataclass(frozen=True)
class LabelReport:
    """What labelling did. Samples: n_in read, n_labelled written; n_outside_mocap dropped for lying outside the tag's
    mocap span (never extrapolated), n_in_gap dropped inside a mocap gap longer than max_gap_s."""

    n_in: int
    n_labelled: int
    n_outside_mocap: int
    n_in_gap: int
    clock: ClockModel
    alignment: AlignmentResult | None
    rig: Rig
    max_gap_s: float
    latency_s: float = 0.0
    agreement_fraction: float = math.nan  # labelled ranges within 0.3 m of true range + their link's median bias


def _norm_name(name: str) -> str:
    return re.sub(r"[\s_\-]+", "", name).lower()


def _find_body(uwb_id: str, kind: str, take: MocapTake, site: Site, bodies: Mapping[str, str]) -> str | None:
    if uwb_id in bodies:
        name = bodies[uwb_id]
        if name not in take.bodies:
            raise InputError(f"mocap body '{name}' given for {kind} '{uwb_id}' is not in the take", path=take.source)
        return name
    for key in site.lever_arms_m:
        if "/" in key:
            body, radio = key.rsplit("/", 1)
            if radio == uwb_id and body in take.bodies:
                return body
    if uwb_id in take.bodies:
        return uwb_id
    wanted = {_norm_name(uwb_id), _norm_name(kind + uwb_id)}
    hits = [b for b in take.bodies if _norm_name(b) in wanted]
    if len(hits) > 1:
        raise InputError(f"{kind} '{uwb_id}' matches several mocap bodies {hits}: say which with --body",
                         path=take.source)
    return hits[0] if hits else None


def _lever_arm(site: Site, body: str, uwb_id: str) -> NDArray[np.float64]:
    for key in (f"{body}/{uwb_id}", body):
        if key in site.lever_arms_m:
            return np.asarray(site.lever_arms_m[key], dtype=np.float64).reshape(3)
    return np.zeros(3)


def survey_anchor(body: str, track: PoseTrack, lever_arm_m: NDArray[np.float64]) -> AnchorSurvey:
    """The antenna position of a standing anchor: the median over its tracked frames (robust to a few bad ones)."""
    if len(track) == 0:
        raise InputError(f"anchor body '{body}' is never tracked")
    pts = track.points_site(lever_arm_m)
    med = np.median(pts, axis=0)
    spread = float(np.max(np.linalg.norm(pts - med, axis=1)))
    return AnchorSurvey(body, med, spread, len(track))


def _site_bindings(site: Site, tag_ids: list[str]) -> dict[str, str]:
    """UWB id -> mocap body from the site's optional ``[mocap]`` table."""
    table = site.extra.get("mocap", {})
    if not isinstance(table, Mapping):
        raise InputError("must be a table", column="mocap")
    out: dict[str, str] = {}
    for key in ("anchor_bodies", "tag_bodies"):
        value = table.get(key, {})
        if not isinstance(value, Mapping) or not all(isinstance(v, str) for v in value.values()):
            raise InputError("must be a table of id = \"body\"", column=f"mocap.{key}")
        out.update({str(k): v for k, v in value.items()})
    tag_body = table.get("tag_body")
    if tag_body is not None:
        if not isinstance(tag_body, str):
            raise InputError("must be a body name", column="mocap.tag_body")
        if len(tag_ids) == 1:
            out.setdefault(tag_ids[0], tag_body)
    return out


def resolve_rig(
    take: MocapTake,
    site: Site,
    *,
    tag_ids: list[str],
    anchor_ids: list[str],
    bodies: Mapping[str, str] | None = None,
) -> Rig:
    """Bind tags and anchors to mocap bodies and lever arms (rules in the module docstring).

    Raises InputError for a tag without a body, or an anchor with neither a body nor an ``[anchors]`` entry.
    """
    bodies = {**_site_bindings(site, tag_ids), **dict(bodies or {})}
    anchors: dict[str, NDArray[np.float64]] = {}
    survey: dict[str, AnchorSurvey] = {}
    claimed: set[str] = set()
    for a in anchor_ids:
        body = _find_body(a, "Anchor", take, site, bodies)
        if body is not None:
            s = survey_anchor(body, take.bodies[body], _lever_arm(site, body, a))
            survey[a] = s
            anchors[a] = s.p_site
            claimed.add(body)
            if s.spread_m > _ANCHOR_SPREAD_WARN_M:
                log.warning("anchor %s (body %s) moves by up to %.3f m over the take", a, body, s.spread_m)
            if a in site.anchors:
                moved = float(np.linalg.norm(site.anchors[a] - s.p_site))
                if moved > _ANCHOR_SPREAD_WARN_M:
                    log.warning("anchor %s: mocap survey lies %.3f m from site.toml's position", a, moved)
        elif a in site.anchors:
            anchors[a] = np.asarray(site.anchors[a], dtype=np.float64)
        else:
            raise InputError(
                f"anchor '{a}' has neither a mocap body (name it '{a}' or 'Anchor{a}', or give --body {a}=NAME) "
                "nor a position in [anchors]", path=take.source,
            )
    tags: dict[str, AntennaTrack] = {}
    for tag in tag_ids:
        body = _find_body(tag, "Tag", take, site, bodies) if (tag or tag in bodies) else None
        if body is None and len(tag_ids) == 1:
            named = [b for b in take.bodies if _norm_name(b) == "tag"]
            left = [b for b in take.bodies if b not in claimed]
            body = named[0] if len(named) == 1 else (left[0] if len(left) == 1 else None)
        if body is None:
            shown = f"tag '{tag}'" if tag else "the tag"
            raise InputError(
                f"no mocap body for {shown} among {sorted(take.bodies)}: name it 'Tag', or give --body "
                f"{tag or 'TAG'}=NAME", path=take.source,
            )
        if body in claimed:
            raise InputError(f"mocap body '{body}' is bound to an anchor and to {tag or 'the tag'}", path=take.source)
        tags[tag] = AntennaTrack(body, take.bodies[body], _lever_arm(site, body, tag))
    return Rig(tags, anchors, survey)


def site_with_survey(site: Site, rig: Rig) -> Site:
    """The site with surveyed anchors' antenna positions replacing (or adding to) ``[anchors]``."""
    anchors = dict(site.anchors)
    for a, s in rig.survey.items():
        anchors[a] = np.asarray(s.p_site, dtype=np.float64)
    return replace(site, anchors=anchors)


def _links(uwb: UwbTable) -> tuple[list[tuple[str, str]], NDArray[np.intp]]:
    keys = list(zip(uwb.tag.tolist(), uwb.anchor.tolist()))
    names = sorted(set(keys))
    index = {k: i for i, k in enumerate(names)}
    return names, np.asarray([index[k] for k in keys], dtype=np.intp)


def true_ranges(
    rig: Rig, t_mocap_s: NDArray[np.float64], tags: NDArray, anchors: NDArray, *, max_gap_s: float,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """(M,) antenna-to-antenna distance (m) per sample at mocap times, and the mask of samples it exists for."""
    t = np.asarray(t_mocap_s, dtype=np.float64).reshape(-1)
    out = np.full(len(t), np.nan)
    valid = np.zeros(len(t), dtype=bool)
    tags = np.asarray(tags, dtype=object)
    anchors = np.asarray(anchors, dtype=object)
    for tag, ant in rig.tags.items():
        m = tags == tag
        if not np.any(m):
            continue
        p, ok = ant.positions_at(t[m], max_gap_s=max_gap_s)
        ids, inv = np.unique(anchors[m].astype(str), return_inverse=True)
        p_ids = np.array([rig.anchors_site[a] for a in ids.tolist()], dtype=np.float64).reshape(-1, 3)
        out[m] = np.linalg.norm(p - p_ids[inv.reshape(-1)], axis=1)
        valid[m] = ok
    return out, valid


@dataclass(frozen=True)
class Box:
    """An obstacle: a box with centre (3,) m, site frame, full extents ``size`` (3,) m along its own axes, turned
    ``yaw_deg`` about the site's z axis."""

    name: str
    center: NDArray[np.float64]
    size: NDArray[np.float64]
    yaw_deg: float = 0.0


def _vec3(value: object, where: str) -> NDArray[np.float64]:
    if (not isinstance(value, (list, tuple)) or len(value) != 3
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
        raise InputError("must be a list of 3 finite numbers", column=where)
    return np.asarray(value, dtype=np.float64)


def _box(spec: object, name: str, where: str) -> Box:
    if not isinstance(spec, Mapping):
        raise InputError("must be a table", column=where)
    # The simulator writes center_m/size_m (calib.sim.geometry.Box.to_toml); center/size are accepted too.
    center_key = "center_m" if "center_m" in spec else "center"
    size_key = "size_m" if "size_m" in spec else "size"
    if center_key in spec and size_key in spec:
        center = _vec3(spec[center_key], f"{where}.{center_key}")
        size = _vec3(spec[size_key], f"{where}.{size_key}")
    elif "min" in spec and "max" in spec:
        lo, hi = _vec3(spec["min"], f"{where}.min"), _vec3(spec["max"], f"{where}.max")
        center, size = 0.5 * (lo + hi), hi - lo
    else:
        raise InputError("an obstacle needs center_m and size_m, or min and max", column=where)
    if np.any(size < 0):
        raise InputError("a box cannot have a negative size", column=where)
    yaw = spec.get("yaw_deg", 0.0)
    if isinstance(yaw, bool) or not isinstance(yaw, (int, float)) or not math.isfinite(yaw):
        raise InputError(f"{yaw!r} is not a finite number", column=f"{where}.yaw_deg")
    return Box(str(spec.get("name", name)), center, size, float(yaw))


# People (the simulator's bystanders and standing people, the walker's own body) have no shape in the site file and
# mostly move: geometry labels cannot judge them, so their keys are skipped, with a warning.
_PEOPLE_KEYS = ("people", "persons", "bodies", "walkers", "bystanders", "standing_people_xy")


def obstacle_boxes(obstacles: Mapping[str, object]) -> list[Box]:
    """The site's ``[obstacles]`` as boxes.

    Accepted: a list ``boxes = [{name, material, center_m, size_m, yaw_deg}, ...]`` (what the simulator writes), or
    one table per obstacle ``[obstacles.<name>]`` with ``center_m`` and ``size_m`` (or ``center``/``size``, or ``min``
    and ``max`` corners) and an optional ``yaw_deg`` about z. Other keys of an entry (material, thickness) are kept for
    the simulator. People (``people``, ``bystanders``, ``standing_people_xy``) are skipped with a warning: geometry
    labels see only the boxes, never a body (the walker's own included).
    """
    boxes = []
    for key, value in obstacles.items():
        where = f"obstacles.{key}"
        if key in _PEOPLE_KEYS:
            log.warning("site %s: people are not used for geometry NLoS labels (no shape, mostly moving)", where)
            continue
        if isinstance(value, list):
            boxes += [_box(v, f"{key}[{i}]", f"{where}[{i}]") for i, v in enumerate(value)]
        else:
            boxes.append(_box(value, str(key), where))
    return boxes


def segments_blocked(p0_site: NDArray, p1_site: NDArray, boxes: list[Box]) -> NDArray[np.bool_]:
    """(M,) True where the segment p0 -> p1 ((M, 3) each, site frame) passes through any box (slab test)."""
    p0 = np.asarray(p0_site, dtype=np.float64).reshape(-1, 3)
    p1 = np.asarray(p1_site, dtype=np.float64).reshape(-1, 3)
    hit = np.zeros(len(p0), dtype=bool)
    for box in boxes:
        c, s = math.cos(math.radians(box.yaw_deg)), math.sin(math.radians(box.yaw_deg))
        rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # site -> box axes
        a = (p0 - box.center) @ rot.T
        d = (p1 - p0) @ rot.T
        half = 0.5 * box.size
        t_lo = np.zeros(len(p0))
        t_hi = np.ones(len(p0))
        for k in range(3):
            dk = d[:, k]
            par = np.abs(dk) < 1e-12
            with np.errstate(divide="ignore", invalid="ignore"):
                ta = (-half[k] - a[:, k]) / dk
                tb = (half[k] - a[:, k]) / dk
            lo = np.where(par, -np.inf, np.minimum(ta, tb))
            hi = np.where(par, np.inf, np.maximum(ta, tb))
            # A segment parallel to a slab and outside it never enters the box.
            outside = par & (np.abs(a[:, k]) > half[k])
            t_lo = np.maximum(t_lo, lo)
            t_hi = np.where(outside, -np.inf, np.minimum(t_hi, hi))
        hit |= t_lo <= t_hi
    return hit


def _blocked(rig: Rig, boxes: list[Box], uwb: UwbTable, t_mocap_s: NDArray, *, max_gap_s: float) -> NDArray:
    """(N,) True where the tag-anchor segment at each sample's mocap time crosses a box (False without a pose)."""
    p_tag = np.full((len(uwb), 3), np.nan)
    for tag, ant in rig.tags.items():
        m = uwb.tag == tag
        p_tag[m], _ = ant.positions_at(t_mocap_s[m], max_gap_s=max_gap_s)
    p_anchor = np.array([rig.anchors_site[a] for a in uwb.anchor.tolist()], dtype=np.float64).reshape(-1, 3)
    # A segment with a NaN end fails every slab test, so a sample without a pose is never called blocked.
    return segments_blocked(p_tag, p_anchor, boxes)


_AGREE_M = 0.3


def _agreement(labelled: UwbTable) -> float:
    """Share of ranges within _AGREE_M of true range + their link's median bias: a check on a given clock."""
    bias = labelled.bias_m
    ok = np.zeros(len(labelled), dtype=bool)
    keys = np.asarray([f"{t}|{a}" for t, a in zip(labelled.tag.tolist(), labelled.anchor.tolist())], dtype=object)
    for k in set(keys.tolist()):
        m = keys == k
        ok[m] = np.abs(bias[m] - np.median(bias[m])) <= _AGREE_M
    return float(ok.mean()) if len(ok) else math.nan


def _power_covariates(uwb: UwbTable) -> NDArray[np.float64] | None:
    """RSS and FPPL and their squares, where measured: the DW1000's range bias follows the received level (and a
    waved tag's level follows its antenna pattern), so modelling it leaves the clock a cleaner residual."""
    cols = [uwb.get(name) for name in ("rss_dbm", "fppl_dbm") if uwb.has(name)]
    if not cols:
        return None
    # Centred before squaring: a level of -85 +- 5 dBm squared is all but collinear with the level itself.
    centred = [c - np.nanmedian(c) for c in cols]
    return np.column_stack(cols + [c * c for c in centred])


def _auto_alignment(
    uwb: UwbTable, rig: Rig, boxes: list[Box], t_measured: NDArray[np.float64], *, max_gap_s: float,
) -> AlignmentResult:
    """The clock from the data (:func:`calib.labelling.clock.align_clocks`), with the tag's pose for the bias model; ranges
    through a known obstacle are left out of a second pass."""
    link_names, link = _links(uwb)
    tag_of_link = [k[0] for k in link_names]
    p_anchor_link = np.array([rig.anchors_site[k[1]] for k in link_names], dtype=np.float64).reshape(-1, 3)
    links_of_tag = {tag: np.flatnonzero([t == tag for t in tag_of_link]) for tag in rig.tags}

    def distance_fn(t_mocap_s: NDArray, li: NDArray) -> NDArray:
        out = np.full(len(t_mocap_s), np.nan)
        for tag, ant in rig.tags.items():
            m = np.isin(li, links_of_tag[tag])
            if np.any(m):
                p, _ = ant.positions_at(t_mocap_s[m], max_gap_s=max_gap_s)
                out[m] = np.linalg.norm(p - p_anchor_link[li[m]], axis=1)
        return out

    # The tag's pose, for the alignment's model of the range bias (calib.labelling.clock.TagPoseFn).
    def tag_pose_fn(t_mocap_s: NDArray, li: NDArray) -> tuple[NDArray, NDArray]:
        p_out = np.full((len(t_mocap_s), 3), np.nan)
        u_out = np.full((len(t_mocap_s), 3), np.nan)
        for tag, ant in rig.tags.items():
            m = np.flatnonzero(np.isin(li, links_of_tag[tag]))
            if len(m) == 0:
                continue
            p, ok = ant.positions_at(t_mocap_s[m], max_gap_s=max_gap_s)
            m, p = m[ok], p[ok]
            if len(m) == 0:
                continue
            to_anchor = p_anchor_link[li[m]] - p
            to_anchor /= np.maximum(np.linalg.norm(to_anchor, axis=1, keepdims=True), 1e-9)
            p_out[m] = p
            q = ant.track.interpolate(t_mocap_s[m]).q_xyzw
            # the inverse rotation takes site vectors into the tag's body frame
            u_out[m] = rotate(q, to_anchor, inverse=True)
        return p_out, u_out

    spans = [(a.track.t_s[0], a.track.t_s[-1]) for a in rig.tags.values() if len(a.track)]
    if not spans:
        raise AlignmentError("the tag's rigid body is never tracked in the mocap take")
    span = (float(min(s[0] for s in spans)), float(max(s[1] for s in spans)))
    names = [f"{t}|{a}" if t else a for t, a in link_names]
    covariates = _power_covariates(uwb)
    first_path = uwb.get("fppl_dbm") if uwb.has("fppl_dbm") else None
    ranges = LinkRanges(t_measured, link, uwb.range_m, covariates=covariates, first_path_dbm=first_path)
    alignment = align_clocks(ranges, distance_fn, link_names=names, mocap_span_s=span, tag_pose_fn=tag_pose_fn)
    if boxes:
        # Ranges through a known obstacle carry its excess delay, no clock signal: align again without them.
        blocked = _blocked(rig, boxes, uwb, alignment.clock.mocap_from_host(t_measured), max_gap_s=max_gap_s)
        if np.sum(~blocked) >= 0.2 * len(uwb):
            alignment = align_clocks(replace(ranges, exclude=blocked), distance_fn, link_names=names,
                                     mocap_span_s=span, tag_pose_fn=tag_pose_fn)
    return alignment


def _outside_tracks(rig: Rig, tag: NDArray, t_mocap_s: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Samples before the first or after the last frame of their tag's track: never extrapolated."""
    outside = np.zeros(len(tag), dtype=bool)
    for name, ant in rig.tags.items():
        m = tag == name
        if len(ant.track) == 0:
            outside |= m
            continue
        outside |= m & ((t_mocap_s < ant.track.t_s[0]) | (t_mocap_s > ant.track.t_s[-1]))
    return outside


def _groups(table: UwbTable, session: str, several_tags: bool) -> list[str]:
    """``<session>/<anchor>``, or ``<session>/<tag>/<anchor>`` with several tags."""
    prefix = f"{session}/" if session else ""
    pairs = zip(table.tag.tolist(), table.anchor.tolist())
    return [f"{prefix}{t}/{a}" if several_tags else f"{prefix}{a}" for t, a in pairs]


@dataclass(frozen=True)
class LabelOptions:
    """How :func:`label_measurements` labels.

    time_offset_s: host-minus-mocap clock offset (no drift); clock: a full clock model instead (offset and drift,
    e.g. a previous alignment's); neither aligns automatically (:func:`calib.labelling.clock.align_clocks`).
    latency_s: how long after the radio's measurement the host stamps it (serial and USB). Each range is labelled at
    its measurement instant, ``clock.mocap_from_host(t - latency_s)``. Automatic alignment finds that instant from
    the data whatever latency is given; the latency only splits it into the clock offset and itself.
    nlos: 0 or 1 for the whole session (the paper's protocol), or "geometry" from the site's obstacles.
    session: the ``group`` prefix; groups are ``<session>/<anchor>`` (``<session>/<tag>/<anchor>`` with several tags).
    max_gap_s: ranges inside a mocap gap longer than this are dropped. bodies: UWB id -> mocap rigid body.
    """

    time_offset_s: float | None = None
    nlos: NlosMode = 0
    session: str = ""
    max_gap_s: float = 0.05
    bodies: Mapping[str, str] | None = None
    clock: ClockModel | None = None
    latency_s: float = 0.0

    def __post_init__(self) -> None:
        if not (self.max_gap_s > 0 and math.isfinite(self.max_gap_s)):
            raise ValueError(f"max_gap_s must be a positive number, got {self.max_gap_s!r}")
        if self.nlos not in (0, 1, "geometry"):
            raise ValueError(f"nlos must be 0, 1 or 'geometry', got {self.nlos!r}")
        if not math.isfinite(self.latency_s):
            raise ValueError("latency_s must be finite")
        if self.time_offset_s is not None and self.clock is not None:
            raise ValueError("give time_offset_s or clock, not both")
        if self.time_offset_s is not None and not math.isfinite(self.time_offset_s):
            raise ValueError("time_offset_s must be finite")


def label_measurements(
    uwb: UwbTable, take: MocapTake, site: Site, options: LabelOptions = LabelOptions(),
) -> tuple[UwbTable, LabelReport]:
    """Label UWB ranges with mocap truth.

    uwb: measurements with host times ``t``; take: rigid-body tracks (site frame, mocap clock).
    Returns the labelled rows (dropped ones counted in the report, never silently) and the report.
    Raises AlignmentError when the streams do not overlap or do not agree; InputError for unusable inputs.
    """
    nlos, max_gap_s, latency_s = options.nlos, options.max_gap_s, options.latency_s
    if len(uwb) == 0:
        raise InputError("no UWB measurements to label", path=uwb.source)
    t_host = uwb.t_s
    if not np.all(np.isfinite(t_host)):
        k = int(np.flatnonzero(~np.isfinite(t_host))[0])
        raise InputError(f"row {k + 1}: labelling needs a host time for every measurement", path=uwb.source,
                         column="t")
    if nlos == "geometry" and not site.obstacles:
        raise InputError("--nlos geometry needs an [obstacles] table in the site file", column="obstacles")
    boxes = obstacle_boxes(site.obstacles) if nlos == "geometry" else []  # bad geometry fails before any work
    tag_ids = sorted(set(uwb.tag.tolist()))
    anchor_ids = sorted(set(uwb.anchor.tolist()))
    rig = resolve_rig(take, site, tag_ids=tag_ids, anchor_ids=anchor_ids, bodies=options.bodies)

    t_measured = t_host - latency_s  # on the host clock
    alignment = None
    clock = options.clock
    if clock is None and options.time_offset_s is not None:
        clock = ClockModel(float(options.time_offset_s))
    elif clock is None:
        alignment = _auto_alignment(uwb, rig, boxes, t_measured, max_gap_s=max_gap_s)
        clock = alignment.clock

    t_mocap = clock.mocap_from_host(t_measured)
    true_m, valid = true_ranges(rig, t_mocap, uwb.tag, uwb.anchor, max_gap_s=max_gap_s)
    outside = _outside_tracks(rig, uwb.tag, t_mocap)
    in_gap = ~valid & ~outside
    n_valid = int(valid.sum())
    if n_valid == 0:
        raise AlignmentError(
            f"no UWB sample falls inside the tag's mocap track at clock offset {clock.offset_s:.3f} s "
            f"(host {t_host.min():.3f}..{t_host.max():.3f} s, mocap {take.span_s()[0]:.3f}..{take.span_s()[1]:.3f} s):"
            " the streams do not overlap"
        )
    out = uwb.select(valid)
    if nlos == "geometry":
        nlos_lab = _blocked(rig, boxes, out, t_mocap[valid], max_gap_s=max_gap_s).astype(np.int8)
    else:
        nlos_lab = np.full(len(out), int(nlos), dtype=np.int8)
    groups = _groups(out, options.session, len(tag_ids) > 1)
    out = out.with_columns(true_range_m=true_m[valid], nlos=nlos_lab, group=groups)
    agree = _agreement(out)
    if alignment is None and agree < 0.5:
        log.warning(
            "only %.0f %% of the labelled ranges lie within %g m of their true range (plus the link's median bias) "
            "at the given clock: is the offset right? (--time-offset auto estimates it)",
            100 * agree, _AGREE_M,
        )
    report = LabelReport(
        len(uwb), n_valid, int(outside.sum()), int(in_gap.sum()), clock, alignment, rig, max_gap_s, latency_s,
        agree,
    )
    if report.n_outside_mocap or report.n_in_gap:
        log.info(
            "dropped %d sample(s) outside the mocap span and %d inside mocap gaps > %.3f s",
            report.n_outside_mocap, report.n_in_gap, max_gap_s,
        )
    return out, report
