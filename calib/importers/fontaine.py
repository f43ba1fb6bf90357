"""Fontaine et al. (IDLab) industrial-hall UWB set: IIoT19 and IIoT20 -> labelled UWB CSVs and a site file.

Published layout (one folder): ``features_IIoT_<yy>.csv`` (one measurement a row: registers, RX_power, FP_power,
estimated_range and distance_GT in mm, label 1 = NLoS) and ``meta_IIoT_<yy>.csv`` (the same rows in the same order,
with the link's identity). A static link is (tag location, anchor): IIoT19's meta gives ``location_ID`` and
``anchorNumber`` plus both positions in mm (248 links); IIoT20's 96-column meta gives ``location_ID`` and
``anchor_ID`` (8 links) and no positions.

The published ``error`` column has opposite signs in the two files, so the bias is never read: it follows from
``range_m`` and ``true_range_m``. RSS and FPPL are the published RX_power and FP_power: the register formulas do
not reproduce them (IIoT20's FP_power fits the formula only with the meta file's ``rxpacc_tag``, not with the
features file's RXPACC, which equals the meta's ``rxpacc_nosat_tag``). The meta ``timestamp`` is a wrapping
32-bit tick, so ``t`` stays empty.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calib.atomic import make_dirs
from calib.csvtext import finite_float, read_records
from calib.errors import InputError
from calib.importers import ImportReport
from calib.measurement import UwbTable
from calib.site import Site, write_site
from calib.uwbcsv import write_uwb_csv

log = logging.getLogger(__name__)

SUBSETS = ("iiot19", "iiot20")
_FILES = {
    "iiot19": ("features_IIoT_19.csv", "meta_IIoT_19.csv"),
    "iiot20": ("features_IIoT_20.csv", "meta_IIoT_20.csv"),
}
_MM_PER_M = 1000.0

# features column -> UwbTable column, and the divisor that makes its unit.
_FEATURE_FLOATS = {
    "estimated_range": ("range_m", _MM_PER_M),
    "distance_GT": ("true_range_m", _MM_PER_M),
    "RX_power": ("rss_dbm", 1.0),
    "FP_power": ("fppl_dbm", 1.0),
    "fp_ampl1": ("fp_ampl1", 1.0),
    "fp_ampl2": ("fp_ampl2", 1.0),
    "fp_ampl3": ("fp_ampl3", 1.0),
    "CIRpower": ("cir_pwr", 1.0),
    "RXPACC": ("rxpacc", 1.0),
}
_FEATURE_EXTRAS = {"std_noise": "std_noise"}
# Where each meta schema keeps the anchor id and the range used to check that its rows line up with the features'.
_META_ANCHOR = ("anchorNumber", "anchor_ID")
_META_RANGE = ("estimated_range", "distance_UWB")
_POSITION_COLUMNS = ("x_tag", "y_tag", "z_tag", "x_anchor", "y_anchor", "z_anchor")


@dataclass(frozen=True)
class _Csv:
    path: str
    header: list[str]
    rows: list[list[str]]  # data rows
    lines: list[int]  # the file line of each

    def col(self, name: str) -> int:
        try:
            return self.header.index(name)
        except ValueError:
            raise InputError(
                "required column is missing from the header", path=self.path, line=1, column=name
            ) from None

    def first_col(self, names: tuple[str, ...]) -> tuple[str, int]:
        for name in names:
            if name in self.header:
                return name, self.header.index(name)
        raise InputError(
            f"none of the columns {', '.join(names)} is in the header", path=self.path, line=1, column=names[0]
        )


def _read_csv(path: Path) -> _Csv:
    header, records = read_records(path, ())
    return _Csv(str(path), header, [cells for _, cells in records], [line for line, _ in records])


def _number(data: _Csv, i: int, j: int) -> float:
    return finite_float(data.rows[i][j].strip(), path=data.path, line=data.lines[i], column=data.header[j])


def _ident(data: _Csv, i: int, j: int) -> str:
    """An id cell as text: ``10.0`` and ``10`` name the same anchor."""
    cell = data.rows[i][j].strip()
    if cell == "":
        raise InputError("id is empty", path=data.path, line=data.lines[i], column=data.header[j])
    try:
        v = float(cell)
    except ValueError:
        return cell
    return str(int(v)) if math.isfinite(v) and v == int(v) else cell


def subset_paths(src: Path, subset: str) -> tuple[Path, Path]:
    """(features, meta) paths of one subset inside the published folder."""
    if subset not in _FILES:
        raise InputError(f"unknown subset '{subset}' (known: {', '.join(SUBSETS)})")
    feat, meta = _FILES[subset]
    return Path(src) / feat, Path(src) / meta


def read_fontaine_features(features_path: str | Path, meta_path: str | Path, *, subset: str) -> UwbTable:
    """One subset as a labelled table: N rows, ``group`` = ``<subset>:<location>-<anchor>``, ``t`` absent.

    Raises InputError (file, line, column) for a missing column, a non-number, a label other than 0/1,
    or meta rows that do not line up with the features rows (count, range, or LoS/NLoS label).
    """
    feat = _read_csv(Path(features_path))
    meta = _read_csv(Path(meta_path))
    n = len(feat.rows)
    if len(meta.rows) != n:
        raise InputError(f"meta has {len(meta.rows)} data rows, features has {n}: they must line up", path=meta.path)

    arrays: dict[str, np.ndarray] = {}
    for src_name, (dst, divisor) in _FEATURE_FLOATS.items():
        j = feat.col(src_name)
        arrays[dst] = np.array([_number(feat, i, j) for i in range(n)]) / divisor
    j_label = feat.col("label")
    nlos = np.empty(n, dtype=np.int8)
    for i in range(n):
        cell = feat.rows[i][j_label].strip()
        if cell not in ("0", "1"):
            raise InputError(f"'{cell}' is not 0 or 1", path=feat.path, line=feat.lines[i], column="label")
        nlos[i] = int(cell)

    anchor_col, j_anchor = meta.first_col(_META_ANCHOR)
    range_col, j_range = meta.first_col(_META_RANGE)
    j_loc, j_chan, j_prf, j_cls = meta.col("location_ID"), meta.col("channel"), meta.col("prf"), meta.col("NLOS")
    range_mm = arrays["range_m"] * _MM_PER_M
    anchors, locations, channels, prf = [], [], [], np.empty(n)
    for i in range(n):
        # The files carry no row key: equal ranges and labels row by row are the evidence that they line up.
        if abs(_number(meta, i, j_range) - range_mm[i]) > 1e-6:
            raise InputError(
                f"does not match features line {feat.lines[i]} estimated_range: the files do not line up",
                path=meta.path, line=meta.lines[i], column=range_col,
            )
        cls = meta.rows[i][j_cls].strip().upper()
        if cls not in ("LOS", "NLOS"):
            raise InputError(f"'{cls}' is neither LOS nor NLOS", path=meta.path, line=meta.lines[i], column="NLOS")
        if (cls == "NLOS") != bool(nlos[i]):
            raise InputError(
                f"disagrees with features line {feat.lines[i]} label {nlos[i]}", path=meta.path, line=meta.lines[i],
                column="NLOS",
            )
        anchors.append(_ident(meta, i, j_anchor))
        locations.append(_ident(meta, i, j_loc))
        channels.append(_ident(meta, i, j_chan))
        prf[i] = _number(meta, i, j_prf)
    extras: dict[str, list[str]] = {}
    for src_name, dst in _FEATURE_EXTRAS.items():
        j = feat.col(src_name)
        extras[dst] = [feat.rows[i][j].strip() for i in range(n)]
    extras["channel"] = channels
    extras["location"] = locations
    log.debug("%s: %d rows, anchor ids from meta column %s", feat.path, n, anchor_col)
    return UwbTable.from_arrays(
        anchor=anchors,
        group=[f"{subset}:{loc}-{a}" for loc, a in zip(locations, anchors)],
        nlos=nlos,
        prf_mhz=prf,
        extra=extras,
        source=feat.path,
        **arrays,
    )


def read_iiot19_site(meta_path: str | Path) -> Site:
    """Anchor and tag-location positions of IIoT19 (mm in the file, m here; the hall's own frame).

    Anchors are keyed by ``anchorNumber``, points by ``location_ID`` (the ``location`` column of the UWB CSV).
    Raises InputError when one anchor or location appears at two positions.
    """
    meta = _read_csv(Path(meta_path))
    cols = {name: meta.col(name) for name in _POSITION_COLUMNS}
    j_anchor, j_loc = meta.col("anchorNumber"), meta.col("location_ID")
    anchors: dict[str, tuple[np.ndarray, int]] = {}
    points: dict[str, tuple[np.ndarray, int]] = {}
    for i in range(len(meta.rows)):
        for key, table, prefix in (
            (_ident(meta, i, j_anchor), anchors, "anchor"),
            (_ident(meta, i, j_loc), points, "tag"),
        ):
            p = np.array([_number(meta, i, cols[f"{ax}_{prefix}"]) for ax in "xyz"]) / _MM_PER_M
            if key not in table:
                table[key] = (p, meta.lines[i])
            elif not np.array_equal(table[key][0], p):
                raise InputError(
                    f"{prefix} {key} moved: it was at {table[key][0].tolist()} m on line {table[key][1]}",
                    path=meta.path, line=meta.lines[i], column=f"x_{prefix}",
                )
    return Site(
        anchors={k: anchors[k][0] for k in sorted(anchors, key=_id_order)},
        frame="local",
        points={k: points[k][0] for k in sorted(points, key=_id_order)},
    )


def _id_order(key: str) -> tuple[int, str]:
    return (int(key), "") if key.isdigit() else (1 << 30, key)


def load_subset(src: str | Path, subset: str) -> UwbTable:
    """One subset read from the published folder, without writing files."""
    feat, meta = subset_paths(Path(src), subset)
    return read_fontaine_features(feat, meta, subset=subset)


def import_dataset(src: Path, out: Path) -> ImportReport:
    """Write ``iiot19.uwb.csv``, ``iiot20.uwb.csv`` and ``iiot19.site.toml`` into ``out``."""
    src, out = Path(src), Path(out)
    report = ImportReport("fontaine")
    make_dirs(out)
    for subset in SUBSETS:
        table = load_subset(src, subset)
        path = out / f"{subset}.uwb.csv"
        write_uwb_csv(table, path)
        report.written.append(path)
        report.rows[path.name] = len(table)
        n_groups = len(set(table.group.tolist()))
        report.notes.append(
            f"{subset}: {n_groups} links, LoS {int(np.sum(table.nlos == 0))}, NLoS {int(np.sum(table.nlos == 1))}, "
            f"channel {', '.join(sorted(set(table.extra['channel'].tolist())))}"
        )
    site = read_iiot19_site(subset_paths(src, "iiot19")[1])
    site_path = out / "iiot19.site.toml"
    write_site(site, site_path)
    report.written.append(site_path)
    report.notes.append(f"iiot19 site: {len(site.anchors)} anchors, {len(site.points)} tag locations")
    report.notes.append("iiot20's meta holds no positions: no site file")
    return report
