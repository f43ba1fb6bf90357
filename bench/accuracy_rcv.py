"""RCV (Choe & Shim, Qualisys truth) accuracy: range RMSE and 2-D position RMSE per sequence, raw / constant offset /
OLUC, every figure out of sample by leave-one-sequence-out (BRIEF sec. 4: walks are split by time or session).

    python bench/accuracy_rcv.py [--data DIR] [--held-out 1 2 3 4 5] [--methods rls gtsam]
                                 [--variants table1 small [range_only]] [--seeds 0 1 2] [--work DIR] [--json]

What runs, per step (the CLI commands are called in-process; their meaning):

1. ``oluc import rcv DATA/rcv-inha --out W/import``: one run directory per sequence (uwb.csv, mocap/, truth.csv,
   site.toml).
2. ``oluc calib labels --mocap R/mocap --uwb R --site R/site.toml --out W/labels/sequenceN.uwb.csv --time-offset 0
   --session sequenceN``: true_range_m from the Qualisys tag pose. The data's ranges and poses are stamped by one
   recording host (the pose stored with each range equals gt.csv at that stamp), so the clock offset is 0; every
   range is labelled LoS (the data set is nominally LoS; no obstacle geometry is published).
3. For each held-out sequence S, trained on the other four only:
   - constant offset: mean bias per anchor on the four training label files, gross faults trimmed
     (``fusion.baselines.fit_constant_offset``, what ``oluc localize --offset-from`` fits);
   - OLUC: the cascade trained as ``oluc train --split blocked`` trains it (``models.train.train_cascade`` with
     ``split="blocked"``, ``test_frac=0``: the held-out sequence is the test) on the features RCV has (range_m,
     rss_dbm; ``range_only``: range_m), each variant a ``TrainConfig`` (Table I's LBCANN resized, at most
     ``MAX_EPOCHS`` epochs, patience ``PATIENCE``). Early stopping, shrinkage and the sigma head use the last 15 %
     in time of every training link (session/anchor). RCV's labelled rows are all LoS, so the model is one-class
     (``model.info["one_class"]``): no LaNANN is trained, every range is called LoS, NBCANN's slot holds LBCANN.
     Training rows with a gross fault (|bias| > 1 m) are left out: kept in, they make the fit worse and
     seed-dependent (measured, 3 seeds, small: sequence 2 0.091-0.120 m against 0.087-0.088, sequence 5
     0.125-0.181 against 0.064-0.095). Each variant is trained with every seed of ``--seeds`` (its range RMSE per
     seed shows how much of a difference to the offset is the seed's); the first seed's model is the one localized.
4. ``oluc localize R --site R/site.toml --method {rls,gtsam} --out T --start-near 0 0 0 [--offset-from TRAIN...]
   [--model M] --height-from R/truth.csv`` (2-D, tag height over time from the truth) and, where the anchors are
   not coplanar, ``--dim 3`` (height estimated, no truth enters); ``oluc score T --truth R/truth.csv --json``.
   ``--start-near 0 0 0``: every flight takes off at the mocap origin; it only chooses between mirror fixes.

Range RMSE is over the held-out sequence's labelled ranges without gross faults (|raw bias| <= 1 m, the importer's
threshold; the same rows for every method); over all rows it is in the JSON (a few 100 m ranges dominate it).

Measured (``--work /tmp/a/rcv``, defaults, 3 min on two cores): range RMSE, m, sequences 1-5, seed 0 [worst of
seeds 0-2]: raw 0.319/0.224/0.258/0.291/0.233; offset 0.157/0.094/0.121/0.101/0.069; OLUC small
0.158/0.087/0.119/0.097/0.067 [0.162/0.089/0.121/0.097/0.090]; OLUC table1 0.161/0.087/0.126/0.096/0.109.
The offset removes most of the raw error (the DW1000's ~0.25 m bias); OLUC small is within 0.01 m of it, ahead on
sequences 2 and 4 by more than its seed spread. Table I's larger LBCANN extrapolates badly on sequence 5, whose
ranges are 18 % outside the training range.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Sequence

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from calib.measurement import UwbTable
    from models.cascade import CascadeModel
    from models.training.config import TrainConfig

REPO = Path(__file__).resolve().parents[1]
SEQUENCES = (1, 2, 3, 4, 5)
METHODS = ("rls", "gtsam")
VALIDATION_SHARE = 0.15   # last share in time of each training link: early stopping, shrinkage, sigma head
# An RMS anchor extent (m) along a principal axis below this leaves that axis unobservable from the ranges.
FLAT_EXTENT_M = 0.05
START_NEAR = ("0", "0", "0")

Mode = Literal["2d_truth_height", "3d"]


@dataclass(frozen=True)
class Variant:
    """One OLUC setting: the model's inputs and its LoS regressor's network (LBCANN of Table I, resized)."""

    name: str
    features: tuple[str, ...]
    layers: int
    units: int
    note: str

    def config(self) -> TrainConfig:
        """The training settings: Table I's LBCANN with this size and the bench's short early stopping (RCV has
        no NLoS rows, so LaNANN and NBCANN are not trained and their settings do not matter)."""
        from models.training.config import LBCANN_DEFAULT, SIGMA_DEFAULT, TrainConfig

        stop = {"max_epochs": MAX_EPOCHS, "patience": PATIENCE}
        return TrainConfig(lbcann=replace(LBCANN_DEFAULT, layers=self.layers, units=self.units, **stop),
                           sigma=replace(SIGMA_DEFAULT, **stop), features=self.features)


VARIANTS = {
    "table1": Variant("table1", ("range_m", "rss_dbm"), 3, 11, "LBCANN of Table I (3 x 11 relu), range + RSS"),
    "small": Variant("small", ("range_m", "rss_dbm"), 1, 4, "small LBCANN (1 x 4 relu), range + RSS"),
    "range_only": Variant("range_only", ("range_m",), 3, 11, "LBCANN of Table I, range only"),
}
# Short runs on a shared two-core machine: RCV's best validation epoch is under 35 in every fold.
MAX_EPOCHS = 60
PATIENCE = 10


@dataclass(frozen=True)
class Geometry:
    """The anchors of one sequence: RMS extent (3,) m along their principal axes, largest first, and what it
    leaves observable."""

    extent_m: tuple[float, float, float]
    kind: Literal["volume", "coplanar", "collinear"]

    @property
    def modes(self) -> tuple[Mode, ...]:
        return ("2d_truth_height", "3d") if self.kind == "volume" else ("2d_truth_height",)

    def observability(self) -> str:
        if self.kind == "collinear":
            return ("anchors collinear: neither height nor 2-D is observable from ranges alone (a circle about the "
                    "anchor line); with the height known, 2-D up to a mirror about the line (--start-near picks "
                    "the side)")
        if self.kind == "coplanar":
            return ("anchors coplanar: height not observable (mirror about the anchor plane); 2-D with the height "
                    "known")
        return (f"anchors span a volume (thinnest axis {self.extent_m[2]:.3f} m RMS): 3-D observable, height "
                "weakly")


def anchor_geometry(p_anchors_site: NDArray[np.float64]) -> Geometry:
    """(A, 3) anchor positions, m, site frame -> their principal extents and observability class."""
    p = np.asarray(p_anchors_site, dtype=np.float64)
    sv = np.zeros(3)
    s = np.linalg.svd(p - p.mean(axis=0), compute_uv=False) / math.sqrt(len(p))
    sv[: len(s)] = s[:3]  # fewer than three anchors: the missing axes have no extent
    ext = (float(sv[0]), float(sv[1]), float(sv[2]))
    if ext[1] < FLAT_EXTENT_M:
        return Geometry(ext, "collinear")
    return Geometry(ext, "coplanar" if ext[2] < FLAT_EXTENT_M else "volume")


# --- the CLI, in-process -----------------------------------------------------------------------------------------


def oluc(argv: Sequence[str]) -> str:
    """``oluc ARGV`` in this process (app.cli.run_captured): its stdout; a failure raises app.cli.CommandError."""
    from app.cli import run_captured

    return run_captured(argv)


def oluc_json(argv: Sequence[str]) -> dict:
    return json.loads(oluc(argv).strip().splitlines()[-1])


# --- OLUC on one-class data ----------------------------------------------------------------------------------------


def train_oluc(
    train: UwbTable, variant: Variant, *, seed: int = 0, sources: Sequence[Path] = (),
) -> tuple[CascadeModel, dict]:
    """The cascade trained on labelled rows ``train`` (all LoS) the way ``oluc train --split blocked`` trains it
    (models.train.train_cascade: one-class data, so no LaNANN; early stopping, shrinkage and the sigma head on the
    validation part), no test part (the held-out sequence is the test); and a record of the fit."""
    from models.train import train_cascade

    t0 = time.perf_counter()
    res = train_cascade(train, config=variant.config(), split="blocked", seed=seed, val_frac=VALIDATION_SHARE,
                        test_frac=0.0, sources=[str(f) for f in sources])
    model = res.model
    net = model.info["networks"]["lbcann"]
    fit = {
        "variant": variant.name, "note": variant.note, "features": list(model.features),
        "one_class": model.info.get("one_class"),
        "rows_train": res.figures["train"]["n"], "rows_validation": res.figures["validation"]["n"],
        "epochs": net["epochs"], "best_epoch": net["best_epoch"], "shrinkage": net.get("shrinkage"),
        "validation_rmse_m": model.regressors["los"].sigma_m, "seconds": round(time.perf_counter() - t0, 2),
        "max_epochs": MAX_EPOCHS, "patience": PATIENCE, "seed": seed,
    }
    return model, fit


# --- one sequence --------------------------------------------------------------------------------------------------


def _rmse(err: NDArray[np.float64]) -> float | None:
    err = err[np.isfinite(err)]
    return float(math.sqrt(np.mean(err * err))) if len(err) else None


def _range_figures(err: NDArray[np.float64], clean: NDArray[np.bool_]) -> dict:
    return {"rmse_m": _rmse(err[clean]), "rmse_all_rows_m": _rmse(err), "mean_m": float(np.nanmean(err[clean]))}


def _localize(run: Path, out: Path, *, method: str, mode: Mode, extra: Sequence[str]) -> dict:
    argv = ["localize", run, "--site", run / "site.toml", "--method", method, "--out", out,
            "--start-near", *START_NEAR, "--json", *extra]
    argv += ["--height-from", run / "truth.csv"] if mode == "2d_truth_height" else ["--dim", "3"]
    info = oluc_json(argv)
    score = oluc_json(["score", out, "--truth", run / "truth.csv", "--json"])
    tag = next(iter(info["tags"].values()))
    score["n_ranges"] = tag["n_ranges"]
    score["rejected"] = tag.get("rejected")
    return score


def evaluate_held_out(
    s: int, runs: dict[int, Path], labels: dict[int, Path], work: Path, *,
    variants: Sequence[Variant], methods: Sequence[str], seeds: Sequence[int],
) -> dict:
    """Every figure for held-out sequence ``s``, trained on the other labelled sequences. Each OLUC variant is
    trained once per seed (range RMSE of each); the first seed's model is localized."""
    from calib.importers.rcv import GROSS_OUTLIER_M
    from calib.measurement import concat
    from calib.site import read_site
    from calib.uwbcsv import read_uwb_csv
    from fusion.baselines import fit_constant_offset
    from models.artifact import load_model, save_model

    train_ids = [n for n in sorted(labels) if n != s]
    train_files = [labels[n] for n in train_ids]
    tables = [read_uwb_csv(labels[n]) for n in train_ids]
    train = concat(tables)
    test = read_uwb_csv(labels[s])
    clean = np.abs(test.bias_m) <= GROSS_OUTLIER_M
    offset = fit_constant_offset(train.anchor, train.range_m, train.true_range_m)
    ranges = {
        "n": int(len(test)), "n_gross": int((~clean).sum()),
        "raw": _range_figures(test.bias_m, clean),
        "offset": _range_figures(offset.apply(test.anchor, test.range_m) - test.true_range_m, clean),
    }
    fits: dict[str, list[dict]] = {}
    model_files = {}
    keep = np.abs(train.bias_m) <= GROSS_OUTLIER_M
    for v in variants:
        by_seed = []
        for seed in seeds:
            model, fit = train_oluc(train.select(keep), v, seed=seed, sources=train_files)
            path = work / "models" / f"sequence{s}_{v.name}_seed{seed}.json"
            save_model(model, path)
            out = load_model(path).predict_table(test, warn=False)  # what `oluc localize --model` reads
            by_seed.append(_range_figures(out.range_m - test.true_range_m, clean))
            fits.setdefault(v.name, []).append(fit)
            model_files.setdefault(v.name, path)  # the first seed's model is the one localized
        ranges[f"oluc_{v.name}"] = {**by_seed[0], "seeds": list(seeds),
                                    "rmse_m_by_seed": [f["rmse_m"] for f in by_seed]}

    site = read_site(runs[s] / "site.toml")
    geo = anchor_geometry(site.p_anchors_site(site.anchor_ids()))
    sources: dict[str, list[str]] = {"raw": [], "offset": ["--offset-from", *map(str, train_files)]}
    sources.update({f"oluc_{k}": ["--model", str(p)] for k, p in model_files.items()})
    position: dict = {}
    for mode in geo.modes:
        for method in methods:
            for name, extra in sources.items():
                out = work / "traj" / f"sequence{s}_{mode}_{method}_{name}.csv"
                out.parent.mkdir(parents=True, exist_ok=True)
                position.setdefault(mode, {}).setdefault(method, {})[name] = _localize(
                    runs[s], out, method=method, mode=mode, extra=extra)
    return {
        "trained_on": [f"sequence{n}" for n in train_ids],
        "geometry": {"extent_m": list(geo.extent_m), "kind": geo.kind, "observability": geo.observability(),
                     "modes": list(geo.modes)},
        "offset_m": {"per_anchor": dict(offset.anchor_m), "pooled": offset.global_m},
        "range": ranges,
        "fits": fits,
        "position": position,
    }


