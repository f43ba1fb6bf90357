"""Anchor refinement and per-anchor offsets without truth on the simulated hall (issue 15): ``oluc calib site
--refine-anchors`` on a 5-minute one-tag walk of ``hall-8``, scored against the simulator's layout and LoS bias.

    python bench/accuracy_selfcal_hall.py [--work DIR] [--seed S] [--minutes M] [--model M] [--los-oracle]
        [--nlos-bias-walk Q] [--exact-ranges los|all] [--bound] [--json]

1. ``oluc simulate hall-8 --seed S --minutes 5``; the cascade trained on the simulated lab as
   bench/accuracy_venue.py trains it (``train_on_lab``), unless ``--model`` gives one.
2. The site file's anchors each moved 0.3 m in a seeded random direction, ``[anchors_sigma_m]`` 0.5 for all.
3. ``oluc calib site RUN --site PERTURBED --out S2 --refine-anchors --model M --json`` (2-D: the site gives the tag's
   height; the cascade's confident LoS ranges inform the offsets).
4. Scored: the anchors' RMS distance to the true layout after the best rigid alignment (3-D, Kabsch), and the
   horizontal RMS after the best alignment in the plane; each offset against the simulator's LoS bias of that
   anchor: the mean of ``range_m - true_range_m`` over its LoS-labelled ranges of this walk (the radio has no
   per-anchor delay: the LoS bias is the common antenna-delay offset, -0.011 m, plus the level, first-path-ratio,
   ground-merge and multipath terms, so it differs between anchors through the distances and levels each saw).
   Target: anchors <= 0.05 m RMS, every offset within 0.03 m.

``--los-oracle`` (a diagnostic, not the method): the same solve on raw ranges, only those the simulator labels LoS
(truth picks the rows), to separate what the classifier costs from what the walk cannot tell; ``--exact-ranges
los|all``: the true ranges of those rows (or of every exchange), what the walk's geometry alone holds.

``--bound``: the graph's marginals at the truth (:func:`fusion.selfcal_bound.information_bound`: the true layout,
track and LoS biases as the linearisation point, the bench's priors), the linearised Cramer-Rao bound of the layout
after the best rigid alignment, of each anchor's height and of each offset. It takes every range's error as
independent and the ranges as unbiased at their sigma, so no solve of the same walk does better.

Measured (seed 0, 5 minutes, 14,580 ranges, 61 % NLoS; ``--model`` the lab-trained cascade; two shared cores, load
6-9), anchors RMS after the rigid alignment, m (horizontal after the planar one), prior 0.266 (0.257):

| ranges the graph gets                    | refined        | bound at the truth | heights sigma (bound) |
|------------------------------------------|----------------|--------------------|-----------------------|
| cascade (every range, the method)        | 0.212 (0.152)  | 0.097 (0.027)      | 0.06-0.18             |
| ``--los-oracle`` (LoS-labelled, raw)     | 0.234 (0.090)  | 0.171 (0.079)      | up to 0.30            |
| ``--exact-ranges los`` (true, LoS rows)  | 0.148 (0.086)  | 0.169 (0.077)      | up to 0.30            |
| ``--exact-ranges all`` (true, every row) | 0.037 (0.012)  | 0.050 (0.025)      | up to 0.08            |

Why the target (0.05 m in 3-D, every offset within 0.03 m) is out of reach for one walk: the walk keeps the tag at
one height (1.15 +- 0.03 m), so an anchor's height moves a range only by dz / r of its change (0.4 at a corner
anchor's closest aisle point, under 0.15 beyond 10 m) and trades against the anchor's offset; even with every
range the cascade corrects taken as unbiased the bound is 0.097 m, and the 3-D target is met only with every
exchange's true range (bound 0.050 m). The offsets' bound sigmas are 0.009-0.025 m, so eight offsets all within
0.03 m is not what this walk holds either. What it does hold is the horizontal layout: the cascade's solve reaches
0.152 m (bound 0.027 m), the gap being the bias left in the NLoS ranges it corrects (56 % of the hall's ranges
lie beyond the lab cascade's training range, 12.7 m); the LoS ranges alone hold it to 0.08-0.09 m, at their bound.
Other findings: the first solve, every height free, draws the corner anchors' heights 1.4-1.7 m toward the tag's
plane (from the truth as start as well: the same minimum, graph error 5456.7 against 5457.2), which is why they are
named and held; holding every height at its prior gives 0.155 (0.136), the true heights 0.130 (0.130): the
horizontal error is not the heights'. The LoS ranges' error grows 3.7 mm per metre of range (APS011 level bias,
ground merge), a 0.4 % scale no rigid alignment removes (5.5 cm at 15 m from the centre).
``--nlos-bias-walk 0.05`` (a free per-link bias on the NLoS ranges) gave 0.404 (0.294): the few confident LoS
ranges (46-280 per anchor) then leave the common offset and the scale loose.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from app.cli import run_captured  # noqa: E402
from calib.io.site import read_site, write_site  # noqa: E402
from calib.io.uwbcsv import read_uwb_csv  # noqa: E402
from fusion.selfcal_observability import best_rigid_alignment  # noqa: E402

PERTURB_M = 0.3
PRIOR_SIGMA_M = 0.5
TARGET_ANCHOR_RMS_M = 0.05
TARGET_OFFSET_M = 0.03


def perturbed_site(site_path: Path, out: Path, *, seed: int) -> np.ndarray:
    """Write the site with every anchor moved PERTURB_M in a seeded random direction and [anchors_sigma_m]
    PRIOR_SIGMA_M; returns the true layout (A, 3) in the site's anchor order."""
    site = read_site(site_path)
    ids = site.anchor_ids()
    p_true = site.p_anchors_site(ids)
    u = np.random.default_rng(seed).standard_normal(p_true.shape)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    moved = {a: p + PERTURB_M * d for a, p, d in zip(ids, p_true, u)}
    write_site(dataclasses.replace(site, anchors=moved, anchors_sigma_m={a: PRIOR_SIGMA_M for a in ids}), out)
    return p_true


