"""The report page: runs, data sets and provenance, written as one HTML file."""

from __future__ import annotations

import html
from collections import Counter
from pathlib import Path
from typing import Sequence

from app.report.classes import class_section, rows_of_run
from app.report.dataset import dataset_section
from app.report.inputs import LOOP_CLOSED_M, MethodResult, RunResult, input_kind, load_run, load_trajectories
from app.report.interactive import PLOTLY_CALL, error_figure, plotly_script, trajectory_figure
from app.report.provenance import provenance_html
from app.report.static import CSS, bias_figure
from calib.io.atomic import write_text_atomic
from calib.io.trajectory import write_tum
from calib.io.uwbcsv import read_measurements
from calib.records.measurement import UwbTable

REDUCTION_HEADER = "reduction of mean 2-D error vs raw ranges, same estimator"


def tum_dir_of(out: Path) -> Path:
    """Where :func:`build_report` writes the TUM copies of the trajectories it reports."""
    return out.parent / f"{out.stem}_tum"


def _fmt(v: float | None, pct: bool = False) -> str:
    if v is None:
        return "–"
    return f"{100 * v:.1f} %" if pct else f"{v:.3f}"


def _loop_cell(m: MethodResult, run: RunResult) -> str:
    if m.loop_closure_m is not None:
        return _fmt(m.loop_closure_m)
    if m.truth_gap_m is not None:
        return f'<span title="truth start and end {m.truth_gap_m:.2f} m apart">not a loop</span>'
    return "–"


def _run_table(run: RunResult) -> str:
    rows = "".join(
        f"<tr><td>{html.escape(m.name)}</td><td>{_fmt(m.rmse_2d_m)}</td><td>{_fmt(m.rmse_3d_m)}</td>"
        f"<td>{_fmt(m.mean_2d_m)}</td><td>{_fmt(m.p95_2d_m)}</td><td>{_fmt(m.mean_2d_reduction, True)}</td>"
        f"<td>{_loop_cell(m, run)}</td></tr>"
        for m in run.methods
    )
    return (
        '<table class="methods"><tr><th>method</th><th>RMSE 2-D (m)</th><th>RMSE 3-D (m)</th><th>mean 2-D (m)</th>'
        f"<th>p95 2-D (m)</th><th>{REDUCTION_HEADER}</th><th>loop closure, start to end (m)</th></tr>{rows}</table>"
    )


def _loop_note(run: RunResult) -> str:
    if run.loop_forced:
        return "<p>Loop closure reported for every method (--loop): the walk is taken to end where it started.</p>"
    if run.truth is None:
        return ("<p>No truth for this run: nothing to score against; with --loop the distance between each estimate's "
                "start and end is reported as its loop-closure error.</p>")
    gaps = [m.truth_gap_m for m in run.methods if m.truth_gap_m is not None]
    if gaps and max(gaps) > LOOP_CLOSED_M:
        return (f"<p>No loop closure: the truth does not return to its start over the estimates' span (start and end "
                f"up to {max(gaps):.2f} m apart; a loop closes within {LOOP_CLOSED_M:g} m; --loop overrides).</p>")
    return ""


def _read_if(path: Path) -> UwbTable | None:
    return read_measurements(path) if path.exists() else None


def _run_section(run: RunResult) -> list[str]:
    parts = [f'<h2 id="{html.escape(run.name)}">Run {html.escape(run.name)}</h2>', _run_table(run), _loop_note(run),
             trajectory_figure(run)]
    err = error_figure(run)
    if err:
        parts.append(err)
    if run.path is not None:
        labels = _read_if(run.path / "labels.uwb.csv")
        if labels is not None:
            bias = bias_figure(labels, f"{run.name} ({len(labels)} labelled ranges)")
            if bias:
                parts.append(bias)
        parts += class_section(rows_of_run(_read_if(run.path / "corrected.uwb.csv"), labels), run.name)
    return parts


