"""``oluc localize UWB --site S [--model MODEL] --method M --out TRAJ [--tum F] [--posterior CSV]``

With ``--model`` the cascade (numpy inference) gives each range its corrected value, sigma and p(LoS); without
it the estimators take the raw ranges with one default sigma, or columns a corrector already wrote
(``--corrected``, ``--range-column`` ...). The range baselines are options: ``--offset-from`` (constant offset per
anchor fitted on labelled files) and ``--pm-threshold-db`` (PM-threshold exclusion); the position baseline, ANN
fusion, is ``--ann-fusion NET`` or ``--ann-fusion-from RUN...`` (:mod:`app.ann_fusion`).
"""

from __future__ import annotations

import argparse
import logging
from typing import TYPE_CHECKING

import numpy as np

from app import ann_fusion
from app.argtools import add_field_option, add_json_option, config_from_args, examples, field_default
from app.commands._common import print_json
from calib.errors import InputError
from calib.io.atomic import atomic_file, check_output_file
from calib.io.site import Site, read_site
from calib.io.trajectory import Trajectory, read_trajectory, write_trajectory, write_tum
from calib.io.uwbcsv import read_measurements
from calib.records.correction import P_LOS_COLUMN, RANGE_COLUMN, SIGMA_COLUMN, Correction, read_correction
from calib.records.measurement import UwbTable, concat
from fusion.baselines import ConstantOffset, fit_constant_offset
from fusion.conditioning import ConditioningConfig
from fusion.estimator import EstimatorOptions, Track, choose_height
from fusion.estimators import METHODS, localize
from fusion.localize import SIGMA_SCALE_LIMIT, RangeSource, TagInput, measurements_for_tags, site_anchors
from fusion.rls import RlsConfig
from fusion.selfcal import SelfCalPrior, prior_from_site
from fusion.site_offsets import site_range_offsets, site_range_scales
from fusion.smoother import SmootherConfig
from fusion.types import HeightProfile
from models.artifact import load_model

if TYPE_CHECKING:
    from models.cascade import CascadeModel

log = logging.getLogger(__name__)

SIGMA_SCALE_AUTO = "auto"
SMOOTHER_PREFIX = "gtsam"  # the factor-graph methods' names (fusion.estimators): those --sigma-scale auto rescales
RAW_SIGMA_COLUMN = "sigma_m"  # a UWB CSV's per-range 1-sigma of the raw range_m, m (the simulator's ceiling file)


# The options that fill each config field by field (dest = the field's name; default and choices from the class).
_RANGE_FIELDS = ("default_sigma_m", "pm_threshold_db", "noise_rule")
_CONDITIONING_FIELDS = ("smoothing_window", "max_rate_mps", "max_range_m", "min_range_m")
_RLS_FIELDS = ("process_psd_m2_s",)
_SMOOTHER_FIELDS = ("epoch_s", "motion", "robust", "robust_k", "lag_s", "accel_psd_m2_s3", "covariance")

_METHOD_HELP = ("rls: recursive least squares, one estimate per --epoch-s (fast, causal); gtsam: batch smoother "
                "over the whole walk; gtsam-fixed-lag: the smoother over a --lag-s window, as live; the -nlos "
                "forms weigh each range's LoS and NLoS hypotheses (--model) by a per-link class state over time "
                "(gtsam-nlos: forward-backward, EM with the smoother's residuals; rls-nlos, gtsam-fixed-lag-nlos: "
                "forward only) and report each range's posterior p(LoS) (--posterior)")
POSTERIOR_HEADER = "row,t,tag,anchor,p_los,p_los_posterior\n"


