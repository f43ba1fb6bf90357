"""Self-calibration without truth (issue 15): per-anchor range offsets from a walk's own ranges, scored against truth.

    python bench/accuracy_selfcal.py [--data DIR] [--work DIR] [--sequences 1 2 3 4 5] [--hanyang] [--diagnose-start]
        [--range-scale] [--json]

RCV (per sequence N; the truth is used only to score):
1. ``oluc import rcv`` and ``oluc calib labels`` as bench/accuracy_rcv.py does (``prepare``): the labels give the
   score, and the per-anchor offset fitted with truth on the same sequence (``fit_constant_offset``, faults
   trimmed), the reference the target is set against.
2. ``oluc calib site R --site R/site.toml --out W/selfcal/sequenceN.site.toml --start-near 0 0 0 --dim 3 --json``:
   the offsets from the sequence's own ``uwb.csv`` (every flight takes off at the mocap origin; ``--start-near``
   only chooses between mirror fixes); ``--range-scale`` adds it to that command.
3. Range RMSE over the labelled ranges without gross faults (|raw bias| <= 1 m): raw, truth-fitted offset, self-
   calibrated offset. Target (sequences 1, 3, 4): self-calibrated <= 1.25 x truth-fitted and <= 0.6 x raw.
   Sequences 2 and 5 have collinear anchors: reported, no target.

Hanyang (``--hanyang``, the six dynamic walks): the cascade trained on the static sets as bench/accuracy_hanyang.py
trains it, then ``oluc localize R --site R/site.toml --method gtsam --model M [--self-calibrate]`` and ``oluc score
T --truth R/truth.csv --site R/site.toml``: 2-D RMSE with and without self-calibration. Target: with <= without on
every walk.

Measured (``--work /tmp/hall/rcv --sequences 1 3 4 --diagnose-start``, two shared cores, load 6-9): RCV range RMSE,
m, raw / truth-fitted offset / self-calibrated (ratio to truth-fitted): sequence 1 0.319 / 0.147 / 0.150 (1.02,
met); 3 0.258 / 0.118 / 0.584 (4.96, MISSED, see below); 4 0.291 / 0.081 / 0.090 (1.12, met); collinear 2 0.224 /
0.064 / 0.082 and 5 0.233 / 0.057 / 0.065 (no target; the observability check names the rotation about the
anchors' line).

Why sequence 3 misses (``--diagnose-start``; the truth is used only by these diagnostics):
- Not for lack of information: the graph linearised at the truth (``offsets_bound``) holds the four offsets to
  0.010-0.020 m (sequences 1 and 4: 0.019-0.022 m).
- Not the start alone: from the RLS start the solve ends at graph error 3875.6 (mean tag z -0.90 m, RMSE 0.584 m),
  from the truth at 3918.3 (z 1.38 m, offsets 0.10-0.16 m, RMSE 0.154 m, 1.31 x; truth z 0.95 m): the ranges
  prefer the minimum far from the truth, and the one next to it misses too.
- The ranges do not follow the offset model: their error grows with the true range, 0.063 m per metre over all
  anchors (0.055-0.075 on each; sequence 1: -0.006 overall, slopes of both signs), a 6 % scale no constant offset
  follows. The tag flies at 0.95-1.01 m among anchors at 0.59-1.10 m, where moving it off the anchors' plane
  lengthens every range nearly in proportion, so the graph buys the scale with the tag's height and pays with the
  offsets. With the ranges divided by 1.063 (``scale_removed``) the same ``calib site`` gives 0.117 against a
  truth-fitted 0.102 m (1.14 x, the target's 1.25 met). A per-anchor offset cannot represent this sequence's
  ranges, and a walk whose tag stays in the anchors' plane cannot tell a scale from its height; what would is a
  flight that leaves that plane, or anchors spread in height.
- The scale estimated (``--range-scale``, one site-wide scale in the graph) does not mend it in 3-D: it trades
  against the height as the offsets do. Sequence 1: scale 1.190 (sigma 0.009; the truth gives 0.994), 1.73 x, worse
  than without; sequence 3: 1.260 (sigma 0.040; truth 1.063), 2.12 x; sequence 4 (a hover): not resolved, 1.12 x.
  From the truth as start the same (1.25 / 1.26), and each quarter of sequences 1 and 3 alike (0.15-0.19), so
  neither the start nor a split test tells. With the tag's heights taken from the truth
  (``scale_with_heights_known``, a diagnostic) the scale is 0.084 on sequence 3 (truth 0.063) and the range RMSE
  0.103 m (0.87 x, met), -0.012 on sequence 1 (1.08 x), but 0.33 on the hovering sequence 4 (2.87 x: its ranges
  span 1.4-1.8 m, and fitted with the truth a scale there comes out 1.24 too). Hence ``--range-scale`` is opt-in,
  for walks of known height whose ranges span distances.
Hanyang 2-D RMSE, m, without / with (``run_hanyang``, the cascade trained on the static sets): with the offsets
solved from the LoS-called ranges alone (fusion/estimators/gtsam_batch.py) every walk resolves none and keeps its
track: los_A_case1 0.62984, los_A_case2 0.48808, los_B_case3 0.31434, nlos_A_case1 0.65862, nlos_A_case2 0.77393,
nlos_B_case3 0.36324, with = without (target met). Before, with the NLoS ranges in the offsets' graph: 0.62823,
0.48838, 0.31454, 0.65943, 0.77203, 0.36240: three walks lost 0.2-0.8 mm (the same three, within 0.05 mm, before an
offset within its sigma of 0 was held and before the track came from the plain smoother). Why: the offsets came out
+0.01 to +0.085 m with posterior sigmas of 4-8 mm, while the ranges
the cascade calls LoS (p >= 0.9) read, per anchor, 0.16 m short to 0.27 m long against the truth on average
(medians -0.09 to +0.02 m), and the cascade's ranges as a whole read 0.06-0.21 m short: the NLoS corrections pull
the track toward the anchors and the LoS ranges, few (50-220 per anchor), then look long. A cascade trained
elsewhere gave 2 of 6 walks worse by under 0.3 mm. The sigmas are what a gate cannot see past: the error is the
track's bias, not the offsets' noise (widened for the residuals' correlation, anchors 9 and 12 stood 3 to 8 sigmas
from 0 on every walk, past a BIC's sqrt(ln N) of 2.0-2.3). From the LoS ranges alone, started from the plain
smoother's track, the offsets' sigmas are 0.09-0.24 m and every estimate lies within 0.9 widened sigmas of 0.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Sequence

import numpy as np

REPO = Path(__file__).resolve().parents[1]
TARGETS = (1, 3, 4)
RATIO_TRUTH_OFFSET = 1.25
RATIO_RAW = 0.6


def _rcv_bench():
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import accuracy_rcv

    return accuracy_rcv


def _rmse(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(err * err)))


def rcv_sequence(n: int, run: Path, labels: Path, work: Path, *, range_scale: bool = False) -> dict:
    """Figures of one RCV sequence (see the module doc); range_scale: ``calib site --range-scale``."""
    from app.cli import CommandError
    from calib.importers.rcv import GROSS_OUTLIER_M
    from calib.io.uwbcsv import read_uwb_csv
    from fusion.baselines import fit_constant_offset
    from fusion.site_offsets import apply_range_offsets

    bench = _rcv_bench()
    lab = read_uwb_csv(labels)
    clean = np.abs(lab.bias_m) <= GROSS_OUTLIER_M
    truth_off = fit_constant_offset(lab.anchor, lab.range_m, lab.true_range_m)
    out = work / "selfcal" / f"sequence{n}.site.toml"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig: dict = {"raw_m": _rmse(lab.bias_m[clean]),
                 "truth_offset_m": _rmse((truth_off.apply(lab.anchor, lab.range_m) - lab.true_range_m)[clean]),
                 "truth_offsets_m": dict(truth_off.anchor_m)}
    t0 = time.perf_counter()
    try:
        cal = bench.oluc_json(["calib", "site", run, "--site", run / "site.toml", "--out", out,
                               "--start-near", *bench.START_NEAR, "--dim", "3", "--json",
                               *(["--range-scale"] if range_scale else [])])
    except CommandError as exc:  # collinear anchors may leave no solvable graph: that is the figure
        fig.update({"selfcal_m": None, "error": str(exc).strip().splitlines()[-1] if str(exc) else repr(exc)})
        return fig
    corrected = apply_range_offsets(lab.anchor, lab.range_m, cal["offsets_m"], cal["range_scale"])
    fig.update({"selfcal_m": _rmse((corrected - lab.true_range_m)[clean]), "seconds": time.perf_counter() - t0,
                "offsets_m": cal["offsets_m"], "offsets_sigma_m": cal["offsets_sigma_m"],
                "range_scale": cal["range_scale"], "range_scale_sigma": cal["range_scale_sigma"],
                "unresolved_range_scale": cal["unresolved_range_scale"],
                "unresolved_offsets": cal["unresolved_offsets"], "ambiguities": cal["ambiguities"]})
    fig["ratio_to_truth_offset"] = fig["selfcal_m"] / fig["truth_offset_m"]
    fig["ratio_to_raw"] = fig["selfcal_m"] / fig["raw_m"]
    if n in TARGETS:
        fig["meets_target"] = bool(fig["ratio_to_truth_offset"] <= RATIO_TRUTH_OFFSET
                                   and fig["ratio_to_raw"] <= RATIO_RAW)
    return fig


def start_diagnosis(run: Path, labels: Path) -> dict:
    """The same solve as ``calib site --dim 3`` from its own start (RLS) and from the truth (a diagnostic of which
    minimum the data prefer: truth only picks the start): final graph error, offsets, mean tag height, and the
    range RMSE each set of offsets gives."""
    import argparse

    from app.commands.calib_site import _walks
    from calib.importers.rcv import GROSS_OUTLIER_M
    from calib.io.site import read_site
    from calib.io.trajectory import read_trajectory
    from calib.io.uwbcsv import read_uwb_csv
    from fusion.localize import DEFAULT_SIGMA_M, site_anchors
    from fusion.selfcal import Walk, prior_from_site, self_calibrate
    from fusion.site_offsets import apply_range_offsets
    from fusion.types import TrackEstimate

    site = read_site(run / "site.toml")
    anchors = site_anchors(site)
    ns = argparse.Namespace(model=None, default_sigma_m=DEFAULT_SIGMA_M, start_near=[0.0, 0.0, 0.0], walks=[run], dim="3",
                            site=run / "site.toml")
    walk = _walks(ns, site, anchors)[0]
    truth = read_trajectory(run / "truth.csv")
    lab = read_uwb_csv(labels)
    clean = np.abs(lab.bias_m) <= GROSS_OUTLIER_M
    out = {}
    for name, start in (("rls_start", None), ("truth_start", TrackEstimate(truth.t_s, truth.p_site))):
        res = self_calibrate([Walk(walk.meas, walk.config, walk.fix, start)], anchors, prior_from_site(site, anchors))
        offsets = dict(zip(res.anchor_ids, res.total_offset_m.tolist()))
        err = apply_range_offsets(lab.anchor, lab.range_m, offsets) - lab.true_range_m
        out[name] = {"graph_error": res.graph_error, "offsets_m": offsets,
                     "mean_z_m": float(np.mean(res.tracks[0].p_site[:, 2])), "range_rmse_m": _rmse(err[clean])}
    out["truth_mean_z_m"] = float(np.mean(truth.p_site[:, 2]))
    return out


def scale_with_heights_known(run: Path, labels: Path) -> dict:
    """The ``calib site --range-scale`` solve with the tag's heights taken from the truth (a diagnostic of what
    confounds the scale: in 3-D it trades against the height): the scale error k, the range RMSE and its ratio to
    the truth-fitted offset's."""
    import argparse
    import dataclasses

    from app.commands.calib_site import _walks
    from calib.importers.rcv import GROSS_OUTLIER_M
    from calib.io.site import read_site
    from calib.io.trajectory import read_trajectory
    from calib.io.uwbcsv import read_uwb_csv
    from fusion.baselines import fit_constant_offset
    from fusion.localize import DEFAULT_SIGMA_M, site_anchors
    from fusion.selfcal import SelfCalConfig, Walk, prior_from_site, self_calibrate
    from fusion.site_offsets import apply_range_offsets
    from fusion.types import HeightProfile

    site = read_site(run / "site.toml")
    anchors = site_anchors(site)
    ns = argparse.Namespace(model=None, default_sigma_m=DEFAULT_SIGMA_M, start_near=[0.0, 0.0, 0.0], walks=[run],
                            dim="3", site=run / "site.toml")
    walk = _walks(ns, site, anchors)[0]
    truth = read_trajectory(run / "truth.csv")
    cfg = dataclasses.replace(walk.config, height_profile=HeightProfile(truth.t_s, truth.p_site[:, 2]))
    res = self_calibrate([Walk(walk.meas, cfg, walk.fix)], anchors, prior_from_site(site, anchors),
                         config=SelfCalConfig(range_scale=True))
    lab = read_uwb_csv(labels)
    clean = np.abs(lab.bias_m) <= GROSS_OUTLIER_M
    err = apply_range_offsets(lab.anchor, lab.range_m, dict(zip(res.anchor_ids, res.total_offset_m.tolist())),
                              dict(zip(res.anchor_ids, res.total_scale.tolist()))) - lab.true_range_m
    truth_off = fit_constant_offset(lab.anchor, lab.range_m, lab.true_range_m)
    ref = _rmse((truth_off.apply(lab.anchor, lab.range_m) - lab.true_range_m)[clean])
    return {"scale_error": res.scale_error, "scale_sigma": res.scale_sigma, "unresolved": res.unresolved_scale,
            "range_rmse_m": _rmse(err[clean]), "ratio_to_truth_offset": _rmse(err[clean]) / ref}