def los_bias_per_anchor(labels: Path) -> dict[str, float]:
    """The simulator's LoS bias of each anchor on this walk: mean range error over its LoS-labelled ranges, m."""
    lab = read_uwb_csv(labels)
    los = np.asarray(lab.nlos) == 0
    err = lab.range_m - lab.true_range_m
    return {str(a): float(np.mean(err[los & (lab.anchor == a)])) for a in np.unique(lab.anchor[los])}


def los_bias_slope_m_per_m(labels: Path) -> float:
    """Slope of the LoS range error against the true range (least squares), m per m: a bias that grows with the
    range scales the layout the ranges imply, which no rigid alignment takes out."""
    lab = read_uwb_csv(labels)
    los = np.asarray(lab.nlos) == 0
    return float(np.polyfit(lab.true_range_m[los], (lab.range_m - lab.true_range_m)[los], 1)[0])


def layout_errors(p_site: np.ndarray, p_true_site: np.ndarray) -> dict:
    """RMS distance after the best rigid alignment (3-D) and horizontal RMS after the best one in the plane, m."""
    e3 = best_rigid_alignment(p_site, p_true_site) - p_true_site
    e2 = best_rigid_alignment(p_site, p_true_site, planar=True) - p_true_site
    return {"rms_3d_m": float(np.sqrt(np.mean(np.sum(e3 ** 2, axis=1)))),
            "rms_horizontal_m": float(np.sqrt(np.mean(np.sum(e2[:, :2] ** 2, axis=1)))),
            "height_error_m": [round(float(v), 4) for v in e2[:, 2]]}


def _oracle_walk(run: Path, out: Path, *, rows: str, exact: bool) -> Path:
    """The run's raw ranges as a UWB CSV for the diagnostics: rows "los" (those labelled LoS) or "all"; exact: the
    true ranges in their place (what the walk's geometry alone holds)."""
    lab = read_uwb_csv(run / "labels.uwb.csv")
    keep = (np.asarray(lab.nlos) == 0) if rows == "los" else np.ones(len(lab.range_m), dtype=bool)
    r = lab.true_range_m if exact else lab.range_m
    lines = ["t,anchor,range_m"] + [f"{t:.6f},{a},{v:.4f}" for t, a, v in
                                    zip(lab.t_s[keep], lab.anchor[keep], r[keep])]
    out.write_text("\n".join(lines) + "\n")
    return out


