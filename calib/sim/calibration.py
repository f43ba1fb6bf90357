"""The radio profile against Fontaine IIoT19: the same static links, simulated, and their statistics side by side.

``python -m calib.sim.calibration`` prints the table (bias mean and RMSE per class, PM quantiles per class);
``--fit`` re-runs the fit that produced the frozen default profile (PROFILE.md says how it was used).

The IIoT19 hall is not modelled obstacle by obstacle. Its 248 links are replayed as they were: each link's true
distance, the anchor and tag heights from the meta file, its class and its number of samples. What the data does
not record is drawn: both devices upright with a random heading, the link's smooth-field values, and for an NLoS
link the first-path loss of whatever blocked it (a gamma distribution, fitted: :class:`HallObstacles`). The hall's
blockers are machines and racks, taken as diffracting (no slab delay), so their excess delay is late detection.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError
from calib.records.measurement import UwbTable, concat
from calib.sim.radio import DEFAULT_PROFILE, Blockage, FieldValues, LinkGeometry, RadioProfile, measure

log = logging.getLogger(__name__)

PM_QUANTILES = (0.05, 0.10, 0.25, 0.50, 0.75, 0.90, 0.95)
BIAS_QUANTILES = (0.05, 0.25, 0.50, 0.75, 0.95)
LEVEL_QUANTILES = (0.10, 0.50, 0.90)


@dataclass(frozen=True)
class HallObstacles:
    """First-path loss of the IIoT19 hall's NLoS blockers, dB per link: Gamma(shape, scale). Fitted, harness only."""

    fp_loss_shape: float = 4.5
    fp_loss_scale_db: float = 3.2


DEFAULT_HALL = HallObstacles()


@dataclass(frozen=True, eq=False)
class StaticLinks:
    """Labelled static measurements: the table (range, true range, RSS, FPPL, label, the link id as its group) and
    the antenna heights z_tag_m and z_anchor_m (N,) of each row (NaN where unknown)."""

    table: UwbTable
    z_tag_m: NDArray[np.float64]
    z_anchor_m: NDArray[np.float64]

    @property
    def nlos(self) -> NDArray[np.bool_]:
        return self.table.nlos == 1


def iiot19_links(folder: str | Path) -> StaticLinks:
    """IIoT19's labelled rows through the project's importer (:mod:`calib.importers.fontaine`): bias = range -
    true range, the published RX_power and FP_power, label 1 = NLoS; heights and links from the meta file."""
    from calib.importers.fontaine import load_subset, read_iiot19_site, subset_paths

    table = load_subset(folder, "iiot19")
    site = read_iiot19_site(subset_paths(Path(folder), "iiot19")[1])
    location = table.extra["location"]
    return StaticLinks(
        table,
        np.array([site.points[loc][2] for loc in location]),
        np.array([site.anchors[a][2] for a in table.anchor]),
    )


