"""The simulator's scenarios, after the paper: the KCS lab under OptiTrack (training walks and the stationary
set), the PSITC venue walks (line, rectangle, lemniscate; 3 repeats each), the CALIT2 cubicle office loop, and a
warehouse hall with 8 anchors where many people walk at once (``hall-8``).

A scenario is built on request (:func:`get_scenario`), never at import. Repeats of a venue walk are separate
scenario names (``venue-line-1`` .. ``venue-line-3``; ``venue-line`` is repeat 1): a repeat is the same walk
walked again in the same venue, so it shares the venue's radio environment and differs in the walker's pace and
hand, the bystanders and the clocks.

Site frame: ENU metres, floor at z = 0. Anchors stand upright on tripods (antenna axis up) with the board facing
the middle of the walking area.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from calib.sim.geometry import Box, box_from_corners
from calib.sim.motion import WalkStyle, lemniscate, rounded_polygon, stadium

WalkKind = Literal["random", "path", "stationary", "aisles"]
SerialKind = Literal["R", "D"]

# A session's shortest length: the log starts a second into the take and every exchange needs the walk around it.
MIN_MINUTES = 0.5
# A tripod placement: the operator resumes the log this long after moving the tripod, pauses it this long before
# the next move, and logs at least this long in between (5 s: 50 ranges per anchor at 10 Hz).
STATIONARY_SETUP_S = 3.0
STATIONARY_STEP_AWAY_S = 2.0
STATIONARY_MIN_LOG_S = 5.0


@dataclass(frozen=True, eq=False)
class Scenario:
    """Everything that defines one simulated session. anchors_m: id -> antenna position (3,), site frame."""

    name: str
    venue: str  # seeds the venue's radio environment: scenarios of one venue share it
    description: str
    anchors_m: dict[str, tuple[float, float, float]]
    area_xy: tuple[float, float, float, float]  # where people walk: xmin, xmax, ymin, ymax
    walk: WalkKind
    style: WalkStyle = field(default_factory=WalkStyle)
    path_xy: NDArray[np.float64] | None = None  # closed path for walk == "path"
    boxes: tuple[Box, ...] = ()
    bystanders: int = 0  # other people walking about the area
    standing_people_xy: tuple[tuple[float, float], ...] = ()
    stationary_points: int = 0  # tag placements for walk == "stationary"
    mocap: bool = True
    minutes: float = 5.0  # default duration
    serial: SerialKind = "R"
    repeat: int = 1
    # walk == "aisles": the aisles' centre lines, x of those along y and y of those along x; people walk the grid.
    aisles_xy: tuple[tuple[float, ...], tuple[float, ...]] = ((), ())
    max_tags: int = 1  # how many people may carry a tag at once (simulate --tags)

    @property
    def min_minutes(self) -> float:
        """The shortest session that logs ranges: for a tripod set, every placement needs its dwell time."""
        if self.walk == "stationary":
            dwell_s = STATIONARY_SETUP_S + STATIONARY_STEP_AWAY_S + STATIONARY_MIN_LOG_S
            return max(MIN_MINUTES, self.stationary_points * dwell_s / 60.0)
        return MIN_MINUTES

    def anchor_yaw_rad(self) -> dict[str, float]:
        """Each anchor's heading: its board faces the middle of the walking area."""
        cx = (self.area_xy[0] + self.area_xy[1]) / 2.0
        cy = (self.area_xy[2] + self.area_xy[3]) / 2.0
        return {k: float(np.arctan2(cy - p[1], cx - p[0])) for k, p in self.anchors_m.items()}


def _lab_anchors() -> dict[str, tuple[float, float, float]]:
    return {"A1": (0.4, 0.4, 2.05), "A2": (8.6, 0.6, 2.25), "A3": (4.6, 6.6, 1.95)}


LAB_AREA = (1.2, 7.8, 1.0, 6.0)

# Waving the tag in the air at arm's length (the paper's training walks).
LAB_STYLE = WalkStyle(
    speed_mps=0.9, hand_forward_m=0.45, hand_right_m=0.20, hand_height_m=1.40,
    wave_m=(0.15, 0.25, 0.30), wave_hz=(0.25, 0.9), tilt_deg=40.0, yaw_deg=60.0,
)
# Holding the tag steady in front, walking a course.
COURSE_STYLE = WalkStyle(speed_mps=1.0, hand_forward_m=0.35, hand_right_m=0.12, hand_height_m=1.15)


def _lab_boards() -> tuple[Box, ...]:
    # Plywood (1.22 x 2.44 m, 18 mm) stood on edge: one sheet shading part of the lab from A1, a doubled one
    # mid-lab, and six sheets leaning together (11 cm) before A3.
    return (
        box_from_corners("board1", "plywood", (2.4, 0.55), (1.95, 1.7), thickness_m=0.018, height_m=2.44),
        box_from_corners("board2", "plywood", (4.9, 3.0), (4.9, 4.2), thickness_m=0.036, height_m=2.44),
        box_from_corners("stack", "plywood", (3.9, 5.7), (5.1, 5.7), thickness_m=0.11, height_m=2.2),
    )