def information_bound_at_truth(run: Path, walk: Path, model: Path | None, work: Path, *, exact: bool = False) -> dict:
    """What this walk could resolve at best (:func:`fusion.selfcal_bound.information_bound`): the graph ``calib
    site --refine-anchors`` builds from ``walk`` (with ``model``'s corrections), linearised at the true layout,
    track and LoS biases (exact: zero offsets, the ranges are the true ones), the prior sigmas as in the bench
    (0.5 m anchors, the default offsets')."""
    from app.commands.calib_site import _walks
    from calib.io.trajectory import read_trajectory
    from fusion.localize import DEFAULT_SIGMA_M, site_anchors
    from fusion.selfcal import Walk, prior_from_site
    from fusion.selfcal_bound import information_bound
    from fusion.types import TrackEstimate

    site_path = work / "true-layout.site.toml"
    site = read_site(run / "site.toml")
    write_site(dataclasses.replace(site, anchors_sigma_m={a: PRIOR_SIGMA_M for a in site.anchor_ids()}), site_path)
    site = read_site(site_path)
    anchors = site_anchors(site)
    ns = argparse.Namespace(model=model, default_sigma_m=DEFAULT_SIGMA_M, start_near=None, walks=[walk], dim="auto",
                            site=site_path)
    truth = read_trajectory(run / "truth.csv")
    walks = [Walk(w.meas, w.config, w.fix, TrackEstimate(truth.t_s, truth.p_site)) for w in _walks(ns, site, anchors)]
    bias = los_bias_per_anchor(run / "labels.uwb.csv")
    b = information_bound(walks, anchors, prior_from_site(site, anchors, refine_anchors=True),
                          np.array([0.0 if exact else bias[a] for a in anchors.ids]))
    return {"rms_3d_m": b.rms_3d_m, "rms_horizontal_m": b.rms_horizontal_m,
            "height_sigma_m": dict(zip(anchors.ids, np.round(b.height_sigma_m, 4).tolist())),
            "offset_sigma_m": dict(zip(anchors.ids, np.round(b.offset_sigma_m, 4).tolist())),
            "common_offset_sigma_m": b.common_offset_sigma_m}


def run_bench(work: Path, *, seed: int = 0, minutes: float = 5.0, model: Path | None = None,
              los_oracle: bool = False, nlos_bias_walk: float | None = None, exact: str | None = None,
              bound: bool = False) -> dict:
    run = work / "hall-8"
    run_captured(["simulate", "hall-8", "--out", run, "--seed", seed, "--minutes", minutes])
    site = work / "perturbed.site.toml"
    p_true = perturbed_site(run / "site.toml", site, seed=seed)
    ids = read_site(site).anchor_ids()
    walk: Path = run
    extra: list = []
    if los_oracle or exact is not None:
        walk = _oracle_walk(run, work / "oracle.uwb.csv", rows=exact or "los", exact=exact is not None)
    else:
        if model is None:
            sys.path.insert(0, str(Path(__file__).resolve().parent))
            import accuracy_venue

            model = accuracy_venue.train_on_lab(work / "lab", seed=seed, minutes=None)
        extra = ["--model", model]
        if nlos_bias_walk is not None:
            extra += ["--nlos-bias-walk", nlos_bias_walk]
    out = work / "calibrated.site.toml"
    t0 = time.perf_counter()
    cal = json.loads(run_captured(["calib", "site", walk, "--site", site, "--out", out, "--refine-anchors",
                                   "--json", *extra]).strip().splitlines()[-1])
    seconds = time.perf_counter() - t0
    p_est = read_site(out).p_anchors_site(ids)
    bias = los_bias_per_anchor(run / "labels.uwb.csv")
    off_err = {a: cal["offsets_m"][a] - bias[a] for a in ids}
    variant = "los-oracle" if los_oracle else "cascade" + ("" if nlos_bias_walk is None else
                                                          f" + NLoS bias walk {nlos_bias_walk} m/sqrt(s)")
    if exact is not None:
        variant = f"exact ranges ({exact})"
    res = {"variant": variant, "seconds": round(seconds, 1),
           "prior": layout_errors(read_site(site).p_anchors_site(ids), p_true),
           "refined": layout_errors(p_est, p_true),
           "offsets_m": cal["offsets_m"], "los_bias_m": bias, "offset_error_m": off_err,
           "max_offset_error_m": float(max(abs(v) for v in off_err.values())),
           "unresolved_offsets": cal["unresolved_offsets"], "unresolved_anchors": cal["unresolved_anchors"],
           "unresolved_anchor_heights": cal["unresolved_anchor_heights"],
           "los_bias_slope_m_per_m": los_bias_slope_m_per_m(run / "labels.uwb.csv")}
    if bound:
        res["bound"] = information_bound_at_truth(run, walk, None if walk != run else model, work,
                                                  exact=exact is not None)
    res["meets_target"] = bool(res["refined"]["rms_3d_m"] <= TARGET_ANCHOR_RMS_M
                               and res["max_offset_error_m"] <= TARGET_OFFSET_M)
    return res


