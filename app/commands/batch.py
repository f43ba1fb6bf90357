"""``oluc batch RUN... --out DIR [--model MODEL] [--ann-fusion NET] [--method M ...] [--workers N | --scheduler tcp://HOST:PORT] [--json]``

Every run directory (or UWB CSV / recording with ``--site``) through every method on Dask: ``DIR/<run>/<method>.csv``
and ``.tum`` (what ``oluc localize`` writes), a record with the scores (what ``oluc score`` prints) and the content
hash of the inputs, ``DIR/summary.csv``, ``DIR/summary.json`` and ``DIR/report.html``. A task whose record matches
its inputs is not run again. Exit code 1 when some task failed (the others still finish), 2 for bad input.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from app.argtools import add_json_option, examples
from app.batch.plan import default_methods, method_names
from app.commands._common import print_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("batch", help="localize + score + report every run directory on Dask",
                       description=__doc__.split("\n\n", 1)[1],
                       epilog=examples("oluc batch runs/* --out batch/ --model oluc.json --workers 2"))
    p.add_argument("runs", nargs="+", metavar="RUN",
                   help="run directories (uwb.csv or uwb.log, site.toml, truth.csv where it exists), UWB CSVs or "
                        "recordings; glob patterns are expanded (quote them to let oluc do it)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created; reused to resume)")
    p.add_argument("--model", help="cascade model file: enables the oluc+ methods")
    p.add_argument("--ann-fusion", metavar="NET", help="trained ANN-fusion net (.npz, as oluc localize "
                   "--ann-fusion-save writes): enables the ann-fusion+ methods (raw ranges, estimates corrected by "
                   "the net)")
    p.add_argument("--method", nargs="+", choices=method_names(), metavar="M",
                   help=f"correction+estimator, of: {', '.join(method_names())} (default: "
                        f"{', '.join(default_methods(has_model=True))} with --model, else "
                        f"{', '.join(default_methods(has_model=False))})")
    p.add_argument("--site", help="site file for runs without their own site.toml")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, metavar="N",
                   help="local Dask cluster of N worker processes, one thread each (default: the cores)")
    g.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="use this running Dask scheduler instead")
    p.add_argument("--force", action="store_true", help="run every task again, even those already done")
    add_json_option(p, "runs, skipped, failed")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.batch.run import run_batch

    out = Path(args.out)
    res = run_batch(args.runs, out, methods=args.method, model=Path(args.model) if args.model else None,
                    site=Path(args.site) if args.site else None, workers=args.workers, scheduler=args.scheduler,
                    force=args.force, ann_fusion=Path(args.ann_fusion) if args.ann_fusion else None)
    if args.json:
        print_json(res.as_json())
    else:
        print(f"{res.n_tasks} tasks ({len({r for r, _ in res.skipped})} runs with results reused, "
              f"{len(res.skipped)} tasks skipped), {len(res.failed)} failed, in {res.elapsed_s:.2f} s -> "
              f"{out / 'summary.csv'}, {out / 'report.html'}")
        for f in res.failed:
            print(f"failed: {f['run']} {f['method']}: {f['error']}")
    return 1 if res.failed else 0
