"""Self-calibration without truth (issue 15): per-anchor range offsets from a walk's own ranges, scored against truth.

    python bench/accuracy_selfcal.py [--data DIR] [--work DIR] [--sequences 1 2 3 4 5] [--hanyang] [--diagnose-start]
        [--json]

RCV (per sequence N; the truth is used only to score):
1. ``oluc import rcv`` and ``oluc calib labels`` as bench/accuracy_rcv.py does (``prepare``): the labels give the
   score, and the per-anchor offset fitted with truth on the same sequence (``fit_constant_offset``, faults
   trimmed), the reference the target is set against.
2. ``oluc calib site R --site R/site.toml --out W/selfcal/sequenceN.site.toml --start-near 0 0 0 --dim 3 --json``:
   the offsets from the sequence's own ``uwb.csv`` (every flight takes off at the mocap origin; ``--start-near``
   only chooses between mirror fixes).
3. Range RMSE over the labelled ranges without gross faults (|raw bias| <= 1 m): raw, truth-fitted offset, self-
   calibrated offset. Target (sequences 1, 3, 4): self-calibrated <= 1.25 x truth-fitted and <= 0.6 x raw.
   Sequences 2 and 5 have collinear anchors: reported, no target.

Hanyang (``--hanyang``, the six dynamic walks): the cascade trained on the static sets as bench/accuracy_hanyang.py
trains it, then ``oluc localize R --site R/site.toml --method gtsam --model M [--self-calibrate]`` and ``oluc score
T --truth R/truth.csv --site R/site.toml``: 2-D RMSE with and without self-calibration. Target: with <= without on
every walk.

Measured (``--work /tmp/selfcal/rcv --hanyang``, two shared cores): RCV range RMSE, m, raw / truth-fitted offset /
self-calibrated (ratio to truth-fitted): sequence 1 0.319 / 0.147 / 0.150 (1.02, met); 3 0.258 / 0.118 / 0.584
(4.96, MISSED: in 3-D the solve settles at tag z = -0.9 m with offsets near -0.4 m, truth z = +1.0 m and +0.23 m:
the anchors leave height and the common offset trading off, and the marginals, at sigma 0.08 m, do not show it);
4 0.291 / 0.081 / 0.090 (1.12, met); collinear 2 0.224 / 0.064 / 0.082 and 5 0.233 / 0.057 / 0.065 (no target;
the observability check names the rotation about the anchors' line).

Why sequence 3 misses (``--diagnose-start``: the same solve started from the truth, which only picks the start):
from the RLS start the graph error ends at 3875.6 (mean tag z -0.90 m, range RMSE 0.584 m), from the truth at
3918.3 (z 1.38 m, 0.154 m; truth z 0.95 m): the ranges prefer the wrong minimum. The four anchors lie within
0.59-1.10 m of height over a 4 x 4 m square and the tag flies 0.1-0.4 m above them, so a range changes with the
tag's height by a few per cent of what it changes with the common offset; height and offset trade off, the
mirror below the anchors fits these ranges better, and even the minimum next to the truth gives 1.31 x the
truth-fitted offset. It is information, not the start: the minimum nearest the truth is neither the ranges'
best fit nor good enough (sequence 4's truth start also ends lower, 1124.3 against 1149.9, at an RMSE of
0.088 against 0.090).
Hanyang 2-D RMSE, m, without / with (``--sequences 1 --hanyang``, the cascade as trained
on this branch): los_A_case1 0.6255 / 0.6254, los_A_case2 0.4757 / 0.4757 (+0.04 mm), los_B_case3 0.3027 /
0.3021, nlos_A_case1 0.6528 / 0.6527, nlos_A_case2 0.7798 / 0.7797, nlos_B_case3 0.3590 / 0.3593 (+0.27 mm):
few ranges reach p(LoS) >= 0.9, so the offsets hardly move (several unresolved, named); the two walks that lose,
lose less than a millimetre, below what any rule without truth could tell from noise. With the LoS gate at
0.5 they moved 2-5 cm and four walks got worse (nlos_A_case1 0.646 -> 0.758).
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


def rcv_sequence(n: int, run: Path, labels: Path, work: Path) -> dict:
    """Figures of one RCV sequence (see the module doc)."""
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
                               "--start-near", *bench.START_NEAR, "--dim", "3", "--json"])
    except CommandError as exc:  # collinear anchors may leave no solvable graph: that is the figure
        fig.update({"selfcal_m": None, "error": str(exc).strip().splitlines()[-1] if str(exc) else repr(exc)})
        return fig
    corrected = apply_range_offsets(lab.anchor, lab.range_m, cal["offsets_m"])
    fig.update({"selfcal_m": _rmse((corrected - lab.true_range_m)[clean]), "seconds": time.perf_counter() - t0,
                "offsets_m": cal["offsets_m"], "offsets_sigma_m": cal["offsets_sigma_m"],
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


def run_rcv(data: Path, work: Path, sequences: Sequence[int], *, diagnose: bool = False) -> dict:
    runs, labels, _ = _rcv_bench().prepare(data, work)
    out = {}
    for n in sequences:
        geo = _rcv_bench().anchor_geometry(_site_anchors(runs[n]))
        out[f"sequence{n}"] = {"geometry": geo.kind, **rcv_sequence(n, runs[n], labels[n], work)}
        if diagnose:
            out[f"sequence{n}"]["start_diagnosis"] = start_diagnosis(runs[n], labels[n])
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
    ap.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = ap.parse_args(argv)
    with contextlib.ExitStack() as stack:
        work = args.work or Path(stack.enter_context(tempfile.TemporaryDirectory()))
        res: dict = {"rcv": run_rcv(args.data, work, args.sequences, diagnose=args.diagnose_start)}
        if args.hanyang:
            res["hanyang"] = run_hanyang(args.data, work)
    print(json.dumps(res, indent=2) if args.json else format_table(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
