"""``oluc report``: one self-contained HTML file comparing methods on runs, or drawing a labelled data set.

A run directory (BRIEF sec. 2) is scored method by method: every trajectory CSV under ``estimates/`` (OLUC's
outputs, named ``<correction>+<estimator>.csv``, e.g. ``oluc+gtsam.csv``) and ``baselines/`` (other systems') against
``truth.csv`` inside the site's evaluation window. A labelled UWB CSV draws the paper's Figs. 2, 4 and 5.
"""

from __future__ import annotations

import base64
import html
import io
import logging
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from calib.atomic import write_text_atomic  # noqa: E402
from calib.errors import InputError  # noqa: E402
from calib.measurement import UwbTable  # noqa: E402
from calib.site import Site, read_site  # noqa: E402
from calib.trajectory import Trajectory, read_trajectory, write_tum  # noqa: E402
from calib.uwbcsv import read_measurements  # noqa: E402
from fusion.metrics import bias_reduction_rate, position_errors, score  # noqa: E402

log = logging.getLogger(__name__)

PM_THRESHOLD_DB = 6.0
MAX_SCATTER_POINTS = 20_000
LOOP_CLOSED_M = 0.5


@dataclass(frozen=True)
class MethodResult:
    name: str
    traj: Trajectory
    rmse_2d_m: float | None
    rmse_3d_m: float | None
    mean_2d_m: float | None
    p95_2d_m: float | None
    loop_closure_m: float | None
    bias_reduction: float | None
    t_err_s: np.ndarray
    err_2d_m: np.ndarray


@dataclass
class RunResult:
    name: str
    path: Path
    site: Site | None
    truth: Trajectory | None
    methods: list[MethodResult] = field(default_factory=list)


def _fig_to_img(fig: plt.Figure, alt: str) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    return f'<figure><img alt="{html.escape(alt)}" src="data:image/png;base64,{data}"><figcaption>{html.escape(alt)}</figcaption></figure>'


def _estimator_of(name: str) -> str | None:
    return name.split("+", 1)[1] if "+" in name else None


def load_run(run_dir: Path) -> RunResult:
    site = read_site(run_dir / "site.toml") if (run_dir / "site.toml").exists() else None
    truth = read_trajectory(run_dir / "truth.csv") if (run_dir / "truth.csv").exists() else None
    run = RunResult(run_dir.name, run_dir, site, truth)
    files = sorted((run_dir / "estimates").glob("*.csv")) + sorted((run_dir / "baselines").glob("*.csv"))
    if not files:
        raise InputError("run directory has no estimates/*.csv or baselines/*.csv to report", path=run_dir)
    window = site.eval_window_s if site is not None else None
    raw: list[tuple[str, Trajectory]] = []
    for f in files:
        name = f.stem if f.parent.name == "estimates" else f"authors {f.stem}"
        raw.append((name, read_trajectory(f)))
    means: dict[str, float | None] = {}
    scored: list[tuple[str, Trajectory, object, np.ndarray, np.ndarray]] = []
    for name, traj in raw:
        if truth is not None:
            s = score(traj, truth, window_s=window, loop=True)
            t_err, e2, _ = position_errors(traj, truth, window_s=window)
        else:
            s = score(traj, loop=True)
            t_err, e2 = np.zeros(0), np.zeros(0)
        means[name] = s.mean_2d_m
        scored.append((name, traj, s, t_err, e2))
    for name, traj, s, t_err, e2 in scored:
        est = _estimator_of(name)
        ref = means.get(f"raw+{est}") if est else None
        brr = bias_reduction_rate(s.mean_2d_m, ref) if (ref and s.mean_2d_m is not None and not name.startswith("raw+")) else None
        run.methods.append(MethodResult(name, traj, s.rmse_2d_m, s.rmse_3d_m, s.mean_2d_m, s.p95_2d_m, s.loop_closure_m, brr, t_err, e2))
    return run


def _fmt(v: float | None, pct: bool = False) -> str:
    if v is None:
        return "–"
    return f"{100 * v:.1f} %" if pct else f"{v:.3f}"


