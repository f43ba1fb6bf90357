"""``oluc evaluate --model MODEL DATA... [--json]``"""

from __future__ import annotations

import argparse

from app.argtools import add_json_option, examples
from app.commands._common import print_json
from app.commands.train import format_figures
from calib.errors import ModelError
from calib.io.uwbcsv import read_measurements
from calib.records.measurement import concat
from models.artifact import load_model
from models.evaluate import metrics, missing_baselines, predictions


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="accuracy and corrected-range RMSE of a model on labelled data",
                       epilog=examples("oluc evaluate --model oluc.json run/labels.uwb.csv",
                                       "oluc evaluate --model oluc.json test/*.uwb.csv --json"))
    p.add_argument("--model", required=True, metavar="MODEL", help="model file from `oluc train`")
    p.add_argument("data", nargs="+", metavar="DATA", help="labelled UWB CSV(s), recordings or run directories")
    add_json_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    model = load_model(args.model)
    missing = missing_baselines(model)
    if missing:
        raise ModelError(f"{args.model}: the model holds no baseline(s) {', '.join(missing)} to evaluate beside it "
                         f"(a model from `oluc train` has them)")
    tables = [read_measurements(p) for p in args.data]
    table = tables[0] if len(tables) == 1 else concat(tables)
    fig = metrics(predictions(model, table))
    fig["domain_notes"] = [n for t in tables for n in model.domain_notes(t)]
    if args.json:
        print_json(fig)
    else:
        print(format_figures(fig, ", ".join(args.data)))  # the training-domain warning went to stderr once
    return 0
