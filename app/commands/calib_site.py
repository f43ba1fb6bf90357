"""``oluc calib site WALK... --site S --out S2 [--model MODEL] [--refine-anchors] [--nlos-bias-walk Q] [--json]``

Per-anchor constant range offsets (and, with ``--refine-anchors``, anchor positions within ``[anchors_sigma_m]``)
from ordinary walks, no truth: every walk's track and the shared offsets solved in one graph
(:func:`fusion.selfcal.self_calibrate`). The site written holds ``[range_offsets_m]`` (the input site's plus what
the walks add), ``[range_offsets_sigma_m]`` and, refined, ``[anchors]``; an offset, an anchor or an anchor's height
the walks do not resolve keeps its prior value and is named. ``--range-scale`` also estimates one range scale for the
site (``[range_scale]`` ``default``, measured / true, with ``[range_scale_sigma]``; held at the site's, and named,
where the walks do not resolve it). ``--nlos-bias-walk`` gives the ranges the cascade calls NLoS a slowly varying
bias per link (:mod:`fusion.selfcal_nlos`).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging

import numpy as np

from app.argtools import add_field_option, add_json_option, examples
from app.commands._common import print_json
from calib.errors import InputError
from calib.io.atomic import check_output_file
from calib.io.site import SITE_WIDE_KEY, Site, read_site, write_site
from calib.io.uwbcsv import read_measurements
from fusion.estimator import choose_height
from fusion.localize import RangeSource, measurements_for_tags, site_anchors
from fusion.multilateration import initial_fix
from fusion.selfcal import SelfCalConfig, SelfCalResult, Walk, prior_from_site, self_calibrate
from fusion.selfcal_nlos import LinkBiasWalk
from fusion.site_offsets import site_range_offsets, site_range_scales
from fusion.smoother import SmootherConfig
from fusion.types import Anchors

log = logging.getLogger(__name__)


def register_site(csub: argparse._SubParsersAction) -> None:
    p = csub.add_parser("site", help="per-anchor range offsets (and anchor positions) from walks, no truth",
                       epilog=examples("oluc calib site walk1/ walk2/ --site site.toml --out site2.toml --model oluc.json"))
    p.add_argument("walks", nargs="+", metavar="WALK", help="UWB CSV, recording or run directory (one or more)")
    p.add_argument("--site", required=True, metavar="S", help="site.toml: anchors and their priors")
    p.add_argument("--out", required=True, metavar="S2", help="site.toml to write")
    p.add_argument("--model", metavar="MODEL",
                   help="cascade model: offsets of its corrected ranges, LoS-probable ranges inform them (default: "
                        "the raw ranges, every one informing)")
    p.add_argument("--refine-anchors", action="store_true",
                   help="also estimate anchor positions, prior sigma from [anchors_sigma_m] (default 0.02 m)")
    p.add_argument("--dim", choices=("auto", "2", "3"), default="auto",
                   help="2: tags at their site height; auto: 2 where the site gives a height")
    p.add_argument("--start-near", nargs=3, type=float, metavar=("X", "Y", "Z"),
                   help="a rough start position (m, site frame), only to choose between mirror fixes")
    add_field_option(p, "--sigma-m", RangeSource, "default_sigma_m", metavar="M", help="sigma of a raw range, m")
    add_field_option(p, "--offset-spread-m", SelfCalConfig, "offset_spread_m", metavar="M",
                     help="sigma of each anchor's offset about their common offset, m")
    p.add_argument("--range-scale", action="store_true",
                   help="also estimate one range scale for the site (measured / true; best with the tag's height "
                        "known, --dim 2: in 3-D it trades against the height; not with --refine-anchors)")
    p.add_argument("--nlos-bias-walk", type=float, metavar="Q",
                   help="with --model: a slowly varying bias per link on the ranges it calls NLoS, a random walk of "
                        "Q m/sqrt(s) (e.g. 0.05); default: those ranges enter as corrected")
    p.add_argument("--nlos-knot-s", type=float, default=LinkBiasWalk.knot_s,
                   help="spacing of that bias's states, s")
    add_json_option(p)
    p.set_defaults(func=run)


def _walks(args: argparse.Namespace, site: Site, anchors: Anchors) -> list[Walk]:
    """One walk per file and tag, the site's offsets already subtracted (the graph estimates what remains)."""
    from models.artifact import load_model

    model = load_model(args.model) if args.model else None
    source = RangeSource(default_sigma_m=args.default_sigma_m, range_offsets_m=site_range_offsets(site),
                         range_scales=site_range_scales(site))
    near = None if args.start_near is None else np.array(args.start_near)
    walks = []
    for path in args.walks:
        table = read_measurements(path)
        correction = model.predict_table(table).correction() if model is not None else None
        for inp in measurements_for_tags(table, anchors, source=source, correction=correction):
            if len(inp.meas) == 0:
                raise InputError(f"no usable ranges of tag '{inp.tag}'", path=path)
            height = choose_height(args.dim, site_height_m=site.tag_height_m(inp.tag), tag=inp.tag,
                                   site_path=args.site)
            cfg = SmootherConfig(height_m=height.constant_m, covariance=False)
            fix = initial_fix(inp.meas, anchors, height_m=height.constant_m, near_site=near)
            walks.append(Walk(inp.meas, cfg, fix))
    return walks


