"""Helpers shared by the sub-commands."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from app.argtools import add_json_option
from calib.io.jsonsafe import json_safe


def print_json(obj: Any) -> None:
    """One JSON object on stdout and nothing else; NaN/inf as null (BRIEF: a figure that cannot be computed is
    null)."""
    sys.stdout.write(json.dumps(json_safe(obj), allow_nan=False) + "\n")


def add_live_inputs(p: argparse.ArgumentParser) -> None:
    """The site and the model ``track`` and ``replay`` both run on."""
    p.add_argument("--site", required=True, metavar="S", help="site.toml with the anchors")
    p.add_argument("--model", required=True, metavar="MODEL",
                   help="trained model file, or 'raw' to track on uncorrected ranges")


def add_live_output_options(p: argparse.ArgumentParser, *, json_note: str = "") -> None:
    """The options ``track`` and ``replay`` share: the final stats, where estimates go, the viewer, the smoother;
    ``json_note`` ends ``--json``'s help."""
    add_json_option(p, "the final stats, at the end" + json_note)
    p.add_argument("--out", metavar="TRAJ",
                   help="trajectory CSV; each estimate is appended as it is made (the fixed-lag smoother's, one per "
                        "round of ranges; with --no-smoother the RLS's, one per range)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--viewer-port", type=int, default=8080, metavar="PORT",
                   help="viewer at http://127.0.0.1:PORT (default 8080; 0 picks a free port)")
    g.add_argument("--no-viewer", action="store_true", help="no browser viewer")
    p.add_argument("--no-smoother", action="store_true",
                   help="no fixed-lag smoother: --out gets the per-range RLS estimates (for slow machines, or "
                        "replays much faster than real time, which cram many epochs into the smoother's lag)")
