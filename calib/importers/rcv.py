"""RCV UWB data set (cjhhalla/RCV_uwb_dataset, Choe & Shim) in its published layout -> OLUC run directories.

Layout read: ``SRC/sequence<N>/{anchor.yaml, anchor_<k>.csv, gt.csv}``. ``anchor_<k>.csv``: Time, Address, Range
(m), Rxpower (dBm) and the tag's Qualisys pose at that range; ``gt.csv``: the tag pose; ``anchor.yaml``: the anchors'
mocap poses.

Written, per sequence, a run directory ``OUT/sequence<N>/``:

- ``uwb.csv``: every range of the four anchor files merged in time order. ``anchor`` = k of ``anchor_<k>.csv`` (the
  ``anchor<k>`` of anchor.yaml), ``range_m`` = Range, ``rss_dbm`` = Rxpower, ``fppl_dbm`` empty (not recorded). Extra
  columns: ``address`` (the radio's short address) and the tag pose stored with each range, ``tag_x_m, tag_y_m,
  tag_z_m`` (site frame, m) and ``tag_qx, tag_qy, tag_qz, tag_qw``, as written in the source. Nothing is dropped:
  the gross outliers (negative ranges, ranges of 100+ m) stay and are counted in the report.
- ``mocap/tag.pose.csv``: the tag pose of gt.csv; ``truth.csv``: its positions (``t,x,y,z``). No lever arm is
  published, so the tag's rigid-body origin stands for its antenna.
- ``site.toml``: the anchor positions of anchor.yaml.

Clock: the files carry wall-clock strings (``2024-06-09 19:38:58.403576``, no time zone) of one recording host.
``t`` is seconds since the earliest of them in the sequence (any file); that instant is kept in site.toml as
``[rcv] t0_wall_clock``.
"""

from __future__ import annotations

import datetime as dt
import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tomli_w
from numpy.typing import NDArray

from calib.errors import InputError
from calib.importers import ImportReport
from calib.io.atomic import make_dirs, write_text_atomic
from calib.io.csvtext import read_records
from calib.io.site import Site, read_site, site_to_dict
from calib.io.trajectory import Trajectory, read_trajectory, write_trajectory
from calib.io.uwbcsv import read_uwb_csv, write_uwb_csv
from calib.io.yamlfile import YamlDoc, load_yaml
from calib.records.measurement import UwbTable
from calib.records.pose import PoseTrack, check_unit_quaternions, float_block, read_pose_csv, write_pose_csv

log = logging.getLogger(__name__)

_POSE_COLUMNS = (
    "Position X", "Position Y", "Position Z", "Orientation X", "Orientation Y", "Orientation Z", "Orientation W"
)
_RANGE_COLUMNS = ("Range", "Rxpower")
_POSE_EXTRAS = ("tag_x_m", "tag_y_m", "tag_z_m", "tag_qx", "tag_qy", "tag_qz", "tag_qw")
# A range this far from the distance between the stored tag pose and the anchor is no ranging error but a fault.
GROSS_OUTLIER_M = 1.0


@dataclass(frozen=True)
class _Table:
    """One source CSV: wall-clock times, float columns, the raw cells of the columns kept verbatim, file lines."""

    times: list[dt.datetime]
    values: NDArray[np.float64]
    cells: dict[str, list[str]]
    lines: list[int]


def _read_table(path: Path, numeric: tuple[str, ...], verbatim: tuple[str, ...] = ()) -> _Table:
    path_s = str(path)
    header, records = read_records(path, ("Time",) + numeric + verbatim)
    i_time = header.index("Time")
    times = []
    for line, cells in records:
        try:
            times.append(dt.datetime.fromisoformat(cells[i_time].strip()))
        except ValueError:
            raise InputError(
                f"'{cells[i_time]}' is not a date and time", path=path_s, line=line, column="Time"
            ) from None
        if times[-1].tzinfo is not None:
            raise InputError("expected a wall-clock time without a zone", path=path_s, line=line, column="Time")
    for k in range(1, len(times)):
        if times[k] < times[k - 1]:
            raise InputError("time goes backwards", path=path_s, line=records[k][0], column="Time")
    values = float_block(records, [header.index(n) for n in numeric], numeric, path=path_s)
    kept = {n: [c[header.index(n)].strip() for _, c in records] for n in verbatim}
    return _Table(times, values, kept, [line for line, _ in records])