def range_scale(labels: Path) -> dict:
    """The labelled ranges' error against the true range (truth, a diagnostic): one least-squares line over all
    anchors (faults out) and its slope per anchor, m per m; a constant per-anchor offset cannot follow a slope."""
    from calib.importers.rcv import GROSS_OUTLIER_M
    from calib.io.uwbcsv import read_uwb_csv

    lab = read_uwb_csv(labels)
    err = lab.range_m - lab.true_range_m
    ok = np.abs(err) <= GROSS_OUTLIER_M
    slope, intercept = np.polyfit(lab.true_range_m[ok], err[ok], 1)
    per = {str(a): float(np.polyfit(lab.true_range_m[ok & (lab.anchor == a)], err[ok & (lab.anchor == a)], 1)[0])
           for a in np.unique(lab.anchor)}
    return {"slope_m_per_m": float(slope), "intercept_m": float(intercept), "slope_per_anchor_m_per_m": per}


def without_scale(n: int, run: Path, labels: Path, work: Path, slope: float) -> dict:
    """``rcv_sequence`` on the sequence's ranges divided by (1 + slope), uwb.csv and labels alike (the slope from
    the truth: a diagnostic of whether the walk holds the offsets once the ranges follow the offset model)."""
    import dataclasses
    import shutil

    from calib.io.uwbcsv import read_uwb_csv, write_uwb_csv

    scaled = work / "scale_removed" / f"sequence{n}"
    shutil.rmtree(scaled, ignore_errors=True)
    shutil.copytree(run, scaled)
    for src, dst in ((run / "uwb.csv", scaled / "uwb.csv"), (labels, scaled.parent / f"sequence{n}.labels.uwb.csv")):
        table = read_uwb_csv(src)
        cols = {**table.columns, "range_m": table.range_m / (1.0 + slope)}
        write_uwb_csv(dataclasses.replace(table, columns=cols), dst)
    fig = rcv_sequence(n, scaled, scaled.parent / f"sequence{n}.labels.uwb.csv", work / "scale_removed")
    return {k: fig.get(k) for k in ("raw_m", "truth_offset_m", "selfcal_m", "ratio_to_truth_offset", "offsets_m")}


