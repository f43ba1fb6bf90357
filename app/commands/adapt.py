"""``oluc adapt --model MODEL (--labels FEW.uwb.csv | WALK... --site S) --out MODEL2 [--seed N] [--json]``

Fits a trained cascade to a new site (:mod:`models.adapt`): from a few labelled ranges (``--labels``), or from
walks without truth, whose labels the self-calibrated smoother gives (:mod:`fusion.pseudolabels`).

Guarding the self-supervised path against confirming its own errors:

- the labels' true ranges come from the track of all anchors and walks solved jointly with the per-anchor offsets,
  kept only where the track's marginal covariance is small; a class is the cascade's own call only where the
  residual against geometry does not contradict it (a large excess makes a range NLoS whatever the cascade said;
  a LoS call with an excess is left unlabelled);
- no range output moves (class offsets, LaNANN's decision, output layers): the labels' true ranges share the
  track's errors across walks, which a fit learns as signal (:data:`SELF_SUPERVISED_FAMILIES`);
- cross-validation holds out whole walks: a change is accepted only if it improves the labels of walks it was not
  fitted on, with "no change" a candidate and the one-standard-error rule favouring it;
- the sigma heads are calibrated to the residuals of every range where the track is certain (not only the class-
  labelled ones), averaged over one-second blocks of a link (:mod:`models.adapt_sigma`): a range the track follows
  closely shows a small residual whatever its error, but an excess path that persists over a block does not
  average out, and that is what the smoother needs its sigma to say;
- ``--check``: the walks are then smoothed again with the adapted model and its labels recomputed; the adapted model
  is kept only if its corrected ranges agree better with those new labels than the unadapted model's do with its
  own. Off by default: it costs a second joint solve and judges the ranges only, not the sigmas.

Reproducible: float64 inference for the labels, the walks in the order given, fixed fold seeds; the joint solve
stops at :data:`LABEL_SOLVE_TOL`.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from app.argtools import add_field_option, add_json_option, examples
from app.commands._common import print_json
from calib.errors import InputError
from calib.io.atomic import check_output_file
from calib.io.site import read_site
from calib.io.uwbcsv import read_measurements
from calib.records.measurement import UwbTable, concat
from fusion.localize import RangeSource, measurements_for_tags, site_anchors
from fusion.multilateration import initial_fix
from fusion.pseudolabels import PseudoLabelConfig, label_walks
from fusion.selfcal import Walk, prior_from_site
from fusion.site_offsets import site_range_offsets, site_range_scales
from fusion.smoother import SmootherConfig
from models.adapt import AdaptConfig, AdaptResult, Family, Labels, adapt_cascade, calibrate_sigma
from models.adapt_sigma import time_blocks
from models.artifact import load_model, save_model
from models.cascade import CascadeModel
from models.features import usable_rows

log = logging.getLogger(__name__)

# The joint solve stops once a Gauss-Newton step gains less than this share of the error: on the nine simulated
# venue walks 7 iterations instead of 22 at 1e-5, the offsets within 0.3 mm of the tighter solve's.
LABEL_SOLVE_TOL = 1e-3

# From pseudo-labels no range output moves, only the sigmas (:func:`calibrate_sigma`). The labels' true ranges share
# the track's errors across walks, which walk-held-out cross-validation cannot see: fitted to them, whole output
# layers passed it on the simulated venue walks and lost against truth on 7 of 9; the output biases alone moved
# LBCANN's LoS ranges 3 cm shorter where truth had them 2 cm short already (seed 0), and with the sigma calibration
# on top the localization gained on 6 of 9 walks of seed 1, against 7 of 9 with the sigmas alone.
SELF_SUPERVISED_FAMILIES: tuple[Family, ...] = ()


def _folds(text: str) -> int:
    """K of a cross-validation: an integer of at least 2 (one fold leaves nothing to fit on)."""
    try:
        k = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if k < 2:
        raise argparse.ArgumentTypeError(f"cross-validation needs at least 2 folds, got {k}")
    return k


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "adapt", help="fit a trained cascade to a new site (few labels, or walks without truth)",
        description="Few-shot (--labels): a few labelled ranges of the new site; the class offsets and output "
                    "layers move toward them only where cross-validation says it helps. Self-supervised (WALK... "
                    "--site S): walks without truth, labelled by the self-calibrated smoother; only the sigmas move, "
                    "and --check keeps the result only if a second smoothing agrees better.",
        epilog=examples("oluc adapt --model models/oluc.json --labels site2/tape.uwb.csv --out models/site2.json",
                        "oluc adapt --model models/oluc.json runs/walk1 runs/walk2 --site site2/site.toml "
                        "--out models/site2.json"))
    p.add_argument("walks", nargs="*", metavar="WALK", help="walks without truth (UWB CSV, recording, run dir)")
    p.add_argument("--model", required=True, help="the trained cascade")
    p.add_argument("--labels", metavar="FEW.uwb.csv", help="a few labelled ranges of the new site")
    p.add_argument("--site", help="site.toml of the walks (self-supervised mode)")
    p.add_argument("--out", required=True, metavar="MODEL2", help="adapted model file to write")
    add_field_option(p, "--seed", AdaptConfig, "seed", help="seed of the cross-validation folds")
    add_field_option(p, "--folds", AdaptConfig, "folds", type=_folds, help="K of the cross-validation")
    add_field_option(p, "--folds-by", AdaptConfig, "folds_by", help="few-shot: a fold holds out rows or whole links")
    p.add_argument("--check", action="store_true",
                   help="self-supervised: smooth the walks again with the adapted model and keep it only if its "
                        "ranges agree better with the new labels (a second joint solve)")
    add_json_option(p)
    p.set_defaults(func=run)


@dataclass(frozen=True, eq=False)
class _Pseudo:
    table: UwbTable          # labelled rows, group = the walk (and tag) they came from
    agreement_m: float       # RMS of corrected range - pseudo true range over the labelled rows
    tracked: UwbTable        # every row where the track is certain, true_range_m = the distance to it, any class


def pseudo_label_table(model: CascadeModel, paths: list[str], site_path: str, *,
                       config: PseudoLabelConfig = PseudoLabelConfig()) -> _Pseudo:
    """The walks' ranges labelled by the self-calibrated smoother run on ``model``'s corrections."""
    site = read_site(site_path)
    anchors = site_anchors(site)
    source = RangeSource(range_offsets_m=site_range_offsets(site), range_scales=site_range_scales(site))
    walks, raws = [], []
    parts: list[tuple[str, NDArray[np.int64], UwbTable, NDArray[np.float64]]] = []  # group, rows, table, corrected
    for path in paths:
        table = read_measurements(path)
        if len(table) == 0:
            raise InputError("no rows: the file holds a header only, no walk to label", path=path)
        # float64 inference: the labels, and so the adapted model, do not depend on the float32 kernel's rounding
        correction = model.predict(model.table_features(table), exact=True).correction()
        for inp in measurements_for_tags(table, anchors, source=source, correction=correction):
            if len(inp.meas) < 10 or inp.rows is None:
                log.warning("%s: tag '%s' has too few usable ranges to label", path, inp.tag)
                continue
            height = site.tag_height_m(inp.tag)
            fix = initial_fix(inp.meas, anchors, height_m=height)
            walks.append(Walk(inp.meas, SmootherConfig(height_m=height, covariance=True,
                                                       relative_error_tol=LABEL_SOLVE_TOL), fix))
            raws.append(table.range_m[inp.rows])
            parts.append((f"{path}:{inp.tag}", inp.rows, table, correction.range_m[inp.rows]))
    if not walks:
        raise InputError("no walk with usable ranges to label")
    labels, _ = label_walks(walks, anchors, prior_from_site(site, anchors), raw_range_m=raws, config=config)
    tables, tracked, err = [], [], []
    for (group, walk_rows, table, corrected), lab in zip(parts, labels):
        keep = lab.labelled
        rows = walk_rows[keep]
        tables.append(table.select(rows).with_columns(
            true_range_m=lab.true_range_m[keep], nlos=lab.nlos[keep], group=[group] * len(rows)))
        near = np.isfinite(lab.track_range_m)
        tracked.append(table.select(walk_rows[near]).with_columns(
            true_range_m=lab.track_range_m[near], group=[group] * int(near.sum())))
        err.append(corrected[keep] - lab.true_range_m[keep])
    e = np.concatenate(err)
    return _Pseudo(concat(tables), float(np.sqrt(np.mean(e * e))) if len(e) else float("nan"), concat(tracked))


def _few_shot(model: CascadeModel, args: argparse.Namespace) -> tuple[AdaptResult, dict]:
    table = read_measurements(args.labels)
    if len(table) == 0:
        raise InputError("no rows: the file holds a header only, nothing to adapt to", path=args.labels)
    cfg = AdaptConfig(folds=args.folds, folds_by=args.folds_by, seed=args.seed)
    res = adapt_cascade(model, Labels.of(model, table), config=cfg)
    return res, {"n_labels": res.n_labels, "n_pseudo_labels": 0}


def _self_supervised(model: CascadeModel, args: argparse.Namespace) -> tuple[AdaptResult, dict]:
    # sorted: the joint solve, and so the labels, do not depend on the order the walks were named in
    walks = sorted(args.walks)
    pseudo = pseudo_label_table(model, walks, args.site)
    if len(pseudo.table) == 0:
        raise InputError("the walks gave no pseudo-labels (the track is nowhere certain enough)")
    n_walks = len(np.unique(pseudo.table.link_ids()))
    folds = max(2, min(args.folds, n_walks))
    cfg = AdaptConfig(folds=folds, folds_by="links", seed=args.seed, families=SELF_SUPERVISED_FAMILIES)
    res = adapt_cascade(model, Labels.of(model, pseudo.table), config=cfg)
    tr = pseudo.tracked
    x = res.model.table_features(tr)
    ok = usable_rows(x)
    walk = tr.link_ids()[ok]
    calibrated, sig = calibrate_sigma(res.model, x[ok], tr.true_range_m[ok], walk,
                                      time_blocks(walk, tr.anchor[ok], tr.t_s[ok]), cfg)
    records = [dict(r) for r in calibrated.info.get("adaptations", [])]
    if records:  # the sigma choice is part of this adaptation's record
        records[-1]["networks"] = {**records[-1]["networks"], sig.network: sig.as_dict()}
    calibrated = replace(calibrated, info={**calibrated.info, "adaptations": records})
    res = AdaptResult(calibrated, (*res.choices, sig), res.n_labels)
    agreement_m = {"unadapted": pseudo.agreement_m}
    extra = {"n_labels": 0, "n_pseudo_labels": len(pseudo.table), "walks": n_walks, "pseudo_agreement_m": agreement_m}
    if res.changed and args.check:
        again = pseudo_label_table(res.model, walks, args.site)
        agreement_m["adapted"] = again.agreement_m
        if not again.agreement_m < pseudo.agreement_m:
            log.warning("the adapted model agrees no better with the re-smoothed walks (%.3f m against %.3f m): "
                        "the model is written unchanged", again.agreement_m, pseudo.agreement_m)
            res = AdaptResult(model, res.choices, res.n_labels)
            extra["rejected"] = True
    return res, extra


def run(args: argparse.Namespace) -> int:
    if (args.labels is None) == (not args.walks):
        raise InputError("give either --labels FEW.uwb.csv or walks (WALK... --site S), not both or neither")
    if args.walks and not args.site:
        raise InputError("adapting from walks needs --site S")
    check_output_file(args.out)
    model = load_model(args.model)
    res, summary = _few_shot(model, args) if args.labels is not None else _self_supervised(model, args)
    save_model(res.model, args.out)
    summary.update({"changed": res.model is not model and res.changed,
                    "networks": {c.network: c.as_dict() for c in res.choices}, "out": str(args.out)})
    if args.json:
        print_json(summary)
    else:
        for c in res.choices:
            print(f"{c.network}: {c.n_rows} rows, {c.chosen.label}")
        print(f"-> {args.out}")
    return 0
