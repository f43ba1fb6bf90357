"""Simulated venue walks (issue 6): the cascade trained on the lab, run on the venue, against raw ranges and against
the best any per-range corrector could do on the same radio profile.

    python bench/accuracy_venue.py [--work DIR] [--minutes M] [--walks venue-line-1 ...] [--seed S] [--lab-seed L]
        [--split KIND] [--reuse] [--gap] [--json]

What runs (CLI steps in-process, as ``oluc demo`` runs them, so the figures are the demo's):

1. ``oluc simulate lab-los`` / ``lab-nlos`` (seeds L, L+1; L = S by default), ``oluc calib labels`` from each
   Motive export (clock aligned automatically; lab-los labelled LoS, lab-nlos from its obstacle geometry),
   ``oluc train --seed L`` (the split its default, as the demo's): the cascade sees the lab only.
2. Each venue walk simulated with the demo's seed (S + 100 + its place in ``app.demo.VENUES``), its labelled rows
   corrected by the cascade (p-weighted mixture, the default), and localized by RLS and by the GTSAM smoother
   (2-D at the tag's height from the site file), raw and corrected; scored against the simulator's truth in the
   site's evaluation window (mean 2-D error, RMSE).
3. The ceiling (:func:`calib.sim.ceiling.per_range_ceiling`): the same walk's ranges as a perfect per-range corrector
   would give them (every term fixed by the link's state removed exactly, the expected late-detection excess
   included; the noise, the multipath field and the late excess's spread about its expectation kept), with its
   sigma, localized the same way; "median ceiling" outputs the conditional median instead of the mean (the
   late excess is skewed, and RLS, a least-squares filter, does a little better on the median). The geometric
   delay of a slab or of the detour round a person counts as fixed by the link's state, so the ceiling is generous.
   No corrector that sees one range at a time does better on this profile.
4. With ``--gap``, where OLUC's gap to the ceiling is (:func:`gap_inputs`): the same walk localized by the plain
   estimators on hybrids of OLUC's and the ceiling's ranges (the ceiling's on the LoS rows and OLUC's on the NLoS
   rows, and the other way round; OLUC's LoS rows alone; the cascade's own class outputs routed by the true
   class; OLUC's ranges with the ceiling's sigma, and the other way round), each as a share of the ceiling's
   cut; and LBCANN's miss on the LoS rows (its range less the ceiling's) within and beyond the distances the lab
   covered (99 % of its ranges, :func:`los_miss_by_reach`). The simulator's truth only measures here: nothing is
   fitted on it.

"cut" is 1 - mean error / mean error of raw+RLS, the paper's bias reduction rate (Fig. 11: 63-67 %).

Measured (5-minute walks, seed 0, about 4 min on two cores): the table in the README.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from app.cli import run_captured  # noqa: E402
from app.demo import LAB_SCENARIOS, VENUES  # noqa: E402
from calib.io.site import Site, read_site  # noqa: E402
from calib.io.trajectory import Trajectory, read_trajectory  # noqa: E402
from calib.records.correction import Correction  # noqa: E402
from calib.records.measurement import UwbTable  # noqa: E402
from calib.sim.ceiling import CeilingRanges, per_range_ceiling  # noqa: E402
from fusion.estimator import EstimatorOptions  # noqa: E402
from fusion.estimators import localize  # noqa: E402
from fusion.localize import DEFAULT_SIGMA_M, measurements_for_tags, site_anchors  # noqa: E402
from fusion.metrics import score  # noqa: E402
from fusion.types import Anchors, Height  # noqa: E402
from models.artifact import load_model  # noqa: E402
from models.cascade import CascadeModel, CascadeOutput  # noqa: E402

ESTIMATORS = ("rls", "gtsam")
# The class-aware estimators (fusion.nlos) run on the cascade's ranges, beside the plain ones.
NLOS_ESTIMATORS = ("rls-nlos", "gtsam-nlos")
# --gap's hybrids (gap_inputs), in the order the table shows them.
GAP_INPUTS = ("los_perfect", "nlos_perfect", "nlos_dropped", "true_class", "ceiling_sigma", "ceiling_ranges")


def _simulate(scenario: str, run: Path, seed: int, dur: tuple[str, ...], *, reuse: bool) -> None:
    if not (reuse and (run / "uwb.log").exists()):
        run_captured(["simulate", scenario, "--out", run, "--seed", seed, *dur])


def train_on_lab(work: Path, *, seed: int, minutes: float | None, lab_seed: int | None = None,
                 reuse: bool = False, split: str | None = None) -> Path:
    """Steps 1: simulate, label from mocap and train, as the demo does. Returns the model's path. lab_seed: the
    lab sessions' seed (default ``seed``); reuse: keep sessions and model a previous run left in ``work``."""
    dur = () if minutes is None else ("--minutes", str(minutes))
    lab_seed = seed if lab_seed is None else lab_seed
    model = work / "oluc.json"
    if reuse and model.exists():
        return model
    labels = []
    for k, (sc, nlos) in enumerate(LAB_SCENARIOS.items()):
        run = work / "sim" / sc
        _simulate(sc, run, lab_seed + k, dur, reuse=reuse)
        f = run / "labels.mocap.uwb.csv"
        run_captured(["calib", "labels", "--mocap", run / "mocap.csv", "--uwb", run / "uwb.log",
                      "--site", run / "site.toml", "--out", f, "--nlos", nlos])
        labels.append(f)
    # The demo's own call: the split chosen from the data unless the caller names one.
    split_opt = () if split is None else ("--split", split)
    run_captured(["train", *labels, "--out", model, *split_opt, "--seed", lab_seed])
    return model


