"""``oluc localize UWB --site S [--model MODEL] --method {rls,gtsam,gtsam-fixed-lag} --out TRAJ [--tum F]``

With ``--model`` the cascade (numpy inference) gives each range its corrected value, sigma and p(LoS); without
it the estimators take the raw ranges with one default sigma, or columns a corrector already wrote
(``--corrected``, ``--range-column`` ...). The range baselines are options: ``--offset-from`` (constant offset per
anchor fitted on labelled files) and ``--pm-threshold-db`` (PM-threshold exclusion).
"""

from __future__ import annotations

import argparse
import logging
from typing import TYPE_CHECKING

import numpy as np

from app.commands._common import print_json
from calib.atomic import check_output_file
from calib.errors import InputError
from calib.measurement import UwbTable, concat
from calib.site import Site, read_site
from calib.trajectory import Trajectory, read_trajectory, write_trajectory, write_tum
from calib.uwbcsv import read_measurements
from fusion.baselines import ConstantOffset, fit_constant_offset
from fusion.conditioning import ConditioningConfig
from fusion.localize import (
    CORRECTED_COLUMNS,
    DEFAULT_SIGMA_M,
    METHODS,
    RangeSource,
    localize,
    measurements_for_tags,
    site_anchors,
)
from fusion.rls import RlsConfig
from fusion.selfcal import prior_from_site
from fusion.site_offsets import site_range_offsets
from fusion.smoother import SmootherConfig
from fusion.types import HeightProfile
from models.artifact import load_model

if TYPE_CHECKING:
    from models.cascade import CascadeModel

log = logging.getLogger(__name__)

SIGMA_COLUMN = "sigma_m"  # a UWB CSV's per-range 1-sigma of range_m, m


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("localize", help="trajectory from recorded ranges (RLS or GTSAM smoother)")
    p.add_argument("uwb", metavar="UWB", help="UWB CSV, recording or run directory")
    p.add_argument("--site", required=True, help="site.toml with the anchor positions")
    p.add_argument("--model", help="cascade model file: its corrected range, sigma and p(LoS) per range (with "
                                   "--noise, range and sigma from its per-class outputs)")
    p.add_argument("--method", choices=METHODS, default="rls")
    p.add_argument("--out", required=True, metavar="TRAJ", help="trajectory CSV to write")
    p.add_argument("--tum", metavar="F", help="also write the TUM format for evo")
    p.add_argument("--tag", help="localize only this tag")
    p.add_argument("--dim", choices=("auto", "2", "3"), default="auto",
                   help="2: track x, y at the tag's known height; auto: 2 where the site gives a height")
    p.add_argument("--height-m", type=float, help="the tag's height for 2-D (overrides the site file)")
    p.add_argument("--start-near", nargs=3, type=float, metavar=("X", "Y", "Z"),
                   help="a rough start position (m, site frame), only to choose between mirror fixes that "
                        "collinear or coplanar anchors leave")
    p.add_argument("--height-from", metavar="TRAJ",
                   help="2-D with the height taken, over time, from this trajectory's z (e.g. the truth where the "
                        "anchors are coplanar and z is unobservable: the result then uses truth z, say so)")
    g = p.add_argument_group("ranges")
    g.add_argument("--sigma-m", type=float, default=DEFAULT_SIGMA_M,
                   help=f"sigma of a range without its own, m (a '{SIGMA_COLUMN}' column, e.g. of the simulator's "
                        "ceiling.uwb.csv, gives each raw range its own)")
    g.add_argument("--range-column", help="use this column as the range (a corrector's output)")
    g.add_argument("--sigma-column", help="per-range sigma column, m")
    g.add_argument("--p-los-column", help="per-range p(LoS) column")
    g.add_argument("--corrected", action="store_true",
                   help="take the corrector's columns: range_corrected_m, sigma_corrected_m, p_los")
    g.add_argument("--noise", choices=("class", "mixture"),
                   help="range and sigma from the corrector's per-class columns by this rule")
    g.add_argument("--offset-from", nargs="+", metavar="LABELLED",
                   help="constant-offset baseline: fit the mean bias per anchor on these labelled files")
    g.add_argument("--pm-threshold-db", type=float, help="PM-threshold baseline: drop ranges with PM above this")
    r = p.add_argument_group("RLS")
    r.add_argument("--smooth-window", type=int, default=1, help="moving average over N ranges per anchor (1: off)")
    r.add_argument("--max-rate-mps", type=float, help="reject a range changing faster than this (extreme values)")
    r.add_argument("--max-range-m", type=float, help="reject ranges above this")
    r.add_argument("--min-range-m", type=float, default=0.0, help="reject ranges at or below this")
    r.add_argument("--gate-sigma", type=float, default=4.0, help="innovation gate in sigmas (0: off)")
    r.add_argument("--process-psd", type=float, default=1.0, help="random-walk diffusion, m^2/s")
    s = p.add_argument_group("smoother")
    s.add_argument("--motion", choices=("random_walk", "constant_velocity"), default="constant_velocity")
    s.add_argument("--robust", choices=("none", "huber", "cauchy"), default="huber")
    s.add_argument("--robust-k", type=float, help="robust threshold in sigmas")
    s.add_argument("--epoch-s", type=float, default=0.1, help="ranges within this span share one position")
    s.add_argument("--lag-s", type=float, default=3.0, help="fixed-lag window, s")
    s.add_argument("--accel-psd", type=float, default=1.0, help="constant-velocity acceleration PSD, m^2/s^3")
    s.add_argument("--no-covariance", action="store_true", help="skip the marginal covariances")
    s.add_argument("--self-calibrate", action="store_true",
                   help="estimate each anchor's constant range offset jointly with this walk's track (gtsam; "
                        "prior from the site's [range_offsets_sigma_m], else 0 +- 0.5 m); unresolved ones named")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=run)


