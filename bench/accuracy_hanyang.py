"""Hanyang outdoor walks (RTK truth): 2-D RMSE per run under the authors' protocol, for raw, constant offset and
OLUC ranges through RLS and the GTSAM smoother, beside the authors' LS and ESKF (issue 6).

    python bench/accuracy_hanyang.py [--data DIR] [--work DIR] [--json]

What runs (the CLI in-process, ``app.cli.run_captured``):

1. ``oluc import hanyang DATA/hanyang-outdoor --out W/import``: the static sets (one CSV per class) and one run
   directory per dynamic walk, with the authors' LS/ESKF estimates and their evaluation window in ``site.toml``.
2. ``oluc train W/import/static_los.uwb.csv W/import/static_nlos.uwb.csv --out W/hanyang.json --split grouped``:
   the cascade and the constant offset learn from the static sets only; no dynamic walk enters training.
3. Per walk R and method M (rls, gtsam; and the class-aware rls-nlos, gtsam-nlos on OLUC's ranges, gtsam-nlos on
   the raw ones): ``oluc localize R --site R/site.toml --method M --out T`` with the raw
   ranges, ``--offset-from`` the two static files (mean bias per anchor), or ``--model W/hanyang.json``. Every
   track starts from a multilateration of the ranges alone: no truth enters an estimate.
   With ``--model`` and a smoother, ``--sigma-scale auto`` (the default) hands the smoother the cascade's sigmas
   mapped onto a raw range's level (x 0.1 m / the model's reference LoS sigma); ``oluc-sigma1+gtsam`` is the same
   track with the cascade's sigmas as calibrated (``--sigma-scale 1``, the default before issue 14's fix).
4. ``oluc score T --truth R/truth.csv --site R/site.toml --json`` (the site's window is the authors'), and the same
   for ``R/baselines/LS.csv`` and ``R/baselines/ESKF.csv``.

The figures are 2-D RMSE in metres; the authors' target for OLUC+GTSAM is their ESKF.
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

from app.cli import run_captured

REPO = Path(__file__).resolve().parents[1]
METHODS = ("rls", "gtsam")
SOURCES = ("raw", "offset", "oluc")
# The class-aware estimators (fusion.nlos), on the ranges they are meant for: the cascade's (and raw for reference).
NLOS_RUNS = (("oluc", "rls-nlos"), ("oluc", "gtsam-nlos"), ("raw", "gtsam-nlos"))
# The smoother on the cascade's sigmas as calibrated on its static training links (what --sigma-scale auto replaces).
SIGMA1_RUNS = (("oluc-sigma1", "gtsam"),)


def _json(argv: Sequence[object]) -> dict:
    return json.loads(run_captured([str(a) for a in argv]))


def run_bench(data: Path, work: Path) -> dict:
    t0 = time.perf_counter()
    imp = work / "import"
    run_captured(["import", "hanyang", str(data / "hanyang-outdoor"), "--out", str(imp)])
    static = [imp / "static_los.uwb.csv", imp / "static_nlos.uwb.csv"]
    model = work / "hanyang.json"
    run_captured(["train", *map(str, static), "--out", str(model), "--split", "grouped"])
    t_train = time.perf_counter() - t0
    extra = {"raw": [], "offset": ["--offset-from", *map(str, static)], "oluc": ["--model", str(model)],
             "oluc-sigma1": ["--model", str(model), "--sigma-scale", "1"]}
    runs = {}
    for run in sorted(p for p in (imp / "dynamic").iterdir() if p.is_dir()):
        site, truth = run / "site.toml", run / "truth.csv"
        fig: dict[str, float | None] = {}
        for src, method in [(s, m) for s in SOURCES for m in METHODS] + list(NLOS_RUNS) + list(SIGMA1_RUNS):
            traj = work / "tracks" / run.name / f"{src}+{method}.csv"
            traj.parent.mkdir(parents=True, exist_ok=True)
            run_captured(["localize", str(run), "--site", str(site), "--method", method, "--out", str(traj),
                          *extra[src]])
            fig[f"{src}+{method}"] = _json(["score", traj, "--truth", truth, "--site", site, "--json"])["rmse_2d_m"]
        for name in ("LS", "ESKF"):
            fig[f"authors_{name}"] = _json(["score", run / "baselines" / f"{name}.csv", "--truth", truth, "--site",
                                            site, "--json"])["rmse_2d_m"]
        runs[run.name] = fig
    return {"data": str(data / "hanyang-outdoor"), "trained_on": "Hanyang static (static_los + static_nlos)",
            "runs": runs, "seconds": {"import_and_train": round(t_train, 1),
                                      "total": round(time.perf_counter() - t0, 1)}}


def format_table(res: dict) -> str:
    cols = ([f"{s}+{m}" for m in METHODS for s in SOURCES] + [f"{s}+{m}" for s, m in NLOS_RUNS + SIGMA1_RUNS]
            + ["authors_LS", "authors_ESKF"])
    width = [max(14, len(c) + 2) for c in cols]
    lines = [f"Hanyang {res['data']}: 2-D RMSE (m) under the authors' protocol; cascade and offset trained on "
             f"{res['trained_on']}", "",
             f"{'run':14s}" + "".join(f"{c:>{w}s}" for c, w in zip(cols, width)) + "  OLUC+GTSAM < ESKF"]
    for name, fig in res["runs"].items():
        below = fig["oluc+gtsam"] is not None and fig["oluc+gtsam"] < fig["authors_ESKF"]
        lines.append(f"{name:14s}" + "".join(f"{fig[c]:{w}.3f}" for c, w in zip(cols, width))
                     + f"  {'yes' if below else 'no'}")
    for col in ("oluc+gtsam", "oluc+gtsam-nlos", "oluc-sigma1+gtsam"):
        ratio = [f[col] / f["raw+gtsam"] for f in res["runs"].values()]
        lines.append(f"{col} / raw+gtsam: mean {sum(ratio) / len(ratio):.3f}, worst {max(ratio):.3f} "
                     "(issue 14: every walk <= 1, mean <= 0.90)")
    lines.append(f"seconds: {res['seconds']}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("OLUC_DATA", REPO.parent / "shared" / "data")),
                    help="folder holding hanyang-outdoor/ (default: $OLUC_DATA, else ../shared/data)")
    ap.add_argument("--work", type=Path, help="keep the imported runs, model and tracks here")
    ap.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = ap.parse_args(argv)
    with contextlib.ExitStack() as stack:
        work = args.work or Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="oluc-hanyang-")))
        work.mkdir(parents=True, exist_ok=True)
        res = run_bench(args.data, work)
    print(json.dumps(res) if args.json else format_table(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