@dataclass(frozen=True)
class _Venue:
    """What every method of one walk is localized in and scored against, read once."""

    site: Site
    anchors: Anchors
    truth: Trajectory
    height_m: float | None

    @classmethod
    def read(cls, run: Path, table: UwbTable) -> "_Venue":
        site = read_site(run / "site.toml")
        return cls(site, site_anchors(site), read_trajectory(run / "truth.csv"),
                   site.tag_height_m(table.tag[0] if len(table) else ""))


def _figures(table: UwbTable, correction: Correction, venue: _Venue,
             estimators: Sequence[str] = ESTIMATORS) -> dict[str, dict[str, float]]:
    meas = measurements_for_tags(table, venue.anchors, correction=correction)[0].meas
    out = {}
    for est_name in estimators:
        est = localize(meas, venue.anchors, method=est_name,
                       options=EstimatorOptions(height=Height(venue.height_m)))
        sc = score(Trajectory(est.t_s, est.p_tag_site), venue.truth, window_s=venue.site.eval_window_s)
        out[est_name] = {"mean_2d_m": float(sc.mean_2d_m), "rmse_2d_m": float(sc.rmse_2d_m)}
    return out


def _range_rmse(err: np.ndarray, rows: np.ndarray) -> float:
    # Gross outliers (|raw error| > 1 m, one range in 2,000) are left out: a handful of them would set the figure.
    return float(np.sqrt(np.mean(err[rows] ** 2))) if rows.any() else float("nan")


def _plain(range_m: np.ndarray, sigma_m: np.ndarray | float) -> Correction:
    r = np.asarray(range_m, dtype=np.float64)
    return Correction(np.full(len(r), np.nan), r, np.broadcast_to(np.asarray(sigma_m, dtype=np.float64), r.shape))