def _add_range_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("ranges")
    add_field_option(g, "--sigma-m", RangeSource, "default_sigma_m", metavar="M",
                     help=f"sigma of a range without its own, m (a '{RAW_SIGMA_COLUMN}' column, e.g. of the "
                          "simulator's ceiling.uwb.csv, gives each raw range its own)")
    g.add_argument("--range-column", metavar="COL",
                   help="use this column as the range, a corrector's output (default: range_m)")
    g.add_argument("--sigma-column", metavar="COL",
                   help="per-range sigma column, m (default: --sigma-m for every range)")
    g.add_argument("--p-los-column", metavar="COL", help="per-range p(LoS) column (default: p(LoS) unknown)")
    g.add_argument("--corrected", action="store_true",
                   help="take the corrector's columns: " + ", ".join((RANGE_COLUMN, SIGMA_COLUMN, P_LOS_COLUMN)))
    add_field_option(g, "--noise", RangeSource, "noise_rule",
                     help="range and sigma from the corrector's per-class columns by this rule (default: its "
                          "range_corrected_m and sigma_corrected_m)")
    g.add_argument("--offset-from", nargs="+", metavar="LABELLED",
                   help="constant-offset baseline: fit the mean bias per anchor on these labelled files (default: "
                        "the site's [range_offsets_m], if any)")
    add_field_option(g, "--pm-threshold-db", RangeSource, "pm_threshold_db", metavar="DB",
                     help="PM-threshold baseline: drop ranges with PM above this (default: keep all)")
    g.add_argument("--sigma-scale", type=_sigma_scale, default=SIGMA_SCALE_AUTO, metavar="K|auto",
                   help="factor on the corrector's sigmas (each class's too). auto (default): for the smoother "
                        "methods with --model, --sigma-m / the model's reference LoS sigma, so that a range the "
                        "cascade rates a typical LoS one gets a raw range's sigma and the cascade sets only the "
                        "relative weights (its sigmas are calibrated on static training links, tighter than a "
                        "walk's errors); 1 for the RLS methods and without a model. 1: the sigmas as calibrated")


def _sigma_scale(text: str) -> float | str:
    if text == SIGMA_SCALE_AUTO:
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number or '{SIGMA_SCALE_AUTO}', got '{text}'")
    if not (np.isfinite(value) and 1.0 / SIGMA_SCALE_LIMIT <= value <= SIGMA_SCALE_LIMIT):
        raise argparse.ArgumentTypeError(f"the sigma scale must be positive, {1.0 / SIGMA_SCALE_LIMIT:g} to "
                                         f"{SIGMA_SCALE_LIMIT:g}, got {text}")
    return value


def sigma_scale(args: argparse.Namespace, model: CascadeModel | None) -> float:
    """The factor on the corrector's sigmas that ``--sigma-scale`` asks for.

    ``auto`` maps the cascade's sigmas onto the level the estimators give a raw range, for the smoothers only. Why
    (bench/accuracy_hanyang.py, six walks): the calibrated sigmas (about 0.045 m, from held-out static links) are
    3-5 times below what the corrected ranges miss the walks' truth by, and the smoother, held to them, follows
    each range's lateral error; with raw ranges the same tight level costs the smoother too (mean 2-D RMSE x 1.02).
    The RLS's random-walk tracking mostly gains from the tight level instead (raw ranges at 0.045 m: x 0.80-0.92 on
    the four A-site walks, x 1.01-1.05 on the two B-site ones), so it keeps it. Where the cascade's reference sigma
    is near the raw level already (the simulated venue's lab model: factor 1.1) auto changes little.
    """
    if args.sigma_scale != SIGMA_SCALE_AUTO:
        return float(args.sigma_scale)
    if model is None or not args.method.startswith(SMOOTHER_PREFIX):
        return 1.0
    return float(args.default_sigma_m / model.reference_sigma_m)


def _sigma_scale_of_source(args: argparse.Namespace, model: CascadeModel | None,
                           correction: Correction | None) -> float:
    """:func:`sigma_scale` where a corrector gives the sigmas; 1 for raw ranges, whose sigma is ``--sigma-m`` (a
    number given for them is said, not dropped without a word)."""
    if correction is not None:
        return sigma_scale(args, model)
    if args.sigma_scale != SIGMA_SCALE_AUTO:
        log.warning("--sigma-scale %s: no corrector's sigmas to scale (raw ranges); --sigma-m sets theirs",
                    args.sigma_scale)
    return 1.0


def _add_rls_options(p: argparse.ArgumentParser) -> None:
    r = p.add_argument_group("RLS")
    add_field_option(r, "--smooth-window", ConditioningConfig, "smoothing_window", metavar="N",
                     help="moving average over N ranges per anchor (1: off)")
    add_field_option(r, "--max-rate-mps", ConditioningConfig, "max_rate_mps", metavar="MPS",
                     help="reject a range changing faster than this, m/s (default: no limit)")
    add_field_option(r, "--max-range-m", ConditioningConfig, "max_range_m", metavar="M",
                     help="reject ranges above this, m (default: no limit)")
    add_field_option(r, "--min-range-m", ConditioningConfig, "min_range_m", metavar="M",
                     help="reject ranges at or below this, m")
    r.add_argument("--gate-sigma", type=float, default=field_default(RlsConfig, "gate_sigma"), metavar="K",
                   help="innovation gate in sigmas (0: off)")
    add_field_option(r, "--process-psd", RlsConfig, "process_psd_m2_s", metavar="Q",
                     help="random-walk diffusion, m^2/s")


