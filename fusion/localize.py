"""From a measurement table to the estimators' input: one :class:`~fusion.types.RangeMeasurements` per tag.

Which range the estimators use is decided here: the raw ``range_m`` (optionally less a constant offset, optionally
with high-PM ranges excluded), or a :class:`~calib.records.correction.Correction` a corrector made (the cascade run by the
app, or read back from a corrected file by :func:`calib.records.correction.read_correction`). The estimators themselves are
in :mod:`fusion.estimators`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError
from calib.io.site import Site
from calib.records.correction import ClassRanges, Correction, NoiseRule
from calib.records.measurement import UwbTable
from fusion.baselines import ConstantOffset, pm_exclusion_mask
from fusion.site_offsets import apply_range_offsets
from fusion.types import Anchors, RangeMeasurements

log = logging.getLogger(__name__)

DEFAULT_SIGMA_M = 0.1


def site_anchors(site: Site) -> Anchors:
    ids = site.anchor_ids()
    return Anchors(tuple(ids), site.p_anchors_site(ids))


# A factor on a corrector's sigmas (a few cm): beyond 100 either way it cannot be meant, and near 1e30 GTSAM's solve
# breaks (an indeterminate system).
SIGMA_SCALE_LIMIT = 100.0


@dataclass(frozen=True)
class RangeSource:
    """How to turn table rows (and a correction, if any) into estimator ranges.

    default_sigma_m: the sigma of a range without a correction. offset: a constant-offset baseline subtracted from
    the range. pm_threshold_db: exclude ranges whose PM exceeds it (the PM-threshold baseline). noise_rule: range and
    sigma formed anew from the correction's per-class outputs by the class or mixture rule
    (:meth:`calib.records.correction.Correction.combined`). range_offsets_m: the site's ``[range_offsets_m]`` by anchor id,
    subtracted from the range finally chosen, which is then divided by range_scales, the site's ``[range_scale]`` of
    each anchor (:func:`fusion.site_offsets.apply_range_offsets`). sigma_scale: factor on a correction's sigmas (the
    combined one and each class's; not on ``default_sigma_m``): a corrector's sigma is calibrated where it was
    trained, and the app may hand the estimators the corrector's relative weights at the estimators' own noise level
    instead (``oluc localize --sigma-scale``).
    """

    default_sigma_m: float = DEFAULT_SIGMA_M
    offset: ConstantOffset | None = None
    pm_threshold_db: float | None = None
    noise_rule: NoiseRule | None = None
    range_offsets_m: Mapping[str, float] = field(default_factory=dict)
    range_scales: Mapping[str, float] = field(default_factory=dict)
    sigma_scale: float = 1.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.sigma_scale) and 1.0 / SIGMA_SCALE_LIMIT <= self.sigma_scale <= SIGMA_SCALE_LIMIT):
            raise InputError(f"the sigma scale must be positive, {1.0 / SIGMA_SCALE_LIMIT:g} to {SIGMA_SCALE_LIMIT:g}, "
                             f"got {self.sigma_scale}")


@dataclass(frozen=True, eq=False)
class TagInput:
    tag: str
    meas: RangeMeasurements
    n_rows: int
    dropped: dict[str, int] = field(default_factory=dict)
    rows: NDArray[np.int64] | None = None  # (len(meas),) the table row of each measurement


def _ranges(
    table: UwbTable, source: RangeSource, correction: Correction | None,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(range_m, sigma_m, p_los), each (N,), before the site offsets."""
    n = len(table)
    if correction is not None and len(correction) != n:
        raise InputError(f"the correction has {len(correction)} ranges, the table {n} rows", path=table.source)
    if source.noise_rule is not None:
        if correction is None:
            raise InputError("a noise rule needs a corrector's per-class outputs (a model or corrected columns)")
        c = correction.combined(source.noise_rule)
        return c.range_m, c.sigma_m * source.sigma_scale, c.p_los
    r = table.range_m if correction is None else correction.range_m
    if source.offset is not None:
        r = source.offset.apply(table.anchor, r)
    if correction is None:
        return r, np.full(n, source.default_sigma_m), np.full(n, np.nan)
    return r, correction.sigma_m * source.sigma_scale, correction.p_los


def _offset_classes(table: UwbTable, classes: ClassRanges | None, source: RangeSource) -> ClassRanges | None:
    """The corrector's class hypotheses with the site's range offsets and scale taken off both class ranges, as
    off the range itself, and their sigmas scaled as the combined one."""
    if classes is None:
        return None
    off, scale, k = source.range_offsets_m, source.range_scales, source.sigma_scale
    return ClassRanges(classes.p_los, apply_range_offsets(table.anchor, classes.range_los_m, off, scale),
                       classes.sigma_los_m * k, apply_range_offsets(table.anchor, classes.range_nlos_m, off, scale),
                       classes.sigma_nlos_m * k)


def measurements_for_tags(
    table: UwbTable, anchors: Anchors, *, source: RangeSource = RangeSource(), correction: Correction | None = None,
) -> list[TagInput]:
    """One :class:`RangeMeasurements` per tag (rows with an empty or unusable range dropped and counted).

    correction: per row, the corrector's range, sigma and p(LoS) (None: the raw ranges, ``default_sigma_m``).
    """
    if not table.has("t"):
        raise InputError("localizing needs a clock: the table's 't' column is empty", path=table.source, column="t")
    if not source.default_sigma_m > 0:
        raise InputError(f"default sigma must be positive, got {source.default_sigma_m}")
    t = table.t_s
    r, sig, p = _ranges(table, source, correction)
    r = apply_range_offsets(table.anchor, r, source.range_offsets_m, source.range_scales)
    classes = None if correction is None else _offset_classes(table, correction.classes, source)
    keep_pm = np.ones(len(table), dtype=bool)
    if source.pm_threshold_db is not None:
        if not table.has("pm_db"):
            raise InputError("PM-threshold exclusion needs rss_dbm and fppl_dbm", path=table.source)
        keep_pm = pm_exclusion_mask(table.pm_db, threshold_db=source.pm_threshold_db)
    idx_all = anchors.index_of(table.anchor)
    out = []
    tags = table.tag
    for tag in sorted(set(tags.tolist())):
        sel = tags == tag
        dropped: dict[str, int] = {}
        ok = sel & np.isfinite(t) & np.isfinite(r) & np.isfinite(sig) & (sig > 0)
        if n := int(np.sum(sel & ~ok)):
            dropped["no range, time or sigma"] = n
        if n := int(np.sum(ok & ~keep_pm)):
            dropped[f"PM > {source.pm_threshold_db} dB"] = n
        ok &= keep_pm
        rows = np.flatnonzero(ok)
        pt = p[rows]
        meas = RangeMeasurements(t[rows], idx_all[rows], r[rows], sig[rows], np.clip(pt, 0.0, 1.0))
        if classes is not None:
            meas = meas.with_classes(classes, rows)
        if dropped:
            log.info("tag '%s': dropped %s of %d rows", tag, dropped, int(sel.sum()))
        out.append(TagInput(str(tag), meas, int(sel.sum()), dropped, rows))
    return out
