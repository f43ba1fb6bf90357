"""MILUV (decargroup, IJRR 2025), obstacle experiments, in its published layout -> OLUC run directories.

Layout read: ``SRC/config/{anchors.yaml,tags.yaml,experiments.csv}`` and, per experiment, ``SRC/<experiment>/
timeshift.yaml`` and ``SRC/<experiment>/<robot>/{uwb_range.csv,mocap.csv}``.

Written, per experiment and robot, a run directory ``OUT/<experiment>/<robot>/``:

- ``uwb.csv``: the robot's tag-to-anchor ranges. ``range_m`` = ``range_raw`` (the radio's DS-TWR range);
  MILUV's calibrated ``range`` stays as ``range_miluv_m`` and its ``std`` as ``range_std_miluv_m``.
  ``fppl_dbm`` = ``fpp1``, the first-path power (dBm) of signal 1 of the DS-TWR exchange (initiator -> target),
  measured at the target; every tag-to-anchor row here is initiated by the tag, so that is the anchor's reception.
  ``fpp2`` (signal 2, the response, measured at the initiator: the tag) stays as ``fpp2_dbm``. No RSS is recorded,
  so ``rss_dbm`` is empty and PM cannot be derived. ``true_range_m`` = MILUV's ``gt_range``. ``nlos`` is empty
  (see :func:`import_dataset`). ``t`` = MILUV ``timestamp`` in seconds.
  Tag-to-tag ranges are set aside and counted, not written.
- ``mocap/<robot>.pose.csv``: the robot body's Vicon pose from ``mocap.csv``.
- ``site.toml``: the six anchors of the experiment's constellation and the robot's tag lever arms.

Clock: every MILUV CSV of one experiment was shifted by that experiment's earliest ROS header stamp, so
``timestamp`` is seconds since that instant on the ROS clock, the same origin for all robots, mocap and UWB alike
(gt_range, interpolated from mocap at the UWB stamps, is reproduced exactly from the written files: one clock). ``timeshift.yaml`` holds that origin as Unix time (``timeshift_s`` + ``timeshift_ns`` ns). It
is not applied: ``t`` stays relative (small numbers, full float precision), and the origin goes into ``site.toml``
(``[miluv] timeshift_s/timeshift_ns``) so that Unix time = timeshift_s + 1e-9 timeshift_ns + t.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tomli_w
from numpy.typing import NDArray

from calib.atomic import make_dirs, write_text_atomic
from calib.csvtext import read_records
from calib.errors import InputError
from calib.importers import ImportReport
from calib.measurement import UwbTable
from calib.pose import PoseTrack, check_unit_quaternions, float_block, read_pose_csv, write_pose_csv
from calib.site import Site, read_site, site_to_dict
from calib.uwbcsv import read_uwb_csv, write_uwb_csv
from calib.yamlfile import YamlDoc, load_yaml

log = logging.getLogger(__name__)

_UWB_COLUMNS = ("timestamp", "from_id", "to_id", "range", "range_raw", "fpp1", "fpp2", "gt_range", "std")
_MOCAP_COLUMNS = (
    "timestamp",
    "pose.position.x", "pose.position.y", "pose.position.z",
    "pose.orientation.x", "pose.orientation.y", "pose.orientation.z", "pose.orientation.w",
)
# Experiments that config/experiments.csv does not list, with the anchor constellation they were flown in. The data
# README places cirObstaclesOneTag_1_static_0 in set "0"; the import confirms it by recomputing gt_range from
# mocap, lever arms and those anchors (a few mm, see the report).
_UNLISTED_CONSTELLATIONS = {"cirObstaclesOneTag_1_static_0": "0"}
# Which anchors the obstacles stand in front of, per the MILUV devkit's LOS/NLOS example (not config/): noted only.
_DEVKIT_OBSTACLES = "anchor 1 styrofoam, anchor 3 plastic, anchor 4 wood"


@dataclass(frozen=True)
class _Experiment:
    name: str
    constellation: str
    num_robots: int | None
    num_tags_per_robot: int | None


def _read_columns(path: Path, names: tuple[str, ...]) -> tuple[dict[str, NDArray[np.float64]], NDArray[np.int64]]:
    """The named columns of a CSV as float arrays, and the file line of each row; InputError on any bad cell."""
    path_s = str(path)
    header, records = read_records(path, names)
    idx = [header.index(n) for n in names]
    arr = float_block(records, idx, names, path=path_s)
    lines = [line for line, _ in records]
    lines_arr = np.asarray(lines, dtype=np.int64)
    t = arr[:, names.index("timestamp")] if "timestamp" in names else None
    if t is not None and len(t) > 1 and np.any(np.diff(t) < 0):
        k = int(np.flatnonzero(np.diff(t) < 0)[0]) + 1
        raise InputError("time goes backwards", path=path_s, line=int(lines_arr[k]), column="timestamp")
    return {n: arr[:, i] for i, n in enumerate(names)}, lines_arr


def _vector(doc: YamlDoc, value: object, *key: str) -> NDArray[np.float64]:
    """A 3-vector entry: MILUV writes ``"[x, y, z]"`` as a string; a YAML list of numbers is taken too."""
    if isinstance(value, str):
        inner = value.strip()
        if not (inner.startswith("[") and inner.endswith("]")):
            raise doc.error(f"'{value}' is not a list of numbers", *key)
        inner = inner[1:-1]
        parts = [p for p in re.split(r"[\s,]+", inner.strip()) if p]
    elif isinstance(value, list):
        inner, parts = ", ".join(map(str, value)), value
    else:
        raise doc.error(f"'{value}' is not a list of numbers", *key)
    try:
        vec = np.array([float(p) for p in parts], dtype=np.float64)
    except (TypeError, ValueError):
        raise doc.error(f"'{inner}' is not a list of numbers", *key) from None
    if vec.shape != (3,) or not np.all(np.isfinite(vec)):
        raise doc.error(f"'{inner}' is not 3 finite numbers", *key)
    return vec


def _read_vector_map(path: Path) -> dict[str, dict[str, NDArray[np.float64]]]:
    """MILUV's two-level YAML of 3-vectors (``anchors.yaml``, ``tags.yaml``): ``group: {id: "[x, y, z]"}``."""
    doc = load_yaml(path)
    if not isinstance(doc.data, dict) or not doc.data:
        raise doc.error("no entries" if doc.data is None else "expected top-level keys ('name:')")
    out: dict[str, dict[str, NDArray[np.float64]]] = {}
    for group, entries in doc.data.items():
        if entries is None:
            entries = {}
        if not isinstance(entries, dict):
            raise doc.error("expected indented 'id: \"[x, y, z]\"' entries under a key", group)
        out[str(group)] = {str(k): _vector(doc, v, group, k) for k, v in entries.items()}
    return out


