"""The library function behind ``oluc localize``: a measurement table and a site in, a trajectory out.

Which range the estimators use is decided here from the table's columns: the raw ``range_m`` (optionally less a
constant offset, optionally with high-PM ranges excluded), or columns a corrector already wrote (a corrected range,
its sigma, p(LoS)). ``fusion`` does not run the cascade: the app does and hands its columns over.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Literal, Mapping

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError
from calib.measurement import UwbTable
from calib.site import Site
from fusion.baselines import ConstantOffset, pm_exclusion_mask
from fusion.multilateration import initial_fix
from fusion.noise import NoiseRule, combine_classes
from fusion.rls import Rls, RlsConfig
from fusion.selfcal import SelfCalPrior, Walk, self_calibrate
from fusion.site_offsets import apply_range_offsets
from fusion.smoother import SmootherConfig, smooth_batch, smooth_fixed_lag
from fusion.types import Anchors, RangeMeasurements, TrackEstimate

log = logging.getLogger(__name__)

Method = Literal["rls", "gtsam", "gtsam-fixed-lag"]
METHODS: tuple[str, ...] = ("rls", "gtsam", "gtsam-fixed-lag")
DEFAULT_SIGMA_M = 0.1
# The corrector's columns (``oluc correct``): the combined output, and each class's range and sigma with p(LoS).
CORRECTED_COLUMNS = {"range": "range_corrected_m", "sigma": "sigma_corrected_m", "p_los": "p_los"}
CLASS_COLUMNS = ("p_los", "range_los_m", "sigma_los_m", "range_nlos_m", "sigma_nlos_m")


def site_anchors(site: Site) -> Anchors:
    ids = site.anchor_ids()
    return Anchors(tuple(ids), site.p_anchors_site(ids))


def _float_column(table: UwbTable, name: str, given: Mapping[str, np.ndarray] | None = None) -> np.ndarray:
    """A column by name: from ``given`` (arrays a corrector computed), a known float column, or an extra (unknown)
    column parsed as numbers; InputError if absent or not numeric."""
    if given is not None and name in given:
        return np.asarray(given[name], dtype=np.float64)
    if name in table.columns:
        return np.asarray(table.columns[name], dtype=np.float64)
    if name not in table.extra:
        raise InputError(f"the measurement table has no column '{name}'", path=table.source, column=name)
    cells = table.extra[name]
    out = np.empty(len(cells))
    for k, c in enumerate(cells):
        try:
            out[k] = float(c) if str(c).strip() != "" else np.nan
        except ValueError:
            raise InputError(f"'{c}' is not a number", path=table.source, line=k + 2, column=name) from None
    return out


@dataclass(frozen=True)
class RangeSource:
    """How to turn table rows into estimator ranges.

    range_column / sigma_column / p_los_column: columns a corrector wrote (None: raw range_m, default_sigma_m,
    p unknown). offset: a constant-offset baseline subtracted from the range. pm_threshold_db: exclude ranges whose
    PM exceeds it (the PM-threshold baseline). noise_rule: build range and sigma from the corrector's per-class
    columns (:data:`CLASS_COLUMNS`) by the class or mixture rule of :mod:`fusion.noise`, instead of range_column.
    range_offsets_m: the site's ``[range_offsets_m]`` by anchor id, subtracted from the range finally chosen
    (:func:`fusion.site_offsets.apply_range_offsets`).
    """

    range_column: str | None = None
    sigma_column: str | None = None
    p_los_column: str | None = None
    default_sigma_m: float = DEFAULT_SIGMA_M
    offset: ConstantOffset | None = None
    pm_threshold_db: float | None = None
    noise_rule: NoiseRule | None = None
    range_offsets_m: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class TagInput:
    tag: str
    meas: RangeMeasurements
    n_rows: int
    dropped: dict[str, int] = field(default_factory=dict)
    rows: NDArray[np.int64] | None = None  # (len(meas),) the table row of each measurement


def measurements_for_tags(
    table: UwbTable, anchors: Anchors, *, source: RangeSource = RangeSource(),
    columns: Mapping[str, np.ndarray] | None = None,
) -> list[TagInput]:
    """One :class:`RangeMeasurements` per tag (rows with an empty or unusable range dropped and counted).

    columns: (N,) arrays by name that the source may refer to besides the table's own (a cascade's outputs).
    """
    if not table.has("t"):
        raise InputError("localizing needs a clock: the table's 't' column is empty", path=table.source, column="t")
    if not source.default_sigma_m > 0:
        raise InputError(f"default sigma must be positive, got {source.default_sigma_m}")
    t = table.t_s
    r = table.range_m if source.range_column is None else _float_column(table, source.range_column, columns)
    if source.offset is not None:
        r = source.offset.apply(table.anchor, r)
    sig = (np.full(len(table), source.default_sigma_m) if source.sigma_column is None
           else _float_column(table, source.sigma_column, columns))
    p = (np.full(len(table), np.nan) if source.p_los_column is None
         else _float_column(table, source.p_los_column, columns))
    if source.noise_rule is not None:
        p, rl, sl, rn, sn = (_float_column(table, c, columns) for c in CLASS_COLUMNS)
        usable = np.isfinite(p) & np.isfinite(rl) & np.isfinite(rn) & (sl > 0) & (sn > 0)
        r, sig = np.full(len(table), np.nan), np.full(len(table), np.nan)
        r[usable], sig[usable] = combine_classes(p[usable], rl[usable], sl[usable], rn[usable], sn[usable],
                                                 rule=source.noise_rule)
    r = apply_range_offsets(table.anchor, r, source.range_offsets_m)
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
        if dropped:
            log.info("tag '%s': dropped %s of %d rows", tag, dropped, int(sel.sum()))
        out.append(TagInput(str(tag), meas, int(sel.sum()), dropped, rows))
    return out


def localize(
    meas: RangeMeasurements,
    anchors: Anchors,
    *,
    method: Method = "rls",
    rls_config: RlsConfig = RlsConfig(),
    smoother_config: SmootherConfig = SmootherConfig(),
    near_site: NDArray[np.float64] | None = None,
    self_calibration: SelfCalPrior | None = None,
) -> tuple[TrackEstimate, dict]:
    """Estimate the trajectory. Every method starts from a multilateration over the first ``init_window_s`` of
    the ranges themselves; ``near_site`` (3,), a rough start position, only chooses between mirror fixes.
    self_calibration (``gtsam`` only): estimate the per-anchor offsets (and anchors) jointly with this track
    (:mod:`fusion.selfcal`); the info then holds their summary under ``self_calibration``."""
    if len(meas) == 0:
        raise InputError("no usable ranges to localize from")
    if method not in METHODS:
        raise InputError(f"unknown method '{method}' (one of {', '.join(METHODS)})")
    if self_calibration is not None and method != "gtsam":
        raise InputError(f"self-calibration needs the batch smoother (--method gtsam), not '{method}'")
    rls = Rls(anchors, config=rls_config)
    fix = initial_fix(meas, anchors, height_m=rls.height_at(float(meas.t_s[0])),
                      window_s=rls_config.init_window_s, near_site=near_site)
    if method == "rls":
        res = rls.run(meas, fix=fix)
        return res.estimate, {"rejected": res.rejected, "fix_rms_residual_m": res.fix.rms_residual_m}
    if self_calibration is not None:
        sc = self_calibrate([Walk(meas, smoother_config, fix)], anchors, self_calibration)
        return sc.tracks[0], {"iterations": sc.iterations, "self_calibration": sc.summary()}
    if method == "gtsam":
        sm = smooth_batch(meas, anchors, config=smoother_config, fix=fix)
        return sm.estimate, {"iterations": sm.iterations, "error_initial": sm.error_initial,
                             "error_final": sm.error_final, "solve_s": sm.solve_s}
    fl = smooth_fixed_lag(meas, anchors, config=smoother_config, fix=fix)
    return fl.estimate, {"update_p50_ms": float(np.median(fl.update_s) * 1e3),
                         "update_p99_ms": float(np.percentile(fl.update_s, 99) * 1e3)}