def _fit_offset(paths: list[str]) -> ConstantOffset:
    tables = [read_measurements(pth) for pth in paths]
    lab = concat(tables)
    if not lab.has("true_range_m"):
        raise InputError("--offset-from needs labelled files (a true_range_m column)", path=paths[0])
    return fit_constant_offset(lab.anchor, lab.range_m, lab.true_range_m)


def _model_columns(model_path: str, table: UwbTable, model: CascadeModel | None = None) -> dict[str, np.ndarray]:
    """The cascade's outputs for every row (numpy inference), by the column names ``oluc correct`` writes."""
    model = load_model(model_path) if model is None else model
    return model.predict_table(table).columns()


def _site_offsets(site: Site, *, baseline: bool) -> dict[str, float]:
    """The site's [range_offsets_m], unless the constant-offset baseline (--offset-from) replaces them: both are
    the same per-anchor offset, and subtracting both would take it out twice."""
    offsets = site_range_offsets(site)
    if baseline and offsets:
        log.info("--offset-from given: the site's [range_offsets_m] are not applied")
        return {}
    return offsets


def _say_unresolved(tag: str, summary: dict | None) -> None:
    """Observability is reported, not assumed: name what the walk could not resolve (on stderr, via logging)."""
    if summary and summary["unresolved_offsets"]:
        log.warning("tag '%s': the walk does not resolve the range offsets of anchors %s: kept at their priors",
                    tag, ", ".join(summary["unresolved_offsets"]))