def _psitc_anchors() -> dict[str, tuple[float, float, float]]:
    return {"A1": (2.5, 1.5, 1.75), "A2": (17.5, 2.0, 1.8), "A3": (10.5, 12.8, 1.7)}


PSITC_AREA = (4.0, 16.0, 3.0, 10.0)


def _psitc_boxes() -> tuple[Box, ...]:
    return (
        # A plasterboard wall with a doorway between the course and A3.
        box_from_corners("wall1", "drywall", (5.0, 11.2), (9.6, 11.2), thickness_m=0.12, height_m=2.7),
        box_from_corners("wall2", "drywall", (11.2, 11.2), (15.5, 11.2), thickness_m=0.12, height_m=2.7),
        Box("pillar1", "concrete", (15.2, 4.2, 1.5), (0.45, 0.45, 3.0)),
        Box("pillar2", "concrete", (4.6, 10.4, 1.5), (0.45, 0.45, 3.0)),
        # Plastic roadblocks, part-filled.
        Box("roadblock1", "plastic_barrier", (5.2, 3.3, 0.55), (2.0, 0.45, 1.1), 35.0),
        Box("roadblock2", "plastic_barrier", (14.6, 8.8, 0.55), (2.0, 0.45, 1.1), -25.0),
        Box("roadblock3", "plastic_barrier", (10.0, 2.4, 0.55), (2.0, 0.45, 1.1), 0.0),
        Box("roadblock4", "plastic_barrier", (10.3, 10.5, 0.55), (1.6, 0.45, 1.1), 0.0),
    )


def _calit2_anchors() -> dict[str, tuple[float, float, float]]:
    return {"A1": (0.7, 0.7, 2.0), "A2": (15.3, 0.9, 2.1), "A3": (8.5, 11.4, 1.9)}


CALIT2_AREA = (1.8, 14.2, 1.3, 10.2)


def _cubicle_cluster(name: str, x0: float, x1: float, y0: float, y1: float, dividers_x: tuple[float, ...],
                     spine: bool) -> list[Box]:
    """Partitions (1.6 m, 6 cm) round a block of cubicles, with dividers between desks."""
    kw = {"thickness_m": 0.06, "height_m": 1.6}
    walls = [
        box_from_corners(f"{name}-s", "partition", (x0, y0), (x1, y0), **kw),
        box_from_corners(f"{name}-n", "partition", (x0, y1), (x1, y1), **kw),
        box_from_corners(f"{name}-w", "partition", (x0, y0), (x0, y1), **kw),
        box_from_corners(f"{name}-e", "partition", (x1, y0), (x1, y1), **kw),
    ]
    walls += [box_from_corners(f"{name}-d{i}", "partition", (x, y0), (x, y1), **kw) for i, x in enumerate(dividers_x)]
    if spine:
        ym = (y0 + y1) / 2.0
        walls.append(box_from_corners(f"{name}-m", "partition", (x0, ym), (x1, ym), **kw))
    return walls


def _calit2_boxes() -> tuple[Box, ...]:
    boxes: list[Box] = []
    boxes += _cubicle_cluster("c1", 3.3, 12.7, 2.8, 4.7, (5.65, 8.0, 10.35), spine=True)
    boxes += _cubicle_cluster("c2", 3.3, 7.7, 6.3, 8.7, (5.5,), spine=True)
    boxes += _cubicle_cluster("c3", 9.3, 12.7, 6.3, 8.7, (11.0,), spine=True)
    boxes += _cubicle_cluster("c4", 14.3, 15.6, 2.8, 8.7, (), spine=False)
    boxes += _cubicle_cluster("c5", 0.4, 1.7, 2.8, 8.7, (), spine=False)
    boxes.append(Box("pillar", "concrete", (8.5, 5.5 - 0.9, 1.5), (0.4, 0.4, 3.0)))
    boxes.append(box_from_corners("office-wall", "drywall", (2.0, 10.9), (7.0, 10.9), thickness_m=0.12, height_m=2.7))
    return tuple(boxes)


# The hall: 30 x 20 m, 8 anchors high on the walls (corners and mid-walls, heights varied so that z stays
# observable), four double rows of stocked shelving (2.2 m, 1 m deep) with a cross-aisle in the middle. A range
# crossing a row near the tag is blocked; one along an aisle, or over a row near the anchor, is clear.
HALL_SIZE_M = (30.0, 20.0)
HALL_AREA = (1.5, 28.5, 1.5, 18.5)
HALL_SHELF_ROWS_Y = (5.0, 8.5, 12.0, 15.5)
HALL_SHELF_X = ((5.0, 13.5), (16.5, 25.0))
HALL_AISLES_XY = ((3.0, 15.0, 27.0), (3.0, 6.75, 10.25, 13.75, 17.5))
HALL_MAX_TAGS = 64