# --- the whole run ---------------------------------------------------------------------------------------------------


def prepare(data: Path, work: Path) -> tuple[dict[int, Path], dict[int, Path], dict[int, dict]]:
    """Import every sequence and label it: run directories, label files and the labeller's summaries."""
    src = data / "rcv-inha"
    if not src.is_dir():
        raise FileNotFoundError(f"RCV data not found at {src} (give --data or set OLUC_DATA)")
    oluc(["import", "rcv", src, "--out", work / "import"])
    runs = {n: work / "import" / f"sequence{n}" for n in SEQUENCES}
    labels, summaries = {}, {}
    (work / "labels").mkdir(parents=True, exist_ok=True)
    for n, run in runs.items():
        labels[n] = work / "labels" / f"sequence{n}.uwb.csv"
        s = oluc_json(["calib", "labels", "--mocap", run / "mocap", "--uwb", run, "--site", run / "site.toml",
                       "--out", labels[n], "--time-offset", "0", "--session", f"sequence{n}", "--json"])
        summaries[n] = {k: s[k] for k in ("n_in", "n_labelled", "n_outside_mocap", "n_in_gap", "agreement_fraction")}
    return runs, labels, summaries


def run_bench(data: Path, work: Path, *, held_out: Sequence[int], variants: Sequence[Variant],
              methods: Sequence[str], seeds: Sequence[int] = (0,)) -> dict:
    t0 = time.perf_counter()
    runs, labels, summaries = prepare(data, work)
    t_prep = time.perf_counter() - t0
    seqs = {}
    for s in held_out:
        seqs[f"sequence{s}"] = {"labels": summaries[s], **evaluate_held_out(
            s, runs, labels, work, variants=variants, methods=methods, seeds=seeds)}
    return {
        "data": str(data / "rcv-inha"),
        "protocol": {
            "split": "leave-one-sequence-out: each held-out sequence is scored by baselines and models fitted on "
                     "the other four",
            "validation": f"models.splits blocked: last {VALIDATION_SHARE:.0%} in time of each training link "
                          "(session/anchor); no test part",
            "labels": "oluc calib labels --time-offset 0 (one recording host), every range LoS",
            "range_rmse_rows": "held-out labelled ranges with |raw bias| <= 1 m (rmse_all_rows_m: every row)",
            "position": "2d_truth_height: oluc localize --height-from truth.csv (the height is the truth's); "
                        "3d: --dim 3, height estimated; --start-near 0 0 0 (take-off point) in both; "
                        "scored by oluc score over the whole truth span",
        },
        "variants": {v.name: v.note for v in variants},
        "sequences": seqs,
        "seconds": {"import_and_labels": round(t_prep, 1), "total": round(time.perf_counter() - t0, 1)},
    }