def compute_trajectory(args: argparse.Namespace, *, model: CascadeModel | None = None) -> tuple[Trajectory, dict]:
    """What ``oluc localize`` computes from its parsed ``args``, without writing it. ``model``: the cascade
    already loaded from ``args.model`` (``oluc batch`` loads it once per worker, not once per run)."""
    site = read_site(args.site)
    anchors = site_anchors(site)
    table = read_measurements(args.uwb)
    given = _model_columns(args.model, table, model) if args.model else None
    offset = _fit_offset(args.offset_from) if args.offset_from else None
    cols = {"range": args.range_column, "sigma": args.sigma_column, "p_los": args.p_los_column}
    if args.corrected or (given is not None and args.noise is None):
        cols = {k: v or CORRECTED_COLUMNS[k] for k, v in cols.items()}
    elif cols["sigma"] is None and cols["range"] is None and args.noise is None and SIGMA_COLUMN in table.extra:
        # A file that carries each range's sigma (ceiling.uwb.csv) is localized with it.
        log.info("%s: each range's sigma from its '%s' column", args.uwb, SIGMA_COLUMN)
        cols["sigma"] = SIGMA_COLUMN
    source = RangeSource(
        range_column=cols["range"], sigma_column=cols["sigma"], p_los_column=cols["p_los"],
        default_sigma_m=args.sigma_m, offset=offset, pm_threshold_db=args.pm_threshold_db, noise_rule=args.noise,
        range_offsets_m=_site_offsets(site, baseline=offset is not None),
    )
    selfcal = prior_from_site(site, anchors) if args.self_calibrate else None
    inputs = measurements_for_tags(table, anchors, source=source, columns=given)
    if args.tag is not None:
        inputs = [i for i in inputs if i.tag == args.tag]
        if not inputs:
            raise InputError(f"no measurements of tag '{args.tag}'", path=args.uwb)
    t_all, p_all, c_all, tag_all = [], [], [], []
    summary: dict = {"method": args.method, "tags": {}}
    profile = None
    if args.height_from:
        ref = read_trajectory(args.height_from)
        if len(ref) == 0:
            raise InputError("no samples to take the height from", path=args.height_from)
        profile = HeightProfile(ref.t_s, ref.p_site[:, 2])
    for inp in inputs:
        height = args.height_m if args.height_m is not None else site.tag_height_m(inp.tag)
        if args.dim == "3":
            height = None
            profile = None
        elif args.dim == "2" and height is None:
            raise InputError(f"--dim 2 needs the tag's height: give --height-m or [tags.{inp.tag or 'T'}] height_m",
                             path=args.site)
        cond = ConditioningConfig(smoothing_window=args.smooth_window, max_rate_mps=args.max_rate_mps,
                                  max_range_m=args.max_range_m, min_range_m=args.min_range_m)
        rls_cfg = RlsConfig(height_m=height, height_profile=profile, process_psd_m2_s=args.process_psd,
                            gate_sigma=args.gate_sigma if args.gate_sigma > 0 else None, conditioning=cond,
                            output_epoch_s=args.epoch_s)
        sm_cfg = SmootherConfig(height_m=height, height_profile=profile, epoch_s=args.epoch_s, motion=args.motion,
                                robust=args.robust, robust_k=args.robust_k, lag_s=args.lag_s,
                                accel_psd_m2_s3=args.accel_psd, covariance=not args.no_covariance)
        near = None if args.start_near is None else np.array(args.start_near)
        est, info = localize(inp.meas, anchors, method=args.method, rls_config=rls_cfg, smoother_config=sm_cfg,
                             near_site=near, self_calibration=selfcal)
        _say_unresolved(inp.tag, info.get("self_calibration"))
        t_all.append(est.t_s)
        p_all.append(est.p_site)
        cd = est.cov_diag()
        c_all.append(cd if cd is not None else np.full((len(est), 3), np.nan))
        tag_all.append(np.full(len(est), inp.tag, dtype=object))
        planar = height is not None or profile is not None
        summary["tags"][inp.tag] = {"n_ranges": len(inp.meas), "n_estimates": len(est), "dim": 2 if planar else 3,
                                    "height_from": args.height_from if profile is not None else None,
                                    "dropped": inp.dropped, **info}
    multi = len(inputs) > 1
    traj = Trajectory(np.concatenate(t_all), np.concatenate(p_all), np.concatenate(c_all),
                      np.concatenate(tag_all) if multi else None)
    return traj, summary


def run(args: argparse.Namespace) -> int:
    for out in (args.out, args.tum):
        if out is not None:
            check_output_file(out)
    traj, summary = compute_trajectory(args)
    write_trajectory(traj, args.out)
    if args.tum:
        write_tum(traj, args.tum)
    summary["out"] = str(args.out)
    if args.json:
        print_json(summary)
    else:
        for tag, s in summary["tags"].items():
            print(f"tag '{tag}': {s['n_estimates']} estimates from {s['n_ranges']} ranges ({args.method}, "
                  f"{s['dim']}-D) -> {args.out}")
            if "self_calibration" in s:
                sc = s["self_calibration"]
                print("  range offsets, m: " + ", ".join(
                    f"{a} {v:+.3f} +- {sc['offsets_sigma_m'][a]:.3f}" for a, v in sc["offsets_m"].items()))
    return 0