def offsets_bound(run: Path, labels: Path) -> dict | None:
    """The offsets' posterior sigmas of the ``calib site --dim 3`` graph linearised at the truth (the true track,
    the truth-fitted offsets): what the walk holds if the ranges follow the offset model
    (:func:`fusion.selfcal_bound.information_bound`)."""
    import argparse

    from app.commands.calib_site import _walks
    from calib.io.site import read_site
    from calib.io.trajectory import read_trajectory
    from calib.io.uwbcsv import read_uwb_csv
    from fusion.baselines import fit_constant_offset
    from fusion.localize import DEFAULT_SIGMA_M, site_anchors
    from fusion.selfcal import Walk, prior_from_site
    from fusion.selfcal_bound import information_bound
    from fusion.types import TrackEstimate

    site = read_site(run / "site.toml")
    anchors = site_anchors(site)
    ns = argparse.Namespace(model=None, default_sigma_m=DEFAULT_SIGMA_M, start_near=[0.0, 0.0, 0.0], walks=[run],
                            dim="3", site=run / "site.toml")
    truth = read_trajectory(run / "truth.csv")
    walks = [Walk(w.meas, w.config, w.fix, TrackEstimate(truth.t_s, truth.p_site)) for w in _walks(ns, site, anchors)]
    lab = read_uwb_csv(labels)
    off = fit_constant_offset(lab.anchor, lab.range_m, lab.true_range_m).anchor_m
    try:
        b = information_bound(walks, anchors, prior_from_site(site, anchors), np.array([off[a] for a in anchors.ids]))
    except RuntimeError:  # collinear anchors: a rotation no range sees leaves the graph indeterminant
        return None
    return dict(zip(anchors.ids, b.offset_sigma_m.tolist()))