def simulate_links(
    links: StaticLinks,
    *,
    profile: RadioProfile = DEFAULT_PROFILE,
    hall: HallObstacles = DEFAULT_HALL,
    seed: int = 0,
    default_z_tag_m: float = 1.5,
    default_z_anchor_m: float = 2.5,
) -> StaticLinks:
    """The same links through the radio model. Rows whose exchange failed are left out, as a real log lacks them,
    and so are the model's gross outliers: IIoT19 holds none (its LoS biases stay within 0.44 m), so the published
    set was screened, and their rate is an assumption of the profile, not something IIoT19 can calibrate."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 19]))
    true_range_m = links.table.true_range_m
    ids, first, inverse = np.unique(links.table.group.astype(str), return_index=True, return_inverse=True)
    k = len(ids)
    d = true_range_m[first]
    zt = np.where(np.isfinite(links.z_tag_m[first]), links.z_tag_m[first], default_z_tag_m)
    za = np.where(np.isfinite(links.z_anchor_m[first]), links.z_anchor_m[first], default_z_anchor_m)
    dz = np.clip(za - zt, -d, d)
    d_h = np.sqrt(np.maximum(d * d - dz * dz, 0.0))
    bearing, yaw_tag, yaw_anchor = rng.uniform(0.0, 2.0 * np.pi, (3, k))
    u_site = np.column_stack([d_h * np.cos(bearing), d_h * np.sin(bearing), dz]) / d[:, None]

    def to_body(u: NDArray[np.float64], yaw: NDArray[np.float64]) -> NDArray[np.float64]:
        c, s = np.cos(yaw), np.sin(yaw)
        return np.column_stack([c * u[:, 0] + s * u[:, 1], -s * u[:, 0] + c * u[:, 1], u[:, 2]])

    z_fields = rng.standard_normal((4, k))
    nlos_link = links.nlos[first]
    a_fp = np.where(nlos_link, rng.gamma(hall.fp_loss_shape, hall.fp_loss_scale_db, k), 0.0)

    geom = LinkGeometry(
        range_m=true_range_m.copy(),
        u_tag_body=to_body(u_site, yaw_tag)[inverse],
        u_anchor_body=to_body(-u_site, yaw_anchor)[inverse],
        h_tag_m=zt[inverse],
        h_anchor_m=za[inverse],
        d_horizontal_m=d_h[inverse],
    )
    block = Blockage(a_fp[inverse], np.zeros(len(inverse)), nlos_link[inverse])
    fields = FieldValues(*(z[inverse] for z in z_fields))
    out = measure(profile, geom, block, fields, rng)
    keep = out.received & ~out.outlier
    real = links.table.select(keep)
    table = UwbTable.from_arrays(
        anchor=real.anchor, range_m=out.range_m[keep], true_range_m=real.true_range_m, rss_dbm=out.rss_dbm[keep],
        fppl_dbm=out.fppl_dbm[keep], nlos=real.nlos, group=real.group, source=f"simulated seed {seed}",
    )
    return StaticLinks(table, geom.h_tag_m[keep], geom.h_anchor_m[keep])


def simulate_pooled(
    links: StaticLinks,
    *,
    profile: RadioProfile = DEFAULT_PROFILE,
    hall: HallObstacles = DEFAULT_HALL,
    seeds: Sequence[int] = (0, 1, 2, 3, 4),
) -> StaticLinks:
    """:func:`simulate_links` over several seeds, stacked: 74 LoS links are too few for one draw of the per-link
    unknowns (headings, fields, blocker loss) to pin a statistic down."""
    runs = [simulate_links(links, profile=profile, hall=hall, seed=s) for s in seeds]
    return StaticLinks(concat(r.table for r in runs), np.concatenate([r.z_tag_m for r in runs]),
                       np.concatenate([r.z_anchor_m for r in runs]))


def class_stats(data: StaticLinks) -> dict[str, dict[str, float]]:
    """Per class ("los", "nlos"): n, bias mean and RMSE (m), and PM quantiles (dB, keys pm_q05 ...)."""
    out: dict[str, dict[str, float]] = {}
    for name, mask in (("los", ~data.nlos), ("nlos", data.nlos)):
        b, pm = data.table.bias_m[mask], data.table.pm_db[mask]
        row: dict[str, float] = {"n": float(mask.sum())}
        row["bias_mean_m"] = float(b.mean()) if len(b) else math.nan
        row["bias_rmse_m"] = float(np.sqrt(np.mean(b * b))) if len(b) else math.nan
        for q in PM_QUANTILES:
            row[f"pm_q{round(q * 100):02d}"] = float(np.quantile(pm, q)) if len(pm) else math.nan
        for q in BIAS_QUANTILES:
            row[f"bias_q{round(q * 100):02d}"] = float(np.quantile(b, q)) if len(b) else math.nan
        row["corr_bias_pm"] = float(np.corrcoef(b, pm)[0, 1]) if len(b) > 2 else math.nan
        for col, values in (("rss", data.table.rss_dbm[mask]), ("fppl", data.table.fppl_dbm[mask])):
            for q in LEVEL_QUANTILES:
                row[f"{col}_q{round(q * 100):02d}"] = float(np.quantile(values, q)) if len(values) else math.nan
        out[name] = row
    return out


def format_table(real: dict[str, dict[str, float]], sim: dict[str, dict[str, float]]) -> str:
    keys = ["n", "bias_mean_m", "bias_rmse_m"] + [f"pm_q{round(q * 100):02d}" for q in PM_QUANTILES]
    keys += [f"bias_q{round(q * 100):02d}" for q in BIAS_QUANTILES] + ["corr_bias_pm"]
    keys += [f"{c}_q{round(q * 100):02d}" for c in ("rss", "fppl") for q in LEVEL_QUANTILES]
    lines = [f"{'statistic':<14}{'class':<7}{'IIoT19':>10}{'simulator':>11}{'sim - real':>12}"]
    for cls in ("los", "nlos"):
        for key in keys:
            r, s = real[cls][key], sim[cls][key]
            if key == "n":
                lines.append(f"{key:<14}{cls:<7}{r:>10.0f}{s:>11.0f}{'':>12}")
            else:
                lines.append(f"{key:<14}{cls:<7}{r:>10.3f}{s:>11.3f}{s - r:>+12.3f}")
    return "\n".join(lines)


def _objective_terms(real: dict, sim: dict) -> NDArray[np.float64]:
    # Scales: 1 cm of bias mean, 5 % of RMSE, 0.5 dB of a PM quantile, 3 cm of a bias quantile, 0.1 of the
    # bias-PM correlation and 1 dB of an RSS or FPPL quantile weigh the same. The later ones keep the shape and
    # the levels, not only the moments the test checks.
    terms = []
    for cls in ("los", "nlos"):
        terms.append((sim[cls]["bias_mean_m"] - real[cls]["bias_mean_m"]) / 0.01)
        terms.append((sim[cls]["bias_rmse_m"] / real[cls]["bias_rmse_m"] - 1.0) / 0.05)
        for q in PM_QUANTILES:
            key = f"pm_q{round(q * 100):02d}"
            terms.append((sim[cls][key] - real[cls][key]) / 0.5)
        for q in BIAS_QUANTILES:
            key = f"bias_q{round(q * 100):02d}"
            terms.append((sim[cls][key] - real[cls][key]) / 0.03)
        terms.append((sim[cls]["corr_bias_pm"] - real[cls]["corr_bias_pm"]) / 0.1)
        for c in ("rss", "fppl"):
            for q in LEVEL_QUANTILES:
                key = f"{c}_q{round(q * 100):02d}"
                terms.append((sim[cls][key] - real[cls][key]) / 1.0)
    return np.asarray(terms)


FIT_PARAMETERS = (
    "p1m_dbm",
    "antenna_delay_offset_m",
    "fp_ratio_bias_m_per_db",
    "pattern_back_loss_db",
    "pattern_total_fraction",
    "ground_bias_m",
    "multipath_bias_std_m",
    "multipath_gain_median_db",
    "multipath_gain_log_sd",
    "late_at_10db_m",
    "late_log_sd",
    "nlos_total_fraction",
)
# Each fitted value is clipped into its physical range before use.
_FIT_BOUNDS: dict[str, tuple[float, float]] = {
    "pattern_back_loss_db": (0.0, 20.0),
    "pattern_total_fraction": (0.0, 1.0),
    "ground_bias_m": (0.0, 0.5),
    "multipath_bias_std_m": (0.0, 0.2),
    "multipath_gain_median_db": (0.01, 10.0),
    "multipath_gain_log_sd": (0.0, 2.0),
    "late_at_10db_m": (0.0, 2.0),
    "late_log_sd": (0.0, 3.0),
    "nlos_total_fraction": (0.0, 1.0),
}


def fit(
    real: StaticLinks,
    *,
    start: RadioProfile = DEFAULT_PROFILE,
    hall: HallObstacles = DEFAULT_HALL,
    seeds: Sequence[int] = (0, 1, 2, 3, 4),
    max_evals: int = 1200,
) -> tuple[RadioProfile, HallObstacles, float]:
    """Nelder-Mead over :data:`FIT_PARAMETERS` and the hall's gamma, on the pooled statistics of fixed seeds
    (common random numbers, so the objective is smooth enough for a simplex)."""
    from scipy.optimize import minimize  # only the fit needs scipy

    real_stats = class_stats(real)
    x0 = np.array([getattr(start, k) for k in FIT_PARAMETERS] + [hall.fp_loss_shape, hall.fp_loss_scale_db])

    def unpack(x: NDArray[np.float64]) -> tuple[RadioProfile, HallObstacles]:
        vals = dict(zip(FIT_PARAMETERS, x[: len(FIT_PARAMETERS)].tolist()))
        for key, (lo, hi) in _FIT_BOUNDS.items():
            vals[key] = float(np.clip(vals[key], lo, hi))
        h = HallObstacles(max(float(x[-2]), 0.1), max(float(x[-1]), 0.1))
        return replace(start, **vals), h

    def loss(x: NDArray[np.float64]) -> float:
        prof, h = unpack(x)
        sim = simulate_pooled(real, profile=prof, hall=h, seeds=seeds)
        return float(np.sum(_objective_terms(real_stats, class_stats(sim)) ** 2))

    res = minimize(loss, x0, method="Nelder-Mead", options={"maxfev": max_evals, "xatol": 1e-4, "fatol": 1e-3})
    prof, h = unpack(res.x)
    return prof, h, float(res.fun)


def _default_data_dir() -> Path:
    return Path(__file__).resolve().parents[2].parent / "shared" / "data" / "fontaine-idlab"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m calib.sim.calibration", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=None, help="folder holding features_IIoT_19.csv (and meta)")
    parser.add_argument("--seeds", type=int, default=5, help="pool this many seeds, 0..N-1 (default 5)")
    parser.add_argument("--fit", action="store_true", help="re-run the fit from the default profile and print it")
    args = parser.parse_args(argv)
    folder = args.data or _default_data_dir()
    try:
        real = iiot19_links(folder)
    except InputError as exc:
        print(f"calibration: error: {exc}", file=sys.stderr)
        return 2
    profile, hall = DEFAULT_PROFILE, DEFAULT_HALL
    if args.fit:
        profile, hall, value = fit(real)
        print(f"fit objective {value:.3f}")
        for k in FIT_PARAMETERS:
            print(f"  {k} = {getattr(profile, k):.4f}")
        print(f"  hall.fp_loss_shape = {hall.fp_loss_shape:.4f}\n  hall.fp_loss_scale_db = {hall.fp_loss_scale_db:.4f}")
    sim = simulate_pooled(real, profile=profile, hall=hall, seeds=tuple(range(args.seeds)))
    print(format_table(class_stats(real), class_stats(sim)))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
