"""The best any per-range corrector could do on a simulated session: a ceiling for the cascade.

A corrector sees one range and its levels. On the simulator the range is the true range plus terms of two kinds:

- terms fixed by the link's state at that instant (antenna delay, the APS011 level bias, the first-path-ratio bias,
  the floor reflection, and the *expected* late-detection excess given the first-path loss): a perfect corrector
  removes them;
- terms no reading of that range reveals (white range noise, the smooth multipath bias field, the lognormal
  spread of the late-detection excess about its expectation, ``late_log_sd`` in space and ``late_jitter_log_sd``
  per range, and the rare gross outlier, whose levels are those of a good exchange): they stay.

:func:`per_range_ceiling` re-measures the session with single terms switched off (a seed fixes every draw, and
switching a term off leaves the other draws unchanged, see :func:`calib.sim.radio.measure`), so each term is the
difference of two runs, and returns the ranges a perfect corrector would output. Localizing them measures how much
of a position error any per-range correction, the paper's cascade included, can remove on that radio profile.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError
from calib.measurement import UwbTable
from calib.sim.radio import DEFAULT_PROFILE, RadioProfile
from calib.sim.run import TAG_ID, label_variants
from calib.uwbcsv import write_uwb_csv

log = logging.getLogger(__name__)

# In a run directory, beside uwb.log: what ``oluc simulate --ceiling`` writes.
CEILING_FILE = "ceiling.uwb.csv"


@dataclass(frozen=True, eq=False)
class CeilingRanges:
    """Per row of the session's ``labels.uwb.csv`` (same order): the session's labelled rows, and what a perfect
    per-range corrector outputs. range_mean_m: the conditional-mean correction (what a net trained for squared
    error approaches); range_median_m: the conditional median (the late excess's lognormal median removed);
    sigma_m: the standard deviation of what is left, from the profile (the white noise at its floor: on a weak first
    path it is larger)."""

    labels: UwbTable
    range_mean_m: NDArray[np.float64]
    range_median_m: NDArray[np.float64]
    sigma_m: NDArray[np.float64]


def per_range_ceiling(
    scenario: str, *, seed: int, minutes: float | None = None, profile: RadioProfile = DEFAULT_PROFILE,
    tags: int = 1,
) -> CeilingRanges:
    """The ranges a perfect per-range corrector would give on ``scenario`` simulated with ``seed`` and ``tags``
    (the run ``oluc simulate SCENARIO --seed SEED --tags N`` writes): the session's labels under six profiles
    (:func:`calib.sim.run.label_variants`, the geometry computed once)."""
    p = profile
    clean = dataclasses.replace(p, outlier_prob=0.0)  # the terms are differenced on runs without gross outliers
    variants = {
        "full": p,
        "clean": clean,
        "no_late_spread": dataclasses.replace(clean, late_log_sd=0.0, late_jitter_log_sd=0.0),
        "no_late": dataclasses.replace(clean, late_at_10db_m=0.0),
        "no_multipath_bias": dataclasses.replace(clean, multipath_bias_std_m=0.0),
        "no_range_noise": dataclasses.replace(clean, range_noise_m=0.0),
    }
    runs = label_variants(scenario, variants, seed=seed, minutes=minutes, tags=tags)
    full = runs["full"]
    if any(len(t) != len(full) or not np.array_equal(t.t_s, full.t_s) for t in runs.values()):
        # Dropouts depend on the first-path level only, so every variant keeps the same exchanges; if a profile
        # change ever broke that, the differences below would pair unrelated rows.
        raise InputError(f"{scenario}: the profile variants kept different exchanges; cannot difference them")
    r = runs["clean"].range_m
    multipath_m = r - runs["no_multipath_bias"].range_m
    noise_m = r - runs["no_range_noise"].range_m
    late_spread_m = r - runs["no_late_spread"].range_m  # late excess minus its lognormal median
    late_median_m = runs["no_late_spread"].range_m - runs["no_late"].range_m
    # Every other term is removed exactly; what stays is the noise, the multipath field and the late spread. On a
    # gross outlier the corrector removes the same predictable bias from a range that carries none of it.
    kept_m = multipath_m + noise_m + late_spread_m
    removed_m = r - full.true_range_m - kept_m
    range_median_m = full.range_m - removed_m
    spread = math.exp(0.5 * (p.late_log_sd**2 + p.late_jitter_log_sd**2))  # E[exp(s z)] for the two lognormals
    range_mean_m = range_median_m - (spread - 1.0) * late_median_m
    var_late = (late_median_m * spread) ** 2 * (math.exp(p.late_log_sd**2 + p.late_jitter_log_sd**2) - 1.0)
    sigma_m = np.sqrt(p.range_noise_m**2 + p.multipath_bias_std_m**2 + var_late)
    return CeilingRanges(full, range_mean_m, range_median_m, sigma_m)


def ceiling_table(ceiling: CeilingRanges, *, source: str | None = None) -> UwbTable:
    """The ceiling as a UWB CSV that ``oluc localize`` reads: ``t``, ``tag``, ``anchor``, ``range_m`` (the
    conditional-mean correction) and ``sigma_m`` (its 1-sigma), one row per labelled exchange."""
    lab = ceiling.labels
    tag = lab.tag if lab.has("tag") else np.full(len(lab), TAG_ID, dtype=object)
    return UwbTable.from_arrays(t=lab.t_s, tag=tag, anchor=lab.anchor, range_m=ceiling.range_mean_m,
                                extra={"sigma_m": [repr(float(s)) for s in ceiling.sigma_m]}, source=source)


def write_ceiling(scenario: str, run_dir: str | Path, *, seed: int, minutes: float | None = None,
                  tags: int = 1, profile: RadioProfile = DEFAULT_PROFILE) -> Path:
    """Write ``run_dir/ceiling.uwb.csv`` for the run ``simulate(scenario, run_dir, seed=..., minutes=...,
    tags=...)`` wrote; its rows are those of the run's labels.uwb.csv."""
    path = Path(run_dir) / CEILING_FILE
    ceiling = per_range_ceiling(scenario, seed=seed, minutes=minutes, profile=profile, tags=tags)
    write_uwb_csv(ceiling_table(ceiling, source=str(path)), path)
    return path