def run_rcv(data: Path, work: Path, sequences: Sequence[int], *, diagnose: bool = False,
            scale: bool = False) -> dict:
    runs, labels, _ = _rcv_bench().prepare(data, work)
    out = {}
    for n in sequences:
        geo = _rcv_bench().anchor_geometry(_site_anchors(runs[n]))
        out[f"sequence{n}"] = {"geometry": geo.kind, **rcv_sequence(n, runs[n], labels[n], work, range_scale=scale)}
        if diagnose and geo.kind != "collinear":
            out[f"sequence{n}"]["scale_with_heights_known"] = scale_with_heights_known(runs[n], labels[n])
        if diagnose:
            scale_fit = range_scale(labels[n])
            out[f"sequence{n}"].update({
                "start_diagnosis": start_diagnosis(runs[n], labels[n]), "range_scale_fit": scale_fit,
                "offsets_bound_sigma_m": offsets_bound(runs[n], labels[n]),
                "scale_removed": without_scale(n, runs[n], labels[n], work, scale_fit["slope_m_per_m"])})
    return out


def _site_anchors(run: Path) -> np.ndarray:
    from calib.io.site import read_site

    site = read_site(run / "site.toml")
    return site.p_anchors_site(site.anchor_ids())


def run_hanyang(data: Path, work: Path) -> dict:
    from app.cli import run_captured

    imp = work / "hanyang" / "import"
    model = work / "hanyang" / "hanyang.json"
    if not model.exists():
        run_captured(["import", "hanyang", str(data / "hanyang-outdoor"), "--out", str(imp)])
        static = [imp / "static_los.uwb.csv", imp / "static_nlos.uwb.csv"]
        run_captured(["train", *map(str, static), "--out", str(model), "--split", "grouped"])
    runs = {}
    for run in sorted(p for p in (imp / "dynamic").iterdir() if p.is_dir()):
        site, truth = run / "site.toml", run / "truth.csv"
        fig = {}
        for name, extra in (("without", []), ("with", ["--self-calibrate"])):
            traj = work / "hanyang" / "tracks" / run.name / f"oluc+gtsam_{name}.csv"
            traj.parent.mkdir(parents=True, exist_ok=True)
            t0 = time.perf_counter()
            info = json.loads(run_captured(["localize", str(run), "--site", str(site), "--method", "gtsam",
                                            "--model", str(model), "--out", str(traj), "--json", *extra]))
            score = json.loads(run_captured(["score", str(traj), "--truth", str(truth), "--site", str(site),
                                             "--json"]))
            fig[f"{name}_rmse_2d_m"] = score["rmse_2d_m"]
            fig[f"{name}_seconds"] = round(time.perf_counter() - t0, 1)
            if name == "with":
                tag = next(iter(info["tags"].values()))["self_calibration"]
                fig["offsets_m"] = tag["offsets_m"]
                fig["offsets_sigma_m"] = tag["offsets_sigma_m"]
                fig["unresolved_offsets"] = tag["unresolved_offsets"]
        fig["with_le_without"] = bool(fig["with_rmse_2d_m"] <= fig["without_rmse_2d_m"])
        runs[run.name] = fig
    return runs