def _add_smoother_options(p: argparse.ArgumentParser) -> None:
    s = p.add_argument_group("smoother")
    add_field_option(s, "--motion", SmootherConfig, "motion", help="motion model between epochs")
    add_field_option(s, "--robust", SmootherConfig, "robust", help="robust kernel on each range")
    add_field_option(s, "--robust-k", SmootherConfig, "robust_k", metavar="K",
                     help="robust threshold in sigmas (default: the kernel's usual constant)")
    add_field_option(s, "--epoch-s", SmootherConfig, "epoch_s", metavar="S",
                     help="ranges within this span share one position, s (the RLS's output step too)")
    add_field_option(s, "--lag-s", SmootherConfig, "lag_s", metavar="S", help="fixed-lag window, s")
    add_field_option(s, "--accel-psd", SmootherConfig, "accel_psd_m2_s3", metavar="Q",
                     help="constant-velocity acceleration PSD, m^2/s^3")
    s.add_argument("--no-covariance", dest="covariance", action="store_false",
                   default=field_default(SmootherConfig, "covariance"),
                   help="skip the marginal covariances (default: computed)")
    s.add_argument("--self-calibrate", action="store_true",
                   help="estimate each anchor's constant range offset jointly with this walk's track (gtsam; "
                        "prior from the site's [range_offsets_sigma_m], else 0 +- 0.5 m); unresolved ones named")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "localize", help="trajectory from recorded ranges (RLS or GTSAM smoother)",
        epilog=examples("oluc localize run/ --site run/site.toml --out traj.csv",
                        "oluc localize run/uwb.log --site run/site.toml --model oluc.json --method gtsam "
                        "--out traj.csv --tum traj.tum",
                        "oluc localize walk3/ --site walk3/site.toml --ann-fusion-from walk1/ walk2/ --out traj.csv"))
    p.add_argument("uwb", metavar="UWB", help="UWB CSV, recording or run directory")
    p.add_argument("--site", required=True, metavar="S", help="site.toml with the anchor positions")
    p.add_argument("--model", metavar="MODEL",
                   help="cascade model file: its corrected range, sigma and p(LoS) per range (with --noise, range "
                        "and sigma from its per-class outputs; default: the raw ranges)")
    p.add_argument("--method", choices=METHODS, default="rls", help=_METHOD_HELP)
    p.add_argument("--out", required=True, metavar="TRAJ", help="trajectory CSV to write")
    p.add_argument("--tum", metavar="F", help="also write the TUM format for evo")
    p.add_argument("--posterior", metavar="CSV",
                   help="also write each range's p(LoS) from the corrector and its posterior given the walk (the "
                        "-nlos methods): row (of the input table, from 0), t, tag, anchor, p_los, p_los_posterior")
    p.add_argument("--tag", help="localize only this tag (default: every tag, each on its own)")
    p.add_argument("--dim", choices=("auto", "2", "3"), default="auto",
                   help="2: track x, y at the tag's known height; auto: 2 where the site gives a height")
    p.add_argument("--height-m", type=float, metavar="M",
                   help="the tag's height for 2-D, m (default: the site file's [tags] height_m)")
    p.add_argument("--start-near", nargs=3, type=float, metavar=("X", "Y", "Z"),
                   help="a rough start position (m, site frame), only to choose between mirror fixes that "
                        "collinear or coplanar anchors leave")
    p.add_argument("--height-from", metavar="TRAJ",
                   help="2-D with the height taken, over time, from this trajectory's z (e.g. the truth where the "
                        "anchors are coplanar and z is unobservable: the result then uses truth z, say so)")
    _add_range_options(p)
    _add_rls_options(p)
    _add_smoother_options(p)
    ann_fusion.add_options(p)
    add_json_option(p)
    p.set_defaults(func=run)


def _fit_offset(paths: list[str]) -> ConstantOffset:
    tables = [read_measurements(pth) for pth in paths]
    lab = concat(tables)
    if not lab.has("true_range_m"):
        raise InputError("--offset-from needs labelled files (a true_range_m column)", path=paths[0])
    return fit_constant_offset(lab.anchor, lab.range_m, lab.true_range_m)