def _run_table(run: RunResult) -> str:
    rows = "".join(
        f"<tr><td>{html.escape(m.name)}</td><td>{_fmt(m.rmse_2d_m)}</td><td>{_fmt(m.rmse_3d_m)}</td>"
        f"<td>{_fmt(m.mean_2d_m)}</td><td>{_fmt(m.p95_2d_m)}</td><td>{_fmt(m.bias_reduction, True)}</td>"
        f"<td>{_fmt(m.loop_closure_m)}</td></tr>"
        for m in run.methods
    )
    return (
        '<table><tr><th>method</th><th>RMSE 2-D (m)</th><th>RMSE 3-D (m)</th><th>mean 2-D (m)</th><th>p95 2-D (m)</th>'
        f"<th>bias reduction vs raw, same estimator</th><th>loop closure (m)</th></tr>{rows}</table>"
    )


def _run_figures(run: RunResult) -> list[str]:
    figs: list[str] = []
    fig, ax = plt.subplots(figsize=(7, 6))
    if run.truth is not None:
        ax.plot(run.truth.p_site[:, 0], run.truth.p_site[:, 1], "k-", lw=2, label="truth")
    for m in run.methods:
        ax.plot(m.traj.p_site[:, 0], m.traj.p_site[:, 1], lw=1, label=m.name)
    if run.site is not None:
        pa = run.site.p_anchors_site()
        ax.plot(pa[:, 0], pa[:, 1], "r^", ms=9, label="anchors")
    ax.set_xlabel("x (m, site frame)")
    ax.set_ylabel("y (m)")
    ax.axis("equal")
    ax.legend(fontsize=7)
    figs.append(_fig_to_img(fig, f"{run.name}: trajectories against truth"))
    if run.truth is not None:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4))
        for m in run.methods:
            if len(m.err_2d_m):
                a1.plot(m.t_err_s, m.err_2d_m, lw=0.8, label=m.name)
                e = np.sort(m.err_2d_m)
                a2.plot(e, np.arange(1, len(e) + 1) / len(e), label=m.name)
        a1.set_xlabel("t (s, host clock)")
        a1.set_ylabel("2-D error (m)")
        a2.set_xlabel("2-D error (m)")
        a2.set_ylabel("CDF")
        a2.legend(fontsize=7)
        figs.append(_fig_to_img(fig, f"{run.name}: error against time and error CDF"))
    timeline = _class_timeline(run)
    if timeline:
        figs.append(timeline)
    return figs


def _class_timeline(run: RunResult) -> str | None:
    """Per-anchor LoS/NLoS over time: p(LoS) from ``corrected.uwb.csv`` where OLUC wrote it, else true labels."""
    table: UwbTable | None = None
    label = ""
    for name, what in (("corrected.uwb.csv", "p(LoS) from the cascade"), ("labels.uwb.csv", "true class")):
        if (run.path / name).exists():
            table = read_measurements(run.path / name)
            label = what
            break
    if table is None or len(table) == 0:
        return None
    if "p_los" in table.extra:
        value = np.array([float(v) if v != "" else np.nan for v in table.extra["p_los"]])
        nlos = value < 0.5
    elif table.has("nlos"):
        nlos = table.nlos == 1
    else:
        return None
    anchors = sorted(set(table.anchor.tolist()))
    fig, ax = plt.subplots(figsize=(12, 0.5 + 0.45 * len(anchors)))
    for i, a in enumerate(anchors):
        sel = table.anchor == a
        t = table.t_s[sel]
        ax.scatter(t[~nlos[sel]], np.full((~nlos[sel]).sum(), i), s=2, c="tab:green", label="LoS" if i == 0 else None)
        ax.scatter(t[nlos[sel]], np.full(nlos[sel].sum(), i), s=2, c="tab:red", label="NLoS" if i == 0 else None)
    ax.set_yticks(range(len(anchors)), anchors)
    ax.set_xlabel("t (s, host clock)")
    ax.legend(loc="upper right", fontsize=7)
    return _fig_to_img(fig, f"{run.name}: per-anchor LoS/NLoS timeline ({label})")


def _subsample(n: int, rng: np.random.Generator) -> np.ndarray:
    return np.sort(rng.choice(n, MAX_SCATTER_POINTS, replace=False)) if n > MAX_SCATTER_POINTS else np.arange(n)


