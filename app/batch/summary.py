"""The batch's aggregate outputs: ``summary.csv`` and ``summary.json`` (one row per run, method and tag) and
``report.html`` (per-method distributions of the errors, the runs worst first; one self-contained file)."""

from __future__ import annotations

import csv
import hashlib
import html
import json
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from app.batch.task import SCORE_KEYS
from app.commands._common import json_safe
from calib.io.atomic import atomic_file, write_text_atomic

ROW_KEYS = ("run", "method", "tag", *SCORE_KEYS)
_DIGEST_META = "oluc-batch-digest"


def summary_rows(records: Sequence[dict]) -> list[dict]:
    """Every record's rows, in the records' order."""
    return [dict(r) for rec in records for r in rec["rows"]]


def batch_json(records: Sequence[dict], skipped: Sequence[tuple[str, str]], failed: Sequence[dict]) -> dict:
    """The ``--json`` object (BRIEF sec. 6): ``runs``, ``skipped`` (the runs of which at least one method was
    reused from an earlier batch), ``skipped_tasks`` ({run, method} of each) and ``failed`` ({run, method, error})."""
    return json_safe({
        "runs": summary_rows(records),
        "skipped": sorted({run for run, _ in skipped}),
        "skipped_tasks": [{"run": run, "method": m} for run, m in skipped],
        "failed": list(failed),
    })


def _cell(v: object) -> str:
    if v is None:
        return ""
    return repr(v) if isinstance(v, float) else str(v)


def write_summary_csv(rows: Sequence[dict], path: Path) -> None:
    with atomic_file(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(ROW_KEYS)
        for r in rows:
            w.writerow([_cell(r.get(k)) for k in ROW_KEYS])


def write_summary_json(obj: dict, path: Path) -> None:
    text = json.dumps(obj, allow_nan=False, indent=1)
    write_text_atomic(path, text + "\n")


def _digest(records: Sequence[dict], failed: Sequence[dict], methods: Sequence[str]) -> str:
    body = [[r["key"], r["rows"]] for r in records], list(failed), list(methods)
    return hashlib.sha256(json.dumps(body, sort_keys=True, default=str).encode()).hexdigest()


def report_is_current(path: Path, records: Sequence[dict], failed: Sequence[dict], methods: Sequence[str]) -> bool:
    """Whether ``path`` already shows exactly these results (a batch that skipped everything need not redraw)."""
    try:
        with open(path, encoding="utf-8") as f:
            head = f.read(4096)
    except OSError:
        return False
    return f'<meta name="{_DIGEST_META}" content="{_digest(records, failed, methods)}">' in head


def _pooled_errors(records: Sequence[dict], methods: Sequence[str]) -> dict[str, np.ndarray]:
    out: dict[str, list[float]] = {m: [] for m in methods}
    for rec in records:
        for err in rec.get("err_2d_m", {}).values():
            out[rec["method"]].extend(err)
    return {m: np.asarray(v, dtype=np.float64) for m, v in out.items()}


def _distribution_figures(errors: dict[str, np.ndarray]) -> list[str]:
    from app.report import _fig_to_img, plt

    have = {m: e for m, e in errors.items() if len(e)}
    if not have:
        return []
    fig, (ax_box, ax_cdf) = plt.subplots(1, 2, figsize=(12, 4.5))
    ax_box.boxplot(list(have.values()), whis=(5, 95), showfliers=False)
    ax_box.set_xticks(range(1, len(have) + 1), list(have), rotation=20)
    ax_box.set_ylabel("2-D error (m); box: quartiles, whiskers: 5-95 %")
    for m, e in have.items():
        s = np.sort(e)
        ax_cdf.plot(s, np.arange(1, len(s) + 1) / len(s), label=m)
    ax_cdf.set_xlim(0.0, float(np.percentile(np.concatenate(list(have.values())), 99)))
    ax_cdf.set_xlabel("2-D error (m), up to the pooled 99th percentile")
    ax_cdf.set_ylabel("fraction of estimates")
    ax_cdf.grid(alpha=0.3)
    ax_cdf.legend()
    return [_fig_to_img(fig, "2-D position error of every estimate inside the evaluation windows, pooled over runs")]


def _per_run_figure(rows: Sequence[dict], methods: Sequence[str]) -> list[str]:
    from app.report import _fig_to_img, plt

    per = {m: [r["rmse_2d_m"] for r in rows if r["method"] == m and r["rmse_2d_m"] is not None] for m in methods}
    per = {m: v for m, v in per.items() if v}
    if not per:
        return []
    fig, ax = plt.subplots(figsize=(12, 4))
    ax.boxplot(list(per.values()), showfliers=False)
    rng = np.random.default_rng(0)  # horizontal jitter of the dots only
    for k, v in enumerate(per.values(), start=1):
        ax.plot(k + rng.uniform(-0.12, 0.12, len(v)), v, "k.", alpha=0.6)
    ax.set_xticks(range(1, len(per) + 1), list(per))
    ax.set_ylabel("RMSE 2-D of a run (m)")
    ax.grid(alpha=0.3, axis="y")
    return [_fig_to_img(fig, "RMSE 2-D per run and method (one dot a run and tag)")]


def _fmt(v: float | None) -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.3f}"