_ANCHOR_LAYOUT = "expected 'anchor<k>:' holding '- position:'/'- orientation:' items, each with 'data: [...]'"
_VECTOR_LENGTH = {"position": 3, "orientation": 4}


def _anchor_item(doc: YamlDoc, item: object, *key: object) -> tuple[str, NDArray[np.float64]]:
    """One ``- position: {data: [x, y, z]}`` item of an anchor: its name and its vector."""
    if not (isinstance(item, dict) and len(item) == 1):
        raise doc.error(_ANCHOR_LAYOUT, *key)
    ((name, body),) = item.items()
    if not (isinstance(body, dict) and set(body) == {"data"} and isinstance(body["data"], list)):
        raise doc.error(_ANCHOR_LAYOUT, *key, name)
    data = body["data"]
    text = ", ".join(map(str, data))
    try:
        vec = np.array([float(v) for v in data], dtype=np.float64)
    except (TypeError, ValueError):
        raise doc.error(f"'{text}' is not a list of numbers", *key, name, "data") from None
    want = _VECTOR_LENGTH.get(str(name))
    if (want is not None and vec.shape != (want,)) or not np.all(np.isfinite(vec)):
        raise doc.error(f"{name} needs {want} finite numbers, got '{text}'", *key, name, "data")
    return str(name), vec


def _read_anchor_yaml(path: Path) -> dict[str, dict[str, NDArray[np.float64]]]:
    """RCV's anchor.yaml: ``anchor<k>: [- position: {data: [x, y, z]}, - orientation: {data: [qx, qy, qz, qw]}]``."""
    doc = load_yaml(path)
    if doc.data is None:
        raise doc.error("no anchors")
    if not isinstance(doc.data, dict):
        raise doc.error(_ANCHOR_LAYOUT)
    out: dict[str, dict[str, NDArray[np.float64]]] = {}
    for anchor, items in doc.data.items():
        if not isinstance(items, list):
            raise doc.error(_ANCHOR_LAYOUT, anchor)
        out[str(anchor)] = dict(_anchor_item(doc, item, anchor, i) for i, item in enumerate(items))
    if not out:
        raise doc.error("no anchors")
    for name, fields in out.items():
        if "position" not in fields:
            raise InputError("anchor has no position", path=path, column=name)
    return out


def _seconds(times: list[dt.datetime], t0: dt.datetime) -> NDArray[np.float64]:
    return np.array([(t - t0) / dt.timedelta(seconds=1) for t in times], dtype=np.float64)


def _site_text(site: Site, header: list[str]) -> str:
    return "".join(f"# {h}\n" for h in header) + "\n" + tomli_w.dumps(site_to_dict(site))


def _seq_number(p: Path) -> int:
    return int(p.name[len("sequence"):])


def import_dataset(src: Path, out: Path) -> ImportReport:
    """Import every ``sequence<N>`` folder of an RCV copy into ``out/sequence<N>/``."""
    src, out = Path(src), Path(out)
    seq_dirs = sorted((p for p in src.iterdir() if p.is_dir() and re.fullmatch(r"sequence\d+", p.name)),
                      key=_seq_number)
    if not seq_dirs:
        raise InputError("no sequence<N> folders", path=src)
    report = ImportReport("rcv")
    all_bias: list[NDArray] = []
    for seq_dir in seq_dirs:
        all_bias.append(_import_sequence(seq_dir, out / seq_dir.name, report))
    bias = np.concatenate(all_bias)
    gross = np.abs(bias) > GROSS_OUTLIER_M
    report.notes.append(
        f"all sequences: {len(bias)} ranges; raw bias (range_m - |p_tag - p_anchor|, stored tag pose) mean "
        f"{np.mean(bias):.3f} m, RMSE {math.sqrt(np.mean(bias ** 2)):.3f} m; without the {int(gross.sum())} gross "
        f"outliers (|bias| > {GROSS_OUTLIER_M:g} m, kept in uwb.csv): mean {np.mean(bias[~gross]):.3f} m, "
        f"RMSE {math.sqrt(np.mean(bias[~gross] ** 2)):.3f} m"
    )
    report.notes.append(
        "t: seconds since each sequence's earliest wall-clock stamp (no zone in the data), kept in site.toml "
        "[rcv] t0_wall_clock; fppl_dbm empty (not recorded); no lever arm published: tag pose = antenna"
    )
    return report