def gap_inputs(cor: CascadeOutput, ceiling: CeilingRanges) -> dict[str, Correction]:
    """The hybrids that locate OLUC's gap to the ceiling, per row of ``ceiling.labels`` (the truth's class only
    chooses which rows take which input):

    - los_perfect: the ceiling's range and sigma on the LoS rows, OLUC's combined output on the NLoS rows;
    - nlos_perfect: the other way round;
    - nlos_dropped: OLUC's combined output on the LoS rows, the NLoS rows left out (a perfect NLoS detector that
      discards what it finds);
    - true_class: the cascade's own class outputs (LBCANN's range and sigma on LoS rows, NBCANN's on NLoS rows),
      routed by the true class instead of LaNANN: what a perfect classifier would give with these regressors;
    - ceiling_sigma: OLUC's combined ranges with the ceiling's sigma (how much the weights cost);
    - ceiling_ranges: the ceiling's ranges with OLUC's combined sigma (how much the ranges cost).
    """
    nlos = ceiling.labels.nlos == 1
    r, s = cor.range_m, cor.sigma_m
    cr, cs = ceiling.range_mean_m, ceiling.sigma_m
    return {
        "los_perfect": _plain(np.where(nlos, r, cr), np.where(nlos, s, cs)),
        "nlos_perfect": _plain(np.where(nlos, cr, r), np.where(nlos, cs, s)),
        "nlos_dropped": _plain(np.where(nlos, np.nan, r), s),
        "true_class": _plain(np.where(nlos, cor.range_nlos_m, cor.range_los_m),
                             np.where(nlos, cor.sigma_nlos_m, cor.sigma_los_m)),
        "ceiling_sigma": _plain(r, cs),
        "ceiling_ranges": _plain(cr, s),
    }


def los_miss_by_reach(cor: CascadeOutput, ceiling: CeilingRanges, lab_max_range_m: float) -> dict[str, dict]:
    """LBCANN's miss on the LoS rows, its range less the ceiling's (what it should have removed and did not), on
    the rows whose true range lies within the lab's longest range and on those beyond it: n, mean and RMSE, m."""
    lab = ceiling.labels
    miss = cor.range_los_m - ceiling.range_mean_m
    ok = (lab.nlos == 0) & np.isfinite(miss) & (np.abs(lab.range_m - lab.true_range_m) <= 1.0)
    out = {}
    for name, rows in (("inside", ok & (lab.true_range_m <= lab_max_range_m)),
                       ("beyond", ok & (lab.true_range_m > lab_max_range_m))):
        m = miss[rows]
        out[name] = {"n": int(rows.sum()), "mean_m": float(m.mean()) if len(m) else float("nan"),
                     "rmse_m": float(np.sqrt(np.mean(m * m))) if len(m) else float("nan")}
    return out


def gap_figures(res: dict, table: UwbTable, cor: CascadeOutput, ceiling: CeilingRanges, venue: _Venue,
                lab_max_range_m: float) -> dict:
    """Step 4 for one walk (``res``: its figures so far, raw's and the ceiling's among them)."""
    shares: dict[str, dict[str, float]] = {}
    for name, corr in gap_inputs(cor, ceiling).items():
        fig = _figures(table, corr, venue)
        shares[name] = {}
        for est in ESTIMATORS:
            raw, ceil = res["raw"][est]["mean_2d_m"], res["ceiling"][est]["mean_2d_m"]
            shares[name][est] = (raw - fig[est]["mean_2d_m"]) / (raw - ceil) if raw > ceil else float("nan")
    return {"of_ceiling": shares, "los_miss": los_miss_by_reach(cor, ceiling, lab_max_range_m),
            "lab_max_range_m": lab_max_range_m}


def lab_max_range_m(model: CascadeModel) -> float:
    """How far the model's training ranges reach: their 99th percentile (the maximum is a gross outlier's, up to
    8 m long); inf where the model records no domain."""
    fr = None if model.domain is None else model.domain.features.get("range_m")
    return float("inf") if fr is None else float(fr.p99)