_W = 21  # table column width


def _f(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"


def _range_cell(fig: dict) -> str:
    by_seed = [v for v in fig.get("rmse_m_by_seed", []) if v is not None]
    spread = f" [{min(by_seed):.3f},{max(by_seed):.3f}]" if len(by_seed) > 1 else ""
    return _f(fig["rmse_m"]) + spread


def format_table(res: dict) -> str:
    seqs = res["sequences"]
    names = ["raw", "offset"] + [f"oluc_{v}" for v in res["variants"]]
    head = "".join(f"{n:>{_W}s}" for n in names)
    lines = [f"RCV {res['data']}: leave-one-sequence-out (train on the other four sequences)", "",
             "Range RMSE, m (held-out ranges without gross faults, |raw bias| <= 1 m)",
             f"{'sequence':12s}{'n':>6s}{'gross':>6s}{head}"]
    for name, s in seqs.items():
        r = s["range"]
        lines.append(f"{name:12s}{r['n']:6d}{r['n_gross']:6d}" + "".join(f"{_range_cell(r[n]):>{_W}s}" for n in names))
    lines.append("  oluc_*: first seed's RMSE [lowest, highest over the seeds "
                 f"{next(iter(seqs.values()))['range'][names[-1]].get('seeds', [])}]")
    lines += ["", "2-D position RMSE, m (oluc score; 2d_truth_height: height taken from the truth; 3d: height "
              "estimated)", f"{'sequence':12s}{'mode':17s}{'method':7s}{head}"]
    for name, s in seqs.items():
        for mode, by_method in s["position"].items():
            for method, by_src in by_method.items():
                lines.append(f"{name:12s}{mode:17s}{method:7s}"
                             + "".join(f"{_f(by_src[n]['rmse_2d_m']):>{_W}s}" for n in names))
    lines += ["", "Anchor geometry (RMS extent along principal axes, m) and what it leaves observable:"]
    for name, s in seqs.items():
        g = s["geometry"]
        lines.append(f"  {name}: {', '.join(f'{e:.3f}' for e in g['extent_m'])}: {g['observability']}")
    lines += ["", "OLUC variants (one-class cascade: RCV has no NLoS label, so no LaNANN, every range LoS):"]
    lines += [f"  oluc_{k}: {v}" for k, v in res["variants"].items()]
    lines += ["", "Meaning of the columns:",
              "  raw:    oluc localize R --site R/site.toml --method M --out T --start-near 0 0 0 (+ mode)",
              "  offset: ... --offset-from <the four training label files> (mean bias per anchor, faults trimmed)",
              "  oluc_*: ... --model <cascade trained (train_cascade, blocked split) on the four training sequences>",
              "  mode 2d_truth_height: --height-from R/truth.csv; 3d: --dim 3 (only where the anchors span a volume)",
              "  then: oluc score T --truth R/truth.csv --json",
              f"seconds: {res['seconds']}"]
    return "\n".join(lines)


def default_data() -> Path:
    return Path(os.environ.get("OLUC_DATA", REPO.parent / "shared" / "data"))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=default_data(),
                    help="folder holding rcv-inha/ (default: $OLUC_DATA, else ../shared/data)")
    ap.add_argument("--held-out", type=int, nargs="+", default=list(SEQUENCES), choices=SEQUENCES,
                    help="sequences to score, each trained on the other four (default: all)")
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--variants", nargs="+", default=["table1", "small"], choices=list(VARIANTS),
                    help="OLUC settings to train (default: table1 small)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2],
                    help="training seeds per variant: range RMSE of each; the first seed's model is localized")
    ap.add_argument("--work", type=Path, help="keep the imported runs, labels, models and trajectories here")
    ap.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = ap.parse_args(argv)
    variants = [VARIANTS[v] for v in args.variants]
    with contextlib.ExitStack() as stack:
        work = args.work or Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="oluc-rcv-")))
        work.mkdir(parents=True, exist_ok=True)
        res = run_bench(args.data, work, held_out=args.held_out, variants=variants, methods=args.methods,
                        seeds=args.seeds)
    if args.json:
        print(json.dumps(res))
    else:
        print(format_table(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
