"""``oluc report``: one self-contained HTML file comparing methods on runs, or drawing a labelled data set.

Inputs (see :data:`app.report.inputs.RUN_LAYOUT`): run directories, whose ``estimates/`` (OLUC's outputs, named
``<correction>+<estimator>.csv``) and ``baselines/`` (other systems') are scored against ``truth.csv`` inside the
site's evaluation window; trajectory CSVs, scored against the truth of the run they lie in or a given one; labelled
UWB CSVs, drawn as the paper's Figs. 2, 4 and 5 and per anchor. Interactive figures use plotly with plotly.js inline,
so the file opens offline; TUM copies of every trajectory go to ``<out stem>_tum/`` beside it (for evo).

Names resolve lazily so that ``oluc --help`` (which reads :data:`RUN_LAYOUT`) loads neither matplotlib nor plotly.
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "build_report": "build", "tum_dir_of": "build",
    "LOOP_CLOSED_M": "inputs", "RUN_LAYOUT": "inputs", "MethodResult": "inputs", "RunResult": "inputs",
    "load_run": "inputs", "load_trajectories": "inputs",
    "CSS": "static", "fig_to_img": "static", "_fig_to_img": "static", "plt": "static",
}

__all__ = sorted(n for n in _WHERE if not n.startswith("_"))


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module 'app.report' has no attribute {name!r}")
    module = importlib.import_module(f"app.report.{_WHERE[name]}")
    return getattr(module, "fig_to_img" if name == "_fig_to_img" else name)
