"""Summary of measurement files (``oluc info``): rows, anchors, groups, time span, classes, raw bias stats."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from calib.records.measurement import UwbTable


def _rms(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(math.sqrt(np.mean(x * x))) if len(x) else None


def _mean(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.mean(x)) if len(x) else None


def summarize(table: UwbTable, *, bad_lines: dict[str, int] | None = None) -> dict[str, Any]:
    """A JSON-ready summary. Bias = raw range - true range, per true class. ``bad_lines``: a recording's lines that
    are no readings, per reason (the key is left out for a CSV)."""
    t = table.t_s
    finite_t = t[np.isfinite(t)]
    nlos = table.nlos
    bias = table.bias_m
    out: dict[str, Any] = {
        "source": table.source,
        "rows": len(table),
        "anchors": sorted(set(table.anchor.tolist())),
        "tags": sorted(set(table.tag.tolist()) - {""}),
        "groups": int(len(set(table.group.tolist()) - {""})),
        "t_start_s": float(finite_t[0]) if len(finite_t) else None,
        "t_end_s": float(finite_t[-1]) if len(finite_t) else None,
        "duration_s": float(finite_t[-1] - finite_t[0]) if len(finite_t) else None,
        "features": [f for f in ("rss_dbm", "fppl_dbm", "pm_db") if table.has(f)],
        "n_los": int(np.sum(nlos == 0)),
        "n_nlos": int(np.sum(nlos == 1)),
        "n_unlabelled": int(np.sum(nlos < 0)),
        "n_with_truth": int(np.sum(np.isfinite(table.true_range_m))),
    }
    if bad_lines is not None:
        out["bad_lines"] = dict(sorted(bad_lines.items()))
    for name, mask in (("los", nlos == 0), ("nlos", nlos == 1), ("all", np.ones(len(table), bool))):
        out[f"raw_bias_mean_{name}_m"] = _mean(bias[mask])
        out[f"raw_bias_rmse_{name}_m"] = _rms(bias[mask])
    return out


def format_summary(s: dict[str, Any]) -> str:
    def f(v: float | None, unit: str = " m") -> str:
        return "n/a" if v is None else f"{v:.3f}{unit}"

    anchors = s["anchors"]
    if s["duration_s"] is None:
        span = "no clock"
    else:
        span = f"{s['t_start_s']:.3f} .. {s['t_end_s']:.3f} s ({s['duration_s']:.1f} s)"
    lines = [
        f"{s['source']}",
        f"  rows        {s['rows']}",
        f"  anchors     {len(anchors)}: {', '.join(anchors[:12])}{' ...' if len(anchors) > 12 else ''}",
        f"  groups      {s['groups']}",
        f"  tags        {', '.join(s['tags']) if s['tags'] else '(one tag)'}",
        f"  time span   {span}",
        f"  features    range_m{''.join(', ' + x for x in s['features'])}",
        f"  classes     LoS {s['n_los']}, NLoS {s['n_nlos']}, unlabelled {s['n_unlabelled']}",
    ]
    if s.get("bad_lines"):
        bad = s["bad_lines"]
        lines.append(f"  bad lines   {sum(bad.values())}: " + ", ".join(f"{k} {v}" for k, v in bad.items()))
    if s["n_with_truth"]:
        lines.append(
            f"  raw bias    LoS mean {f(s['raw_bias_mean_los_m'])} RMSE {f(s['raw_bias_rmse_los_m'])}; "
            f"NLoS mean {f(s['raw_bias_mean_nlos_m'])} RMSE {f(s['raw_bias_rmse_nlos_m'])}; "
            f"all RMSE {f(s['raw_bias_rmse_all_m'])}"
        )
    return "\n".join(lines)