def _read_timeshift(path: Path) -> tuple[int, int]:
    doc = load_yaml(path)
    expected = "expected 'timeshift_s: <int>' or 'timeshift_ns: <int>'"
    if not isinstance(doc.data, dict):
        raise doc.error(expected)
    for key, value in doc.data.items():
        if key not in ("timeshift_s", "timeshift_ns") or isinstance(value, bool) or not isinstance(value, int):
            raise doc.error(expected, key)
    for key in ("timeshift_s", "timeshift_ns"):
        if key not in doc.data:
            raise doc.error("key is missing", column=key)
    return doc.data["timeshift_s"], doc.data["timeshift_ns"]


def _read_experiments(path: Path) -> dict[str, _Experiment]:
    header, records = read_records(path, ("experiment", "anchor_constellation"))

    def cell(cells: list[str], key: str) -> str:
        return cells[header.index(key)].strip() if key in header else ""

    def as_int(cells: list[str], key: str, line: int) -> int | None:
        text = cell(cells, key)
        if text == "":
            return None
        try:
            return int(text)
        except ValueError:
            raise InputError(f"'{text}' is not an integer", path=path, line=line, column=key) from None

    return {
        cell(cells, "experiment"): _Experiment(
            cell(cells, "experiment"), cell(cells, "anchor_constellation"),
            as_int(cells, "num_robots", line), as_int(cells, "num_tags_per_robot", line),
        )
        for line, cells in records
    }


def _id_key(s: str) -> tuple:
    """Ids in numeric order where they are numbers (MILUV's are), else by name."""
    return (0, int(s), "") if s.isdigit() else (1, 0, s)