def _hall_anchors() -> dict[str, tuple[float, float, float]]:
    return {
        "A1": (0.3, 0.3, 2.8), "A2": (15.0, 0.2, 2.5), "A3": (29.7, 0.3, 2.9), "A4": (29.8, 10.0, 2.6),
        "A5": (29.7, 19.7, 2.8), "A6": (15.0, 19.8, 2.5), "A7": (0.3, 19.7, 2.9), "A8": (0.2, 10.0, 2.6),
    }


def _hall_shelving() -> tuple[Box, ...]:
    return tuple(
        box_from_corners(f"shelf{i + 1}{'ab'[j]}", "shelving", (x0, y), (x1, y), thickness_m=1.0, height_m=2.2)
        for i, y in enumerate(HALL_SHELF_ROWS_Y) for j, (x0, x1) in enumerate(HALL_SHELF_X)
    )


_VENUE_WALKS = ("line", "rectangle", "lemniscate")


def scenario_names() -> list[str]:
    """Every name :func:`get_scenario` accepts."""
    names = ["lab-los", "lab-nlos", "lab-stationary"]
    for w in _VENUE_WALKS:
        names += [f"venue-{w}"] + [f"venue-{w}-{r}" for r in (1, 2, 3)]
    return names + ["office-loop", "hall-8"]


def get_scenario(name: str) -> Scenario:
    """The scenario called ``name`` (see :func:`scenario_names`). Raises ValueError for an unknown name."""
    if name == "lab-los":
        return Scenario(
            name, "lab", "random walk in the lab, waving the tag; 3 anchors; no obstacles",
            _lab_anchors(), LAB_AREA, "random", LAB_STYLE,
        )
    if name == "lab-nlos":
        return Scenario(
            name, "lab", "random walk in the lab, waving the tag; plywood boards, a person standing before A2 and "
            "another walking about block paths",
            _lab_anchors(), LAB_AREA, "random", LAB_STYLE, boxes=_lab_boards(), standing_people_xy=((7.6, 1.5),),
            bystanders=1,
        )
    if name == "lab-stationary":
        return Scenario(
            name, "lab", "tag on a tripod at tape-measured points in the lab, the lab-nlos boards standing, so some "
            "links are blocked (a static set has both classes, as the paper's stationary-ANN needs); register (D) lines",
            _lab_anchors(), LAB_AREA, "stationary", boxes=_lab_boards(), stationary_points=12, mocap=False, serial="D",
        )
    if name == "office-loop":
        loop = rounded_polygon(
            [(2.5, 2.0), (13.5, 2.0), (13.5, 9.5), (8.5, 9.5), (8.5, 5.5), (2.5, 5.5)], radius_m=0.6, closed=True
        )
        return Scenario(
            name, "calit2", "loop through the cubicle aisles, ending where it started; no mocap",
            _calit2_anchors(), CALIT2_AREA, "path", COURSE_STYLE, path_xy=loop, boxes=_calit2_boxes(),
            bystanders=2, mocap=False, minutes=3.0,
        )
    if name == "hall-8":
        return Scenario(
            name, "hall", "people walking the aisles of a 30 x 20 m warehouse hall among stocked shelving, each "
            "with a tag (--tags N; a gateway forwards every tag's ranges); 8 anchors; no mocap",
            _hall_anchors(), HALL_AREA, "aisles", COURSE_STYLE, boxes=_hall_shelving(), mocap=False,
            aisles_xy=HALL_AISLES_XY, max_tags=HALL_MAX_TAGS,
        )
    for walk in _VENUE_WALKS:
        base = f"venue-{walk}"
        if name == base or (name.startswith(base + "-") and name[len(base) + 1 :] in ("1", "2", "3")):
            repeat = 1 if name == base else int(name[len(base) + 1 :])
            if walk == "line":
                path = stadium((5.0, 6.5), (15.0, 6.5), turn_radius_m=0.35)
            elif walk == "rectangle":
                path = rounded_polygon([(6.0, 4.0), (14.0, 4.0), (14.0, 9.0), (6.0, 9.0)], radius_m=0.6)
            else:
                path = lemniscate((10.0, 6.5), half_length_m=4.5, half_width_m=2.0)
            return Scenario(
                f"{base}-{repeat}", "psitc",
                f"{walk} walk at the PSITC venue (repeat {repeat}); walls, roadblocks, other people",
                _psitc_anchors(), PSITC_AREA, "path", COURSE_STYLE, path_xy=path, boxes=_psitc_boxes(),
                bystanders=3, repeat=repeat,
            )
    raise ValueError(f"unknown scenario {name!r}; choose one of: {', '.join(scenario_names())}")