def _read_ranges(seq_dir: Path, anchors_yaml: dict[str, dict[str, NDArray]]) -> list[tuple[str, _Table]]:
    """Every ``anchor_<k>.csv`` of a sequence, in anchor order, as (k, table)."""
    anchor_files = sorted(
        (p for p in seq_dir.glob("anchor_*.csv") if re.fullmatch(r"anchor_\d+\.csv", p.name)),
        key=lambda p: int(p.stem.split("_")[1]),
    )
    if not anchor_files:
        raise InputError("no anchor_<k>.csv files", path=seq_dir)
    ranges: list[tuple[str, _Table]] = []
    for path in anchor_files:
        anchor = path.stem.split("_")[1]
        if f"anchor{anchor}" not in anchors_yaml:
            raise InputError(f"anchor{anchor} is not in anchor.yaml", path=path)
        ranges.append((anchor, _read_table(path, _RANGE_COLUMNS + _POSE_COLUMNS, ("Address",) + _POSE_COLUMNS)))
    return ranges


def _merged_table(ranges: list[tuple[str, _Table]], t0: dt.datetime, source: Path) -> UwbTable:
    """The anchors' ranges as one table in time order, t in s since ``t0``."""
    anchor_col = np.concatenate([np.full(len(tab.lines), a, dtype=object) for a, tab in ranges])
    t = np.concatenate([_seconds(tab.times, t0) for _, tab in ranges])
    values = np.concatenate([tab.values for _, tab in ranges])
    verbatim = {n: sum((tab.cells[n] for _, tab in ranges), []) for n in ("Address",) + _POSE_COLUMNS}
    # Stable: equal stamps keep anchor-file order, so the merge is deterministic.
    order = np.argsort(t, kind="stable")
    extra = {"address": [verbatim["Address"][k] for k in order]}
    extra.update({e: [verbatim[c][k] for k in order] for e, c in zip(_POSE_EXTRAS, _POSE_COLUMNS)})
    return UwbTable.from_arrays(
        t=t[order],
        anchor=anchor_col[order],
        range_m=values[order, 0],
        rss_dbm=values[order, 1],
        fppl_dbm=np.full(len(t), np.nan),
        extra=extra,
        source=str(source),
    )


def _rcv_site(seq_dir: Path, anchors_yaml: dict[str, dict[str, NDArray]], anchor_ids: list[str],
              t0: dt.datetime) -> str:
    """site.toml's text: the anchors of anchor.yaml, their orientations and t0 under [rcv]."""
    site = Site(
        anchors={a: anchors_yaml[f"anchor{a}"]["position"] for a in anchor_ids},
        frame="ENU",
        extra={"rcv": {
            "sequence": seq_dir.name,
            "t0_wall_clock": t0.isoformat(sep=" "),
            "anchor_q_xyzw": {
                a: [float(v) for v in anchors_yaml[f"anchor{a}"]["orientation"]]
                for a in anchor_ids if "orientation" in anchors_yaml[f"anchor{a}"]
            },
        }},
    )
    header = [
        f"RCV {seq_dir.name}: imported by `oluc import rcv`.",
        "frame: the Qualisys world frame (x, y horizontal, z up, metres); not geo-referenced.",
        "[anchors]: anchor<k> of anchor.yaml as k, the `anchor` column of uwb.csv.",
        "[rcv] t0_wall_clock: the wall-clock stamp (no zone in the data) of t = 0 in uwb.csv, truth.csv, mocap/.",
        "[rcv.anchor_q_xyzw]: the anchors' mocap orientations, kept as published.",
    ]
    return _site_text(site, header)