def _id_str(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else repr(float(x))


def _fmt(x: NDArray) -> list[str]:
    return [repr(float(v)) for v in x]


def _stats(x: NDArray) -> tuple[float, float]:
    x = x[np.isfinite(x)]
    return float(np.mean(x)), float(math.sqrt(np.mean(x * x)))


def _site_text(site: Site, header: list[str]) -> str:
    return "".join(f"# {h}\n" if h else "#\n" for h in header) + "\n" + tomli_w.dumps(site_to_dict(site))


def import_dataset(src: Path, out: Path) -> ImportReport:
    """Import every experiment folder of a MILUV copy into ``out/<experiment>/<robot>/``.

    ``nlos`` stays empty: the data README says some anchors stand behind styrofoam, plastic and wood, but config/
    does not say which, and MILUV gives no per-measurement line-of-sight label. (The devkit's LOS/NLOS example names
    anchors 1, 3, 4 for one experiment; that is noted in the report and in site.toml, never turned into labels.)
    """
    src, out = Path(src), Path(out)
    config = src / "config"
    anchor_sets = _read_vector_map(config / "anchors.yaml")
    tag_arms = _read_vector_map(config / "tags.yaml")
    experiments = _read_experiments(config / "experiments.csv")
    tag_owner = {tag: robot for robot, arms in tag_arms.items() for tag in arms}
    report = ImportReport("miluv")
    exp_dirs = sorted(p for p in src.iterdir() if p.is_dir() and p.name != "config")
    if not exp_dirs:
        raise InputError("no experiment folders beside config/", path=src)
    all_bias: list[NDArray] = []
    all_bias_miluv: list[NDArray] = []
    for exp_dir in exp_dirs:
        exp = experiments.get(exp_dir.name)
        if exp is None:
            if exp_dir.name not in _UNLISTED_CONSTELLATIONS:
                raise InputError(
                    f"experiment '{exp_dir.name}' is not in config/experiments.csv", path=config / "experiments.csv"
                )
            exp = _Experiment(exp_dir.name, _UNLISTED_CONSTELLATIONS[exp_dir.name], None, None)
            report.notes.append(
                f"{exp.name}: not in config/experiments.csv; anchor constellation '{exp.constellation}' assumed "
                "(data README), checked against gt_range below"
            )
        if exp.constellation not in anchor_sets:
            raise InputError(
                f"anchor constellation '{exp.constellation}' of {exp.name} is not in anchors.yaml",
                path=config / "anchors.yaml",
            )
        timeshift = _read_timeshift(exp_dir / "timeshift.yaml")
        robot_dirs = sorted(p for p in exp_dir.iterdir() if p.is_dir())
        if exp.num_robots is not None and exp.num_robots != len(robot_dirs):
            report.notes.append(
                f"{exp.name}: experiments.csv says {exp.num_robots} robots, the folder holds {len(robot_dirs)}"
            )
        for robot_dir in robot_dirs:
            bias, bias_miluv = _import_run(
                exp, robot_dir, out / exp.name / robot_dir.name,
                anchors=anchor_sets[exp.constellation], tag_arms=tag_arms, tag_owner=tag_owner,
                timeshift=timeshift, report=report,
            )
            all_bias.append(bias)
            all_bias_miluv.append(bias_miluv)
    bias = np.concatenate(all_bias)
    mean, rmse = _stats(bias)
    mean_c, rmse_c = _stats(np.concatenate(all_bias_miluv))
    n_t2t = report.dropped["tag-to-tag range (set aside)"]
    report.notes.append(
        f"all runs: {len(bias)} tag-to-anchor rows written, {n_t2t} tag-to-tag rows set aside; raw bias "
        f"(range_m - true_range_m) mean {mean:.3f} m, RMSE {rmse:.3f} m; MILUV calibrated range mean {mean_c:.3f} m, "
        f"RMSE {rmse_c:.3f} m"
    )
    report.notes.append(
        "t: MILUV timestamp, s since the experiment's earliest ROS stamp (timeshift.yaml, Unix time); "
        "timeshift not applied, kept in site.toml [miluv]"
    )
    report.notes.append(
        "fppl_dbm = fpp1 (first path of the tag's poll, received at the anchor); fpp2 (the anchor's response, "
        "received at the tag) kept as fpp2_dbm; rss_dbm empty (not recorded)"
    )
    report.notes.append(
        "nlos empty: config/ does not say which anchors stand behind the obstacles "
        f"(the MILUV devkit's LOS/NLOS example names {_DEVKIT_OBSTACLES}; not applied)"
    )
    return report


@dataclass(frozen=True, eq=False)
class _RobotRanges:
    """A robot's tag-to-anchor rows of uwb_range.csv: which rows, their tag and anchor, and what was set aside."""

    keep: NDArray[np.bool_]
    tags: list[str]
    anchors: list[str]
    n_tag_to_tag: int
    n_tag_initiated: int


def _robot_ranges(
    exp: _Experiment, robot: str, from_ids: list[str], to_ids: list[str], lines: NDArray, *,
    anchors: dict[str, NDArray[np.float64]], tag_owner: dict[str, str], path: Path,
) -> _RobotRanges:
    keep = np.zeros(len(lines), dtype=bool)
    tags: list[str] = []
    anchor_ids: list[str] = []
    n_t2t = 0
    for k, (a, b) in enumerate(zip(from_ids, to_ids)):
        if a in tag_owner and b in tag_owner:
            n_t2t += 1
            continue
        if a in tag_owner and b in anchors:
            tag, anchor = a, b
        elif b in tag_owner and a in anchors:
            tag, anchor = b, a
        else:
            bad = "from_id" if a not in tag_owner and a not in anchors else "to_id"
            raise InputError(
                f"id '{a if bad == 'from_id' else b}' is neither a tag (tags.yaml) nor an anchor of set "
                f"'{exp.constellation}'", path=path, line=int(lines[k]), column=bad,
            )
        if tag_owner[tag] != robot:
            raise InputError(
                f"tag {tag} belongs to {tag_owner[tag]}, not {robot}", path=path, line=int(lines[k]),
                column="from_id" if tag == a else "to_id",
            )
        keep[k] = True
        tags.append(tag)
        anchor_ids.append(anchor)
    n_tag_initiated = sum(1 for k in np.flatnonzero(keep) if from_ids[k] in tag_owner)
    return _RobotRanges(keep, tags, anchor_ids, n_t2t, n_tag_initiated)


def _robot_site_text(
    exp: _Experiment, robot: str, used_tags: list[str], *, anchors: dict[str, NDArray[np.float64]],
    tag_arms: dict[str, dict[str, NDArray[np.float64]]], timeshift: tuple[int, int],
) -> str:
    # A robot carries up to two tags: "<body>/<tag>" names the mocap body (its pose file) and the tag (uwb.csv `tag`)
    site = Site(
        anchors={a: anchors[a] for a in sorted(anchors, key=_id_key)},
        frame="ENU",
        lever_arms_m={f"{robot}/{t}": tag_arms[robot][t] for t in used_tags},
        extra={"miluv": {
            "experiment": exp.name,
            "robot": robot,
            "anchor_constellation": exp.constellation,
            "tags": used_tags,
            "timeshift_s": timeshift[0],
            "timeshift_ns": timeshift[1],
        }},
    )
    header = [
        f"MILUV {exp.name}, robot {robot}: imported by `oluc import miluv`.",
        "frame: the Vicon world frame (x, y horizontal, z up, metres); not geo-referenced.",
        f"[anchors]: constellation '{exp.constellation}' of config/anchors.yaml.",
        "[lever_arms_m]: key '<mocap body>/<tag id>': the tag's antenna in the body frame of mocap/<body>.pose.csv,",
        "  from config/tags.yaml; the tag id is the `tag` column of uwb.csv.",
        "[miluv] timeshift_s/_ns: the Unix time of t = 0 (timeshift.yaml); t in uwb.csv and the pose file is",
        "  relative to it: Unix time = timeshift_s + 1e-9 * timeshift_ns + t.",
        f"Obstacles: config/ does not say which anchors they shield (the devkit's example: {_DEVKIT_OBSTACLES});",
        "  uwb.csv leaves nlos empty.",
    ]
    return _site_text(site, header)


def _read_robot_pose(mocap_path: Path) -> PoseTrack:
    mc, mocap_lines = _read_columns(mocap_path, _MOCAP_COLUMNS)
    pose = PoseTrack(
        mc["timestamp"],
        np.column_stack([mc["pose.position.x"], mc["pose.position.y"], mc["pose.position.z"]]),
        np.column_stack([mc[f"pose.orientation.{c}"] for c in "xyzw"]),
    )
    check_unit_quaternions(pose.q_xyzw, path=mocap_path, lines=mocap_lines, column="pose.orientation.w")
    return pose


def _import_run(
    exp: _Experiment,
    robot_dir: Path,
    run_out: Path,
    *,
    anchors: dict[str, NDArray[np.float64]],
    tag_arms: dict[str, dict[str, NDArray[np.float64]]],
    tag_owner: dict[str, str],
    timeshift: tuple[int, int],
    report: ImportReport,
) -> tuple[NDArray, NDArray]:
    robot = robot_dir.name
    if robot not in tag_arms:
        raise InputError(f"robot '{robot}' has no tags in config/tags.yaml", path=robot_dir)
    uwb_path = robot_dir / "uwb_range.csv"
    cols, lines = _read_columns(uwb_path, _UWB_COLUMNS)
    from_ids = [_id_str(v) for v in cols["from_id"]]
    to_ids = [_id_str(v) for v in cols["to_id"]]
    rr = _robot_ranges(exp, robot, from_ids, to_ids, lines, anchors=anchors, tag_owner=tag_owner, path=uwb_path)
    sel = {n: v[rr.keep] for n, v in cols.items()}
    n = int(rr.keep.sum())
    table = UwbTable.from_arrays(
        t=sel["timestamp"],
        tag=rr.tags,
        anchor=rr.anchors,
        range_m=sel["range_raw"],
        rss_dbm=np.full(n, np.nan),
        fppl_dbm=sel["fpp1"],
        true_range_m=sel["gt_range"],
        nlos=np.full(n, -1, dtype=np.int8),
        extra={
            "range_miluv_m": _fmt(sel["range"]),
            "range_std_miluv_m": _fmt(sel["std"]),
            "fpp2_dbm": _fmt(sel["fpp2"]),
        },
        source=str(uwb_path),
    )
    used_tags = sorted(set(rr.tags) | {t for t in from_ids + to_ids if tag_owner.get(t) == robot}, key=_id_key)
    if exp.num_tags_per_robot is not None and exp.num_tags_per_robot != len(used_tags):
        report.notes.append(
            f"{exp.name}/{robot}: experiments.csv says {exp.num_tags_per_robot} tag(s) per robot, "
            f"ranges come from {len(used_tags)}"
        )
    pose = _read_robot_pose(robot_dir / "mocap.csv")

    make_dirs(run_out)
    uwb_out = run_out / "uwb.csv"
    pose_out = run_out / "mocap" / f"{robot}.pose.csv"
    site_out = run_out / "site.toml"
    write_uwb_csv(table, uwb_out)
    write_pose_csv(pose, pose_out)
    write_text_atomic(site_out, _robot_site_text(exp, robot, used_tags, anchors=anchors, tag_arms=tag_arms,
                                                 timeshift=timeshift))

    # Rows are measured on what the project's readers load back, not on what was meant to be written.
    back = read_uwb_csv(uwb_out)
    back_pose = read_pose_csv(pose_out)
    back_site = read_site(site_out)
    rel = run_out.relative_to(run_out.parents[1])
    report.written += [uwb_out, pose_out, site_out]
    report.rows[f"{rel}/uwb.csv"] = len(back)
    report.rows[f"{rel}/mocap/{robot}.pose.csv"] = len(back_pose)
    report.dropped["tag-to-tag range (set aside)"] += rr.n_tag_to_tag

    bias = back.range_m - back.true_range_m
    bias_miluv = np.asarray([float(v) for v in back.extra["range_miluv_m"]]) - back.true_range_m
    mean, rmse = _stats(bias)
    check = _recompute_gt_range(back, back_pose, back_site, robot)
    report.notes.append(
        f"{rel}: {len(back)} tag-to-anchor rows (tags {', '.join(used_tags)}; {rr.n_tag_initiated} tag-initiated), "
        f"{rr.n_tag_to_tag} tag-to-tag set aside; raw bias mean {mean:.3f} m, RMSE {rmse:.3f} m; {check}"
    )
    log.info("%s: %d rows, %d tag-to-tag set aside", rel, len(back), rr.n_tag_to_tag)
    return bias, bias_miluv


def _recompute_gt_range(table: UwbTable, pose: PoseTrack, site: Site, robot: str) -> str:
    """gt_range again from the written pose, lever arms and anchors: proves the files fit together."""
    t = table.t_s
    inside = (t >= pose.t_s[0]) & (t <= pose.t_s[-1])
    diffs = np.full(len(table), np.nan)
    at = pose.interpolate(t[inside])
    idx = np.flatnonzero(inside)
    for tag in sorted(set(table.tag.tolist())):
        m = table.tag[idx] == tag
        p_tag = at.select(m).points_site(site.lever_arms_m[f"{robot}/{tag}"])
        p_anchor = site.p_anchors_site(table.anchor[idx][m].tolist())
        diffs[idx[m]] = np.linalg.norm(p_tag - p_anchor, axis=1) - table.true_range_m[idx[m]]
    d = np.abs(diffs[np.isfinite(diffs)])
    if not len(d):
        return "gt_range not recomputable (no mocap overlap)"
    return (
        f"gt_range recomputed from mocap (linear, slerp) + lever arms + anchors: |diff| median "
        f"{1000 * np.median(d):.3f} mm, p99 {1000 * np.percentile(d, 99):.3f} mm, max {1000 * d.max():.1f} mm, "
        f"{int(np.sum(d > 0.01))} row(s) > 10 mm, {int((~inside).sum())} row(s) outside the mocap span"
    )