def calibrated_site(site: Site, result: SelfCalResult) -> Site:
    """The input site with the estimated offsets, their sigmas, (refined) anchors and, where estimated, the range
    scale (site-wide where every anchor has the same, else per anchor); an unestimated scale: the site's."""
    ids = result.anchor_ids
    anchors = {a: np.array(p, dtype=np.float64) for a, p in zip(ids, result.p_anchors_site)}
    scale, scale_sigma = site.range_scale, site.range_scale_sigma
    if result.scale_error != 0.0:
        total = result.total_scale
        scale = ({SITE_WIDE_KEY: float(total[0])} if np.all(total == total[0])
                 else {a: float(v) for a, v in zip(ids, total)})
        scale_sigma = {SITE_WIDE_KEY: result.total_scale_sigma}
    return dataclasses.replace(
        site, anchors={**site.anchors, **anchors},
        range_offsets_m={a: float(v) for a, v in zip(ids, result.total_offset_m)},
        range_offsets_sigma_m={a: float(v) for a, v in zip(ids, result.total_offset_sigma_m)},
        range_scale=scale, range_scale_sigma=scale_sigma,
    )


def run(args: argparse.Namespace) -> int:
    if args.range_scale and args.refine_anchors:
        # Scaling every range is scaling the layout and the tracks with it: only the anchors' priors tell them
        # apart (hall-8, priors 0.5 m: scale 0.967 against the LoS ranges' 1.004, the layout 0.61 m off, not 0.21).
        raise InputError("--range-scale and --refine-anchors together: a range scale is the layout's size to the "
                         "ranges; calibrate the scale with the anchors held, then refine them")
    check_output_file(args.out)
    site = read_site(args.site)
    anchors = site_anchors(site)
    prior = prior_from_site(site, anchors, refine_anchors=args.refine_anchors)
    nlos = None if args.nlos_bias_walk is None else LinkBiasWalk(args.nlos_bias_walk, knot_s=args.nlos_knot_s)
    walks = _walks(args, site, anchors)
    if args.range_scale and any(w.config.height_m is None for w in walks):
        log.warning("--range-scale with the tag's height free (3-D): the scale trades against the height and may "
                    "come out far off while it looks resolved (bench/accuracy_selfcal.py); prefer --dim 2 with the "
                    "height known")
    result = self_calibrate(walks, anchors, prior,
                            config=SelfCalConfig(offset_spread_m=args.offset_spread_m, nlos_walk=nlos,
                                                 range_scale=args.range_scale))
    write_site(calibrated_site(site, result), args.out)
    summary = {**result.summary(), "out": str(args.out)}
    if result.unresolved_offsets or result.unresolved_anchors or result.unresolved_anchor_heights:
        log.warning("the walks do not resolve: offsets of %s, positions of %s, heights of %s: kept at their priors",
                    ", ".join(result.unresolved_offsets) or "none", ", ".join(result.unresolved_anchors) or "none",
                    ", ".join(result.unresolved_anchor_heights) or "none")
    if args.range_scale and result.unresolved_scale:
        log.warning("the walks do not resolve the range scale: kept at the site's")
    for note in result.ambiguities:
        log.warning("%s", note)
    if args.json:
        print_json(summary)
    else:
        for a in result.anchor_ids:
            print(f"anchor {a}: offset {summary['offsets_m'][a]:+.3f} +- {summary['offsets_sigma_m'][a]:.3f} m, "
                  f"moved {summary['anchors_moved_m'][a]:.3f} m ({summary['n_ranges_informing'][a]} ranges)"
                  + (f", range scale {summary['range_scale'][a]:.4f}" if args.range_scale else ""))
        print(f"-> {args.out}")
    return 0