def format_table(res: dict) -> str:
    p, r = res["prior"], res["refined"]
    lines = [f"hall-8, {res['variant']}: anchors RMS after rigid alignment, m: prior {p['rms_3d_m']:.3f} -> refined "
             f"{r['rms_3d_m']:.3f} (horizontal {p['rms_horizontal_m']:.3f} -> {r['rms_horizontal_m']:.3f}); target "
             f"{TARGET_ANCHOR_RMS_M}",
             f"offsets against the simulator's LoS bias: worst {res['max_offset_error_m']:.3f} m (target "
             f"{TARGET_OFFSET_M}); target {'met' if res['meets_target'] else 'MISSED'}",
             f"{'anchor':<8}{'offset':>8}{'LoS bias':>10}{'error':>8}"]
    for a, v in res["offsets_m"].items():
        lines.append(f"{a:<8}{v:8.3f}{res['los_bias_m'][a]:10.3f}{res['offset_error_m'][a]:8.3f}")
    lines.append("unresolved: offsets " + (",".join(res["unresolved_offsets"]) or "-") + "; anchors "
                 + (",".join(res["unresolved_anchors"]) or "-") + "; heights "
                 + (",".join(res["unresolved_anchor_heights"]) or "-"))
    if "bound" in res:
        b = res["bound"]
        lines.append(f"at best (marginals at the truth): anchors {b['rms_3d_m']:.3f} m RMS (horizontal "
                     f"{b['rms_horizontal_m']:.3f}), offsets sigma up to {max(b['offset_sigma_m'].values()):.3f} m, "
                     f"heights sigma up to {max(b['height_sigma_m'].values()):.3f} m")
    lines.append(f"the LoS ranges' error grows {1000 * res['los_bias_slope_m_per_m']:.1f} mm per metre of range")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, help="keep the run, the model and the site files here")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--model", type=Path, help="a cascade model (default: trained on the simulated lab)")
    ap.add_argument("--los-oracle", action="store_true", help="diagnostic: the LoS-labelled raw ranges only")
    ap.add_argument("--nlos-bias-walk", type=float, metavar="Q", help="calib site --nlos-bias-walk Q")
    ap.add_argument("--exact-ranges", choices=("los", "all"),
                    help="diagnostic: the true ranges of the LoS-labelled (or of all) exchanges, raw")
    ap.add_argument("--bound", action="store_true",
                    help="also the graph's marginals at the truth: the layout and offsets this walk holds at best")
    ap.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = ap.parse_args(argv)
    with contextlib.ExitStack() as stack:
        work = args.work or Path(stack.enter_context(tempfile.TemporaryDirectory()))
        work.mkdir(parents=True, exist_ok=True)
        res = run_bench(work, seed=args.seed, minutes=args.minutes, model=args.model, los_oracle=args.los_oracle,
                        nlos_bias_walk=args.nlos_bias_walk, exact=args.exact_ranges, bound=args.bound)
    print(json.dumps(res, indent=2) if args.json else format_table(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