def _dataset_section(path: Path, table: UwbTable) -> str:
    if not np.isfinite(table.true_range_m).any():
        raise InputError("neither a run directory nor a labelled UWB CSV (no true_range_m)", path=path)
    rng = np.random.default_rng(0)
    idx = _subsample(len(table), rng)
    t = table.select(idx)
    los, nlos = t.nlos == 0, t.nlos == 1
    parts = [f"<h2>Data set {html.escape(path.name)}</h2>", f"<p>{len(table)} measurements; "
             f"LoS {(table.nlos == 0).sum()}, NLoS {(table.nlos == 1).sum()}</p>"]
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.scatter(t.true_range_m[los], t.range_m[los], s=2, c="tab:green", label="LoS")
    ax.scatter(t.true_range_m[nlos], t.range_m[nlos], s=2, c="tab:red", label="NLoS")
    lim = [0, float(np.nanmax(t.true_range_m)) * 1.05]
    ax.plot(lim, lim, "r--", label="ideal")
    ax.set_xlabel("true range (m)")
    ax.set_ylabel("raw range (m)")
    ax.legend()
    parts.append(_fig_to_img(fig, "Fig. 2 view: raw against true range per class"))
    if t.has("pm_db"):
        fig, ax = plt.subplots(figsize=(6, 5))
        ax.scatter(t.true_range_m[los], t.pm_db[los], s=2, c="tab:green", label="LoS")
        ax.scatter(t.true_range_m[nlos], t.pm_db[nlos], s=2, c="tab:red", label="NLoS")
        ax.axhline(PM_THRESHOLD_DB, color="r", ls="--", label=f"{PM_THRESHOLD_DB:g} dB threshold")
        ax.set_xlabel("true range (m)")
        ax.set_ylabel("PM = RSS - FPPL (dB)")
        ax.legend()
        parts.append(_fig_to_img(fig, "Fig. 4 view: PM against distance with the fixed threshold"))
        fig = plt.figure(figsize=(7, 6))
        ax3 = fig.add_subplot(projection="3d")
        for mask, c, lab in ((los, "tab:green", "LoS"), (nlos, "tab:red", "NLoS")):
            ax3.scatter(t.range_m[mask], t.fppl_dbm[mask], t.rss_dbm[mask], s=2, c=c, label=lab)
        ax3.set_xlabel("raw range (m)")
        ax3.set_ylabel("FPPL (dBm)")
        ax3.set_zlabel("RSS (dBm)")
        ax3.legend()
        parts.append(_fig_to_img(fig, "Fig. 5 view: range, FPPL and RSS per class"))
    return "\n".join(parts)


CSS = (
    "body{font-family:sans-serif;max-width:1200px;margin:2em auto;color:#222}"
    "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:4px 8px;text-align:right}"
    "td:first-child,th:first-child{text-align:left}figure{margin:1em 0}img{max-width:100%}"
)


def _is_loop(run: RunResult) -> bool:
    """A walk that starts and ends at one point: no truth to say otherwise, or truth that closes within 0.5 m."""
    if run.truth is None:
        return True
    return bool(np.linalg.norm(run.truth.p_site[-1, :2] - run.truth.p_site[0, :2]) < LOOP_CLOSED_M)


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
        return f"<h3>{caption}</h3><table><tr><th>run</th>{head}</tr>{''.join(rows)}</table>"

    parts = ["<h2>Summary</h2>"]
    with_truth = [r for r in runs if r.truth is not None]
    if with_truth:
        parts.append(table("Mean 2-D error (m)", with_truth, lambda m: m.mean_2d_m))
    loops = [r for r in runs if _is_loop(r)]
    if loops:
        parts.append(table("Loop-closure error (m)", loops, lambda m: m.loop_closure_m))
    return "".join(parts)


def build_report(inputs: list[Path], out: Path, *, title: str = "OLUC report") -> list[RunResult]:
    """Write ``out`` (HTML, figures embedded) and TUM exports under ``<out stem>_tum/``. Returns the scored runs."""
    sections: list[str] = []
    runs: list[RunResult] = []
    tum_dir = out.parent / f"{out.stem}_tum"
    for p in inputs:
        if p.is_dir():
            run = load_run(p)
            runs.append(run)
            sections.append(f"<h2>Run {html.escape(run.name)}</h2>")
            if run.truth is None:
                sections.append("<p>No truth for this run: loop-closure error only.</p>")
            sections.append(_run_table(run))
            sections.extend(_run_figures(run))
            for m in run.methods:
                write_tum(m.traj, tum_dir / f"{run.name}__{m.name.replace(' ', '_')}.tum")
        else:
            sections.append(_dataset_section(p, read_measurements(p)))
    if len(runs) > 1:
        sections.insert(0, _summary_table(runs))
    doc = (
        f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>{''.join(sections)}</body></html>"
    )
    write_text_atomic(out, doc)
    return runs