def _correction(args: argparse.Namespace, table: UwbTable, model: CascadeModel | None) -> Correction | None:
    """The correction the estimators take: the cascade's (``--model``), one a corrector wrote into the file's
    columns (``--corrected``, ``--range-column`` ..., ``--noise``), or None for the raw ranges."""
    names = (args.range_column, args.sigma_column, args.p_los_column)
    if args.model:
        model = load_model(args.model) if model is None else model
        out = model.predict_table(table)
        if names == (None, None, None):
            return out.correction()
        cols = out.columns()  # a column of the cascade's other than the combined one, by name
        pick = [n or d for n, d in zip(names, (RANGE_COLUMN, SIGMA_COLUMN, P_LOS_COLUMN))]
        unknown = [n for n in pick if n not in cols]
        if unknown:
            raise InputError(f"the cascade has no output {unknown[0]} (it has {', '.join(cols)})")
        return Correction(cols[pick[2]], cols[pick[0]], cols[pick[1]], out.correction().classes)
    if args.corrected:
        names = (args.range_column or RANGE_COLUMN, args.sigma_column or SIGMA_COLUMN,
                 args.p_los_column or P_LOS_COLUMN)
    if names == (None, None, None) and args.noise_rule is None:
        if RAW_SIGMA_COLUMN not in table.extra:
            return None
        log.info("%s: each range's sigma from its '%s' column", args.uwb, RAW_SIGMA_COLUMN)
        names = (None, RAW_SIGMA_COLUMN, None)
    return read_correction(table, range_column=names[0], sigma_column=names[1], p_los_column=names[2],
                           classes=args.noise_rule is not None, default_sigma_m=args.default_sigma_m)


def _site_calibration(site: Site, *, baseline: bool) -> tuple[dict[str, float], dict[str, float]]:
    """The site's [range_offsets_m] and [range_scale], unless the constant-offset baseline (--offset-from) replaces
    them: both are the same per-anchor offset, subtracting both would take it out twice, and the scale was fitted
    together with the site's offsets."""
    offsets, scales = site_range_offsets(site), site_range_scales(site)
    if baseline and (offsets or scales):
        log.info("--offset-from given: the site's [range_offsets_m] and [range_scale] are not applied")
        return {}, {}
    return offsets, scales


def _say_unresolved(tag: str, summary: dict | None) -> None:
    """Observability is reported, not assumed: name what the walk could not resolve (on stderr, via logging)."""
    if summary and summary["unresolved_offsets"]:
        log.warning("%sthe walk does not resolve the range offsets of anchors %s: kept at their priors",
                    f"tag '{tag}': " if tag else "", ", ".join(summary["unresolved_offsets"]))


def _options(args: argparse.Namespace, site: Site, tag: str, profile: HeightProfile | None,
             selfcal: SelfCalPrior | None) -> EstimatorOptions:
    """The estimator options ``args`` give for one tag."""
    height = choose_height(args.dim, site_height_m=site.tag_height_m(tag), height_m=args.height_m, profile=profile,
                           tag=tag, site_path=args.site)
    cond = config_from_args(ConditioningConfig, args, _CONDITIONING_FIELDS)
    rls = config_from_args(RlsConfig, args, _RLS_FIELDS, gate_sigma=args.gate_sigma if args.gate_sigma > 0 else None,
                           conditioning=cond, output_epoch_s=args.epoch_s)
    smoother = config_from_args(SmootherConfig, args, _SMOOTHER_FIELDS)
    near = None if args.start_near is None else np.array(args.start_near)
    return EstimatorOptions(height=height, rls=rls, smoother=smoother, near_site=near, self_calibration=selfcal)


def _height_profile(args: argparse.Namespace) -> HeightProfile | None:
    if not args.height_from:
        return None
    ref = read_trajectory(args.height_from)
    if len(ref) == 0:
        raise InputError("no samples to take the height from", path=args.height_from)
    return HeightProfile(ref.t_s, ref.p_site[:, 2])


def compute_trajectory(args: argparse.Namespace, *, model: CascadeModel | None = None) -> tuple[Trajectory, dict]:
    """What ``oluc localize`` computes from its parsed ``args``, without writing it. ``model``: the cascade
    already loaded from ``args.model`` (``oluc batch`` loads it once per worker, not once per run)."""
    traj, summary, _ = compute_with_posterior(args, model=model)
    return traj, summary