def _bias_note(back: UwbTable, back_pose: PoseTrack, back_site: Site, anchor_ids: list[str],
               rel: str) -> tuple[NDArray, str]:
    """The raw bias against the tag pose of each row, and the report's line on it."""
    p_tag = np.column_stack([np.asarray(back.extra[e], dtype=np.float64) for e in _POSE_EXTRAS[:3]])
    truth_m = np.linalg.norm(p_tag - back_site.p_anchors_site(back.anchor.tolist()), axis=1)
    bias = back.range_m - truth_m
    gross = np.abs(bias) > GROSS_OUTLIER_M
    per_anchor = ", ".join(
        f"{a}: {int(np.sum(gross & (back.anchor == a)))}" for a in anchor_ids if np.any(back.anchor == a)
    )
    gaps = np.diff(back_pose.t_s)
    note = (
        f"{rel}: {len(back)} ranges ({', '.join(f'{a} {int(np.sum(back.anchor == a))}' for a in anchor_ids)}); "
        f"raw bias mean {np.mean(bias):.3f} m, RMSE {math.sqrt(np.mean(bias ** 2)):.3f} m, "
        f"median {np.median(bias):.3f} m; "
        f"gross outliers (|bias| > {GROSS_OUTLIER_M:g} m) kept, per anchor {per_anchor}, "
        f"{int(np.sum(back.range_m < 0))} negative; without them mean {np.mean(bias[~gross]):.3f} m, "
        f"RMSE {math.sqrt(np.mean(bias[~gross] ** 2)):.3f} m; gt.csv longest gap {gaps.max() if len(gaps) else 0:.1f} s"
    )
    log.info("%s: %d ranges, %d gross outliers kept", rel, len(back), int(gross.sum()))
    return bias, note


def _import_sequence(seq_dir: Path, run_out: Path, report: ImportReport) -> NDArray:
    anchors_yaml = _read_anchor_yaml(seq_dir / "anchor.yaml")
    gt = _read_table(seq_dir / "gt.csv", _POSE_COLUMNS)
    if len(gt.times) < 2:
        raise InputError("needs at least two poses", path=seq_dir / "gt.csv")
    ranges = _read_ranges(seq_dir, anchors_yaml)
    t0 = min([gt.times[0]] + [tab.times[0] for _, tab in ranges if tab.times])
    table = _merged_table(ranges, t0, seq_dir)
    pose = PoseTrack(_seconds(gt.times, t0), gt.values[:, 0:3].copy(), gt.values[:, 3:7].copy())
    check_unit_quaternions(pose.q_xyzw, path=seq_dir / "gt.csv", lines=gt.lines, column="Orientation W")
    anchor_ids = sorted((name[len("anchor"):] for name in anchors_yaml), key=lambda s: int(s) if s.isdigit() else s)
    make_dirs(run_out)
    uwb_out, pose_out, truth_out, site_out = (
        run_out / "uwb.csv", run_out / "mocap" / "tag.pose.csv", run_out / "truth.csv", run_out / "site.toml"
    )
    write_uwb_csv(table, uwb_out)
    write_pose_csv(pose, pose_out)
    write_trajectory(Trajectory(pose.t_s, pose.p_site), truth_out)
    write_text_atomic(site_out, _rcv_site(seq_dir, anchors_yaml, anchor_ids, t0))

    # Rows are measured on what the project's readers load back, not on what was meant to be written.
    back = read_uwb_csv(uwb_out)
    back_pose = read_pose_csv(pose_out)
    back_truth = read_trajectory(truth_out)
    back_site = read_site(site_out)
    rel = run_out.name
    report.written += [uwb_out, pose_out, truth_out, site_out]
    report.rows[f"{rel}/uwb.csv"] = len(back)
    report.rows[f"{rel}/mocap/tag.pose.csv"] = len(back_pose)
    report.rows[f"{rel}/truth.csv"] = len(back_truth)
    bias, note = _bias_note(back, back_pose, back_site, anchor_ids, rel)
    report.notes.append(note)
    return bias