def _quantile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def _method_table(rows: Sequence[dict], errors: dict[str, np.ndarray], methods: Sequence[str]) -> str:
    body = ""
    for m in methods:
        rm = [r["rmse_2d_m"] for r in rows if r["method"] == m and r["rmse_2d_m"] is not None]
        lc = [r["loop_closure_m"] for r in rows if r["method"] == m and r["loop_closure_m"] is not None]
        e = errors.get(m, np.zeros(0))
        pooled = [float(np.median(e)), float(np.percentile(e, 95))] if len(e) else [None, None]
        body += (f"<tr><td>{html.escape(m)}</td><td>{len(rm)}</td><td>{_fmt(_quantile(rm, 50))}</td>"
                 f"<td>{_fmt(_quantile(rm, 95))}</td><td>{_fmt(max(rm, default=None))}</td><td>{_fmt(pooled[0])}</td>"
                 f"<td>{_fmt(pooled[1])}</td><td>{len(lc)}</td><td>{_fmt(_quantile(lc, 50))}</td></tr>")
    return ("<table><tr><th>method</th><th>runs with truth</th><th>median RMSE 2-D (m)</th><th>p95 RMSE 2-D (m)</th>"
            "<th>worst RMSE 2-D (m)</th><th>median error, all estimates (m)</th><th>p95 error, all estimates (m)</th>"
            f"<th>runs without truth</th><th>median loop closure (m)</th></tr>{body}</table>")


def _worst_first_table(rows: Sequence[dict], methods: Sequence[str]) -> str:
    """Runs (and tags) by their worst figure over the methods, largest first: RMSE 2-D where truth exists, the
    loop-closure error after them where it does not."""
    cells: dict[tuple[str, str], dict[str, dict]] = {}
    for r in rows:
        cells.setdefault((r["run"], r["tag"]), {})[r["method"]] = r

    def figure(r: dict) -> float | None:
        return r["rmse_2d_m"] if r["rmse_2d_m"] is not None else r["loop_closure_m"]

    def order(item: tuple[tuple[str, str], dict[str, dict]]) -> tuple[int, float, str]:
        by_m = item[1]
        has_truth = any(r["rmse_2d_m"] is not None for r in by_m.values())
        vals = [v for v in (figure(r) for r in by_m.values()) if v is not None]
        return (0 if has_truth else 1, -max(vals, default=-math.inf), item[0][0])

    body = ""
    for (run, tag), by_m in sorted(cells.items(), key=order):
        kind = "RMSE 2-D" if any(r["rmse_2d_m"] is not None for r in by_m.values()) else "loop closure"
        tds = "".join(f"<td>{_fmt(figure(by_m[m]) if m in by_m else None)}</td>" for m in methods)
        body += f"<tr><td>{html.escape(run)}</td><td>{html.escape(tag)}</td><td>{kind}</td>{tds}</tr>"
    head = "".join(f"<th>{html.escape(m)} (m)</th>" for m in methods)
    return f"<table><tr><th>run</th><th>tag</th><th>figure</th>{head}</tr>{body}</table>"


def write_report(records: Sequence[dict], failed: Sequence[dict], methods: Sequence[str], path: Path, *,
                 title: str = "OLUC batch") -> None:
    """``report.html``: figures as embedded PNG, no script, nothing fetched from the network."""
    from app.report import CSS

    rows = summary_rows(records)
    errors = _pooled_errors(records, methods)
    n_runs = len({r["run"] for r in rows} | {f["run"] for f in failed})
    parts = [f"<p>{n_runs} runs, {len(methods)} methods: {len(records)} (run, method) results, "
             f"{len(failed)} failed.</p>", "<h2>Per method</h2>", _method_table(rows, errors, methods),
             *_distribution_figures(errors), *_per_run_figure(rows, methods), "<h2>Runs, worst first</h2>", _worst_first_table(rows, methods)]
    if failed:
        items = "".join(f"<li>{html.escape(f['run'])} {html.escape(f['method'])}: {html.escape(f['error'])}</li>"
                        for f in failed)
        parts += ["<h2>Failed</h2>", f"<ul>{items}</ul>"]
    doc = (f"<!DOCTYPE html><html><head><meta charset='utf-8'>"
           f'<meta name="{_DIGEST_META}" content="{_digest(records, failed, methods)}"><title>{html.escape(title)}</title>'
           f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>{''.join(parts)}</body></html>")
    write_text_atomic(path, doc)