def score_walk(walk: str, model: CascadeModel, work: Path, *, seed: int, minutes: float | None,
               reuse: bool = False, gap: bool = False) -> dict:
    """Steps 2-3 for one walk."""
    run = work / "sim" / walk
    walk_seed = seed + 100 + VENUES.index(walk)
    dur = () if minutes is None else ("--minutes", str(minutes))
    _simulate(walk, run, walk_seed, dur, reuse=reuse)
    ceiling = per_range_ceiling(walk, seed=walk_seed, minutes=minutes)
    lab = ceiling.labels
    venue = _Venue.read(run, lab)
    cor = model.predict_table(lab, warn=False)
    res = {
        "raw": _figures(lab, _plain(lab.range_m, DEFAULT_SIGMA_M), venue),
        "oluc": _figures(lab, cor.correction(), venue, ESTIMATORS + NLOS_ESTIMATORS),
        "ceiling": _figures(lab, _plain(ceiling.range_mean_m, ceiling.sigma_m), venue),
        "ceiling_median": _figures(lab, _plain(ceiling.range_median_m, ceiling.sigma_m), venue),
    }
    truth_m, nlos = lab.true_range_m, lab.nlos == 1
    clean = np.abs(lab.range_m - truth_m) <= 1.0
    res["range_rmse_m"] = {
        name: {"los": _range_rmse(r - truth_m, clean & ~nlos), "nlos": _range_rmse(r - truth_m, clean & nlos)}
        for name, r in (("raw", lab.range_m), ("oluc", cor.range_m), ("ceiling", ceiling.range_mean_m))
    }
    res["nlos_fraction"] = float(nlos.mean())
    res["accuracy"] = float(np.mean((cor.p_los < 0.5) == nlos))
    base = res["raw"]["rls"]["mean_2d_m"]
    res["cut"] = {f"{m}+{e}": 1.0 - res[m][e]["mean_2d_m"] / base
                  for m in ("oluc", "ceiling", "ceiling_median") for e in ESTIMATORS}
    res["of_ceiling"] = of_ceiling(res)
    if gap:
        res["gap"] = gap_figures(res, lab, cor, ceiling, venue, lab_max_range_m(model))
    return res


def of_ceiling(res: dict) -> dict[str, float]:
    """Each OLUC estimator's cut of the raw ranges' mean error through the same estimator family, as a share of
    the ceiling's cut (issue 14's acceptance: GTSAM >= 0.85, RLS >= 0.80)."""
    out = {}
    for est in ESTIMATORS + NLOS_ESTIMATORS:
        fam = est.removesuffix("-nlos")
        raw = res["raw"][fam]["mean_2d_m"]
        ceil_cut = 1.0 - res["ceiling"][fam]["mean_2d_m"] / raw
        out[est] = (1.0 - res["oluc"][est]["mean_2d_m"] / raw) / ceil_cut if ceil_cut > 0 else float("nan")
    return out


def run_bench(work: Path, *, walks: Sequence[str], seed: int = 0, minutes: float | None = None,
              lab_seed: int | None = None, reuse: bool = False, split: str | None = None, gap: bool = False) -> dict:
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(sys.stderr):
        model = load_model(train_on_lab(work, seed=seed, minutes=minutes, lab_seed=lab_seed, reuse=reuse,
                                        split=split))
        walks_out = {w: score_walk(w, model, work, seed=seed, minutes=minutes, reuse=reuse, gap=gap) for w in walks}
    return {"seed": seed, "lab_seed": seed if lab_seed is None else lab_seed, "minutes": minutes, "walks": walks_out,
            "seconds": time.perf_counter() - t0}