def format_table(res: dict) -> str:
    lines = ["RCV range RMSE, m (labelled ranges, |raw bias| <= 1 m); self-calibrated from the sequence's own "
             "uwb.csv, no truth",
             f"{'sequence':<11}{'anchors':<11}{'raw':>7}{'truth-off':>10}{'selfcal':>9}{'/truth':>8}{'/raw':>7}"
             "  target  unresolved"]
    for s, f in res.get("rcv", {}).items():
        sc = f.get("selfcal_m")
        cells = (f"{sc:9.3f}{f['ratio_to_truth_offset']:8.2f}{f['ratio_to_raw']:7.2f}" if sc is not None
                 else f"{'failed':>9}{'':>15}")
        target = {True: "met", False: "MISSED"}.get(f.get("meets_target"), "none")
        lines.append(f"{s:<11}{f['geometry']:<11}{f['raw_m']:7.3f}{f['truth_offset_m']:10.3f}{cells}  {target:<7} "
                     f"{','.join(f.get('unresolved_offsets', [])) or '-'}")
        lines += [f"{'':<11}{note}" for note in f.get("ambiguities", [])]
    diag = {k: f["start_diagnosis"] for k, f in res.get("rcv", {}).items() if "start_diagnosis" in f}
    if diag:
        lines += ["", "Start diagnosis (3-D, raw): graph error / mean tag z, m / range RMSE, m, from the RLS start and "
                  "from the truth"]
        for k, d in diag.items():
            r, t = d["rls_start"], d["truth_start"]
            lines.append(f"{k:<11} rls {r['graph_error']:9.1f} {r['mean_z_m']:6.2f} {r['range_rmse_m']:6.3f}   truth "
                         f"{t['graph_error']:9.1f} {t['mean_z_m']:6.2f} {t['range_rmse_m']:6.3f}   (truth z "
                         f"{d['truth_mean_z_m']:.2f})")
    if "hanyang" in res:
        lines += ["", "Hanyang 2-D RMSE, m: OLUC+GTSAM without / with --self-calibrate",
                  f"{'walk':<28}{'without':>9}{'with':>9}  with<=without"]
        for name, f in res["hanyang"].items():
            lines.append(f"{name:<28}{f['without_rmse_2d_m']:9.3f}{f['with_rmse_2d_m']:9.3f}  {f['with_le_without']}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("OLUC_DATA", REPO.parent / "shared" / "data")))
    ap.add_argument("--work", type=Path, help="keep the imported runs and site files here")
    ap.add_argument("--sequences", type=int, nargs="+", default=[1, 2, 3, 4, 5], choices=[1, 2, 3, 4, 5])
    ap.add_argument("--hanyang", action="store_true", help="also the six Hanyang walks (trains the cascade)")
    ap.add_argument("--diagnose-start", action="store_true",
                    help="also solve each RCV sequence from the truth (which minimum the ranges prefer)")
    ap.add_argument("--range-scale", action="store_true", help="calib site --range-scale (3-D, as the rest)")
    ap.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = ap.parse_args(argv)
    with contextlib.ExitStack() as stack:
        work = args.work or Path(stack.enter_context(tempfile.TemporaryDirectory()))
        res: dict = {"rcv": run_rcv(args.data, work, args.sequences, diagnose=args.diagnose_start,
                                    scale=args.range_scale)}
        if args.hanyang:
            res["hanyang"] = run_hanyang(args.data, work)
    print(json.dumps(res, indent=2) if args.json else format_table(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
