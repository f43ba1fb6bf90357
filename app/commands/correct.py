"""``oluc correct --model MODEL UWB --out F``: the measurements with the cascade's outputs added as columns.

``range_m`` stays the raw range; the added columns are p_los, range_corrected_m and sigma_corrected_m (under the
model's combine setting), and each class's range and sigma, the routed (eq. 8) and the mixture range and sigma.
A row lacking a feature the model needs gets empty cells.
"""

from __future__ import annotations

import argparse
import logging

import numpy as np

from app.argtools import examples
from calib.io.atomic import check_output_file
from calib.io.uwbcsv import read_measurements, write_uwb_csv
from models.artifact import load_model

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("correct", help="write measurements with the cascade's corrected ranges and sigmas",
                       epilog=examples("oluc correct --model oluc.json run/uwb.log --out run/corrected.uwb.csv"))
    p.add_argument("--model", required=True, metavar="MODEL", help="model file from `oluc train`")
    p.add_argument("uwb", metavar="UWB", help="UWB CSV, recording (.log) or run directory")
    p.add_argument("--out", required=True, metavar="F", help="UWB CSV to write")
    p.set_defaults(func=run)


def _cells(values: np.ndarray) -> list[str]:
    return ["" if not np.isfinite(v) else repr(float(v)) for v in values.tolist()]


def run(args: argparse.Namespace) -> int:
    check_output_file(args.out)
    model = load_model(args.model)
    table = read_measurements(args.uwb)
    out = model.predict_table(table)
    clash = [c for c in out.columns() if c in table.extra]
    if clash:
        log.warning("%s: replacing existing column(s) %s", args.uwb, clash)
    corrected = table.with_extra(**{name: _cells(v) for name, v in out.columns().items()})
    write_uwb_csv(corrected, args.out)
    n_ok = int(np.isfinite(out.p_los).sum())
    log.info("corrected %d of %d rows -> %s", n_ok, len(table), args.out)
    return 0