def format_table(res: dict) -> str:
    head = ("| walk | NLoS share | LaNANN acc. | raw+RLS | OLUC+RLS (cut) | ceiling+RLS (cut) | raw+GTSAM | "
            "OLUC+GTSAM (cut) | ceiling+GTSAM (cut) | median ceiling+RLS (cut) | "
            "range RMSE LoS / NLoS raw, OLUC, ceiling |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for w, r in res["walks"].items():
        m = lambda k, e: r[k][e]["mean_2d_m"]  # noqa: E731
        c = lambda k: f"{100 * r['cut'][k]:.0f} %"  # noqa: E731
        rr = r["range_rmse_m"]
        lines.append(
            f"| {w} | {r['nlos_fraction']:.2f} | {r['accuracy']:.3f} | {m('raw', 'rls'):.3f} | "
            f"{m('oluc', 'rls'):.3f} ({c('oluc+rls')}) | {m('ceiling', 'rls'):.3f} ({c('ceiling+rls')}) | "
            f"{m('raw', 'gtsam'):.3f} | {m('oluc', 'gtsam'):.3f} ({c('oluc+gtsam')}) | "
            f"{m('ceiling', 'gtsam'):.3f} ({c('ceiling+gtsam')}) | "
            f"{m('ceiling_median', 'rls'):.3f} ({c('ceiling_median+rls')}) | "
            + ", ".join(f"{rr[k]['los']:.3f} / {rr[k]['nlos']:.3f}" for k in ("raw", "oluc", "ceiling")) + " |")
    cuts = {k: [r["cut"][k] for r in res["walks"].values()] for k in next(iter(res["walks"].values()))["cut"]}
    lines.append("")
    lines.append("mean 2-D error, m (cut: against raw+RLS); " + "; ".join(
        f"{k} cut {100 * min(v):.0f}-{100 * max(v):.0f} %" for k, v in cuts.items()))
    lines.append("")
    lines.append("OLUC's cut of raw's mean error through the same estimator, as a share of the ceiling's "
                 "(target: GTSAM >= 0.85, RLS >= 0.80)")
    ests = ESTIMATORS + NLOS_ESTIMATORS
    lines.append("| walk | " + " | ".join(ests) + " |")
    lines.append("|" + "---|" * (len(ests) + 1))
    for w, r in res["walks"].items():
        lines.append(f"| {w} | " + " | ".join(f"{r['of_ceiling'][e]:.2f}" for e in ests) + " |")
    if all("gap" in r for r in res["walks"].values()):
        lines += ["", *format_gap(res)]
    lines.append(f"lab seed {res['lab_seed']}, venue seed {res['seed']}; {res['seconds']:.0f} s")
    return "\n".join(lines)


def format_gap(res: dict) -> list[str]:
    """--gap's table: each hybrid's share of the ceiling's cut, RLS / GTSAM, and LBCANN's miss on LoS rows."""
    reach = next(iter(res["walks"].values()))["gap"]["lab_max_range_m"]
    lines = [f"Where the gap is: the plain estimators on hybrids (see gap_inputs), share of the ceiling's cut, "
             f"RLS / GTSAM; LBCANN's miss on LoS rows (mean / RMSE, m) within and beyond the lab's {reach:.1f} m",
             "| walk | OLUC | " + " | ".join(GAP_INPUTS) + " | LoS miss inside | LoS miss beyond |",
             "|" + "---|" * (len(GAP_INPUTS) + 4)]
    for w, r in res["walks"].items():
        g = r["gap"]
        cells = [f"{r['of_ceiling']['rls']:.2f} / {r['of_ceiling']['gtsam']:.2f}"]
        cells += [f"{g['of_ceiling'][k]['rls']:.2f} / {g['of_ceiling'][k]['gtsam']:.2f}" for k in GAP_INPUTS]
        cells += [f"{g['los_miss'][k]['mean_m']:+.3f} / {g['los_miss'][k]['rmse_m']:.3f} (n {g['los_miss'][k]['n']})"
                  for k in ("inside", "beyond")]
        lines.append(f"| {w} | " + " | ".join(cells) + " |")
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, help="where the runs go (default: a temporary directory)")
    ap.add_argument("--minutes", type=float, help="every session's length (default: each scenario's own, 5 min)")
    ap.add_argument("--walks", nargs="+", default=list(VENUES), choices=VENUES, metavar="WALK")
    ap.add_argument("--seed", type=int, default=0, help="the venue walks' seed (and the lab's unless --lab-seed)")
    ap.add_argument("--lab-seed", type=int, help="the lab sessions' and training's seed (default: --seed)")
    ap.add_argument("--reuse", action="store_true",
                    help="keep the sessions and the model a previous run left in --work (same seeds)")
    ap.add_argument("--split", help="oluc train's --split (default: train's own, as the demo)")
    ap.add_argument("--gap", action="store_true",
                    help="also localize the hybrids that show where OLUC's gap to the ceiling is (step 4)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("models").setLevel(logging.ERROR)  # the domain check warns once per walk; the table says it
    with tempfile.TemporaryDirectory(prefix="oluc-venue-") as tmp:
        work = args.work or Path(tmp)
        res = run_bench(work, walks=args.walks, seed=args.seed, minutes=args.minutes, lab_seed=args.lab_seed,
                        reuse=args.reuse, split=args.split, gap=args.gap)
    print(json.dumps(res, indent=1) if args.json else format_table(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