def _summary_table(runs: list[RunResult]) -> str:
    """Every method on every run: mean 2-D error where there is truth (the paper's Fig. 11), loop-closure error on
    walks that end where they started (Table III)."""
    names: list[str] = []
    for r in runs:
        names += [m.name for m in r.methods if m.name not in names]
    head = "".join(f"<th>{html.escape(n)}</th>" for n in names)

    def table(caption: str, rows_of: list[RunResult], value) -> str:
        rows = []
        for r in rows_of:
            by = {m.name: m for m in r.methods}
            cells = "".join(f"<td>{_fmt(value(by[n]) if n in by else None)}</td>" for n in names)
            rows.append(f"<tr><td>{html.escape(r.name)}</td>{cells}</tr>")
        return f"<h3>{caption}</h3><table class='summary'><tr><th>run</th>{head}</tr>{''.join(rows)}</table>"

    parts = ["<h2>Summary</h2>"]
    with_truth = [r for r in runs if r.truth is not None]
    if with_truth:
        parts.append(table("Mean 2-D error (m)", with_truth, lambda m: m.mean_2d_m))
    loops = [r for r in runs if any(m.loop_closure_m is not None for m in r.methods)]
    if loops:
        parts.append(table("Loop-closure error (m), walks that end where they start", loops,
                           lambda m: m.loop_closure_m))
    return "".join(parts)


def _load(inputs: Sequence[Path], *, truth: Path | None, site: Path | None, loop: bool) -> list[RunResult | Path]:
    """Runs (run directories, and trajectory files grouped by their truth) and data sets, in the order given."""
    items: list[RunResult | Path] = []
    traj_files = []
    for p in inputs:
        kind = input_kind(p)
        if kind == "run":
            items.append(load_run(p, loop=loop))
        elif kind == "trajectory":
            traj_files.append(p)
        else:
            items.append(p)
    if traj_files:
        items += load_trajectories(traj_files, truth_file=truth, site_file=site, loop=loop)
    _unique_names([i for i in items if isinstance(i, RunResult)])
    return items


def _unique_names(runs: list[RunResult]) -> None:
    """Runs of one name (``a/walk1`` and ``b/walk1``) are told apart by their folder: each keeps its own section,
    summary row and TUM copies."""
    counts = Counter(r.name for r in runs)
    for r in runs:
        if counts[r.name] > 1 and r.path is not None:
            r.name = f"{r.path.resolve().parent.name}/{r.name}"


def _tum_name(run: RunResult, m: MethodResult) -> str:
    return f"{run.name}__{m.name}".replace(" ", "_").replace("/", "_") + ".tum"


def build_report(
    inputs: Sequence[Path], out: Path, *, title: str = "OLUC report", loop: bool = False, truth: Path | None = None,
    site: Path | None = None, models: Sequence[Path] = (), command: str | None = None, commands: Sequence[str] = (),
) -> list[RunResult]:
    """Write ``out`` (HTML, figures and plotly.js embedded) and TUM copies of every trajectory under
    :func:`tum_dir_of` ``(out)``. ``loop``: report loop closure for every walk; ``truth``/``site``: what trajectory
    files are scored against; ``models``, ``command``, ``commands``: recorded as provenance. Returns the runs."""
    sections: list[str] = []
    runs: list[RunResult] = []
    for item in _load(inputs, truth=truth, site=site, loop=loop):
        if isinstance(item, RunResult):
            runs.append(item)
            sections += _run_section(item)
            for m in item.methods:
                write_tum(m.traj, tum_dir_of(out) / _tum_name(item, m))
        else:
            sections.append(dataset_section(item, read_measurements(item)))
    if len(runs) > 1:
        sections.insert(0, _summary_table(runs))
    sections.append(provenance_html(inputs, models=models, command=command, commands=commands))
    # plotly.js (4.8 MB) only in pages with an interactive figure: a data-set page stays small.
    script = plotly_script() if any(PLOTLY_CALL in s for s in sections) else ""
    doc = (
        f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{CSS}</style>{script}</head><body><h1>{html.escape(title)}</h1>"
        f"{''.join(sections)}</body></html>"
    )
    write_text_atomic(out, doc)
    return runs