def compute_with_posterior(
    args: argparse.Namespace, *, model: CascadeModel | None = None,
) -> tuple[Trajectory, dict, list[str]]:
    """:func:`compute_trajectory`, and the lines of the ``--posterior`` file (empty where no method gave one)."""
    site = read_site(args.site)
    anchors = site_anchors(site)
    table = read_measurements(args.uwb)
    if args.model and model is None:
        model = load_model(args.model)
    correction = _correction(args, table, model)
    offset = _fit_offset(args.offset_from) if args.offset_from else None
    offsets, scales = _site_calibration(site, baseline=offset is not None)
    source = config_from_args(RangeSource, args, _RANGE_FIELDS, offset=offset, range_offsets_m=offsets,
                              range_scales=scales,
                              sigma_scale=_sigma_scale_of_source(args, model, correction))
    selfcal = prior_from_site(site, anchors) if args.self_calibrate else None
    inputs = measurements_for_tags(table, anchors, source=source, correction=correction)
    if args.tag is not None:
        inputs = [i for i in inputs if i.tag == args.tag]
        if not inputs:
            raise InputError(f"no measurements of tag '{args.tag}'", path=args.uwb)
    profile = _height_profile(args)
    tracks, posterior = [], []
    summary: dict = {"method": args.method, "sigma_scale": source.sigma_scale, "tags": {}}
    for inp in inputs:
        options = _options(args, site, inp.tag, profile, selfcal)
        track = localize(inp.meas, anchors, method=args.method, options=options)
        _say_unresolved(inp.tag, track.info.get("self_calibration"))  # type: ignore[arg-type]
        tracks.append((inp.tag, track))
        posterior.extend(_posterior_lines(inp, track, anchors.ids))
        summary["tags"][inp.tag] = {
            "n_ranges": len(inp.meas), "n_estimates": len(track), "dim": options.height.dim,
            "height_from": args.height_from if options.height.profile is not None else None,
            "dropped": inp.dropped, **track.info}
    traj = _trajectory(tracks)
    net = ann_fusion.ann_fusion_net(args, lambda a: compute_trajectory(a, model=model)[0])
    if net is not None:
        traj = ann_fusion.apply(net[0], traj)
        summary["ann_fusion"] = net[1]
    return traj, summary, posterior


def _posterior_lines(inp: TagInput, track: Track, anchor_ids: tuple[str, ...]) -> list[str]:
    """One CSV line per range the estimator saw: its table row, time, tag, anchor, p(LoS) in and posterior out
    (empty cells: unknown, or a range before the track's start)."""
    g = track.p_los_posterior
    if g is None or inp.rows is None:
        return []
    m = inp.meas
    cell = lambda x: "" if not np.isfinite(x) else f"{x:.4f}"  # noqa: E731
    return [f"{row},{t:.6f},{inp.tag},{anchor_ids[j]},{cell(p)},{cell(q)}\n"
            for row, t, j, p, q in zip(inp.rows.tolist(), m.t_s.tolist(), m.anchor_idx.tolist(), m.p_los.tolist(),
                                       g.tolist())]


def _trajectory(tracks: list[tuple[str, Track]]) -> Trajectory:
    """Every tag's track in one trajectory (tagged where there are several)."""
    cov = [t.cov_diag() for _, t in tracks]
    return Trajectory(np.concatenate([t.t_s for _, t in tracks]), np.concatenate([t.p_tag_site for _, t in tracks]),
                      np.concatenate([c if c is not None else np.full((len(t), 3), np.nan)
                                      for c, (_, t) in zip(cov, tracks)]),
                      np.concatenate([np.full(len(t), tag, dtype=object) for tag, t in tracks])
                      if len(tracks) > 1 else None)


def run(args: argparse.Namespace) -> int:
    ann_fusion.check_options(args)
    for out in (args.out, args.tum, args.posterior, args.ann_fusion_save):
        if out is not None:
            check_output_file(out)
    traj, summary, posterior = compute_with_posterior(args)
    if args.posterior and not posterior:
        raise InputError(f"--posterior needs a method that gives one ({', '.join(m for m in METHODS if 'nlos' in m)})")
    write_trajectory(traj, args.out)
    if args.tum:
        write_tum(traj, args.tum)
    if args.posterior:
        with atomic_file(args.posterior, "w", newline="") as fh:
            fh.write(POSTERIOR_HEADER)
            fh.writelines(posterior)
        summary["posterior"] = str(args.posterior)
    summary["out"] = str(args.out)
    if args.json:
        print_json(summary)
    else:
        for tag, s in summary["tags"].items():
            who = f"tag '{tag}': " if tag else ""
            print(f"{who}{s['n_estimates']} estimates from {s['n_ranges']} ranges ({args.method}, "
                  f"{s['dim']}-D) -> {args.out}")
            if "self_calibration" in s:
                sc = s["self_calibration"]
                print("  range offsets, m: " + ", ".join(
                    f"{a} {v:+.3f} +- {sc['offsets_sigma_m'][a]:.3f}" for a, v in sc["offsets_m"].items()))
        if "ann_fusion" in summary:
            af = summary["ann_fusion"]
            print("  x, y corrected by the ANN-fusion net " + (af["net"] if "net" in af else
                  f"trained on {len(af['trained_on'])} runs" + (f" (saved to {af['saved']})" if af["saved"] else "")))
    return 0
