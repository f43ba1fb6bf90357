"""LoS/NLoS as the cascade predicted it beside the true class: timeline, confusion matrix, calibration curve."""

from __future__ import annotations

import html
from dataclasses import dataclass

import numpy as np

from app.report.interactive import figure_html, make_subplots
from app.report.static import fig_to_img, plt
from calib.records.measurement import UwbTable

P_LOS_THRESHOLD = 0.5  # BRIEF sec. 4: classification accuracy at p = 0.5
CALIBRATION_BINS = 10


@dataclass(frozen=True)
class ClassRows:
    """One row per measurement: p_los NaN where not predicted, nlos_true -1 where not labelled."""

    t_s: np.ndarray
    anchor: np.ndarray
    p_los: np.ndarray
    nlos_true: np.ndarray
    source: str

    @property
    def has_pred(self) -> bool:
        return bool(np.isfinite(self.p_los).any())

    @property
    def has_true(self) -> bool:
        return bool((self.nlos_true >= 0).any())


def _p_los(table: UwbTable) -> np.ndarray:
    if "p_los" not in table.extra:
        return np.full(len(table), np.nan)
    return np.array([float(v) if v != "" else np.nan for v in table.extra["p_los"]])


def _true_class(table: UwbTable) -> np.ndarray:
    return table.nlos.astype(np.int64) if table.has("nlos") else np.full(len(table), -1)


def _keys(table: UwbTable) -> list[str]:
    return [f"{g}|{a}|{t:.6f}" for g, a, t in zip(table.tag, table.anchor, table.t_s)]


def rows_of_table(table: UwbTable, source: str) -> ClassRows:
    return ClassRows(table.t_s, table.anchor, _p_los(table), _true_class(table), source)


def rows_of_run(pred: UwbTable | None, true: UwbTable | None) -> ClassRows | None:
    """A run's ``corrected.uwb.csv`` (p(LoS)) joined to its ``labels.uwb.csv`` (true class) on (tag, anchor, time)."""
    if pred is None or "p_los" not in pred.extra:
        return rows_of_table(true, "labels.uwb.csv") if true is not None and true.has("nlos") else None
    rows = rows_of_table(pred, "corrected.uwb.csv")
    if true is None or not true.has("nlos"):
        return rows
    label_of = dict(zip(_keys(true), true.nlos.astype(np.int64)))
    nlos = np.array([label_of.get(k, -1) for k in _keys(pred)], dtype=np.int64)
    return ClassRows(rows.t_s, rows.anchor, rows.p_los, nlos, "corrected.uwb.csv joined to labels.uwb.csv")


def timeline_figure(rows: ClassRows, run_name: str) -> str:
    """Per anchor: true NLoS shaded, predicted p(LoS) as dots, on one time axis."""
    anchors = sorted(set(rows.anchor.tolist()))
    fig, axes = plt.subplots(len(anchors), 1, figsize=(12, 0.4 + 0.9 * len(anchors)), sharex=True, squeeze=False)
    for ax, a in zip(axes[:, 0], anchors):
        sel = rows.anchor == a
        order = np.argsort(rows.t_s[sel], kind="stable")
        t, p, y = rows.t_s[sel][order], rows.p_los[sel][order], rows.nlos_true[sel][order]
        if rows.has_true:
            ax.fill_between(t, 0, 1, where=y == 1, step="mid", color="tab:red", alpha=0.3, lw=0,
                            transform=ax.get_xaxis_transform(), label="true NLoS")
        if rows.has_pred:
            ax.scatter(t, p, s=1.5, c="tab:blue", label="predicted p(LoS)")
            ax.axhline(P_LOS_THRESHOLD, color="0.5", lw=0.6, ls="--")
        ax.set_ylim(-0.05, 1.05)
        ax.set_ylabel(str(a), rotation=0, ha="right", va="center")
        ax.set_yticks([0, 1])
    axes[0, 0].legend(loc="upper right", fontsize=7, ncols=2)
    axes[-1, 0].set_xlabel("t (s, host clock)")
    what = {(True, True): "predicted p(LoS) (dots; LoS above the dashed 0.5 line) against the true class (NLoS "
                          "shaded red)",
            (True, False): "predicted p(LoS) (no true labels for this run)",
            (False, True): "true class (NLoS shaded red; no predictions: run `oluc correct` into corrected.uwb.csv)"}
    caption = f"{run_name}: per-anchor LoS/NLoS over time, {what[(rows.has_pred, rows.has_true)]}; from {rows.source}"
    return fig_to_img(fig, caption)


def confusion_counts(p_los: np.ndarray, nlos_true: np.ndarray) -> np.ndarray:
    """2x2 counts, rows the true class (LoS, NLoS), columns the predicted one at p(LoS) >= 0.5."""
    pred_nlos = (p_los < P_LOS_THRESHOLD).astype(np.int64)
    return np.array([[np.sum((nlos_true == t) & (pred_nlos == p)) for p in (0, 1)] for t in (0, 1)])


def confusion_table(rows: ClassRows) -> str:
    ok = np.isfinite(rows.p_los) & (rows.nlos_true >= 0)
    c = confusion_counts(rows.p_los[ok], rows.nlos_true[ok])
    n = int(c.sum())
    acc = (c[0, 0] + c[1, 1]) / n if n else float("nan")

    def cell(i: int, j: int) -> str:
        tot = c[i].sum()
        return f"<td>{c[i, j]} ({100 * c[i, j] / tot:.1f} %)</td>" if tot else f"<td>{c[i, j]}</td>"

    body = "".join(f"<tr><td>true {lab}</td>{cell(i, 0)}{cell(i, 1)}</tr>" for i, lab in enumerate(("LoS", "NLoS")))
    return (f'<table class="confusion"><caption>Confusion matrix, {n} labelled measurements, predicted class at '
            f"p(LoS) &ge; {P_LOS_THRESHOLD:g}: accuracy {100 * acc:.1f} % (row percentages)</caption>"
            f"<tr><th></th><th>predicted LoS</th><th>predicted NLoS</th></tr>{body}</table>")


@dataclass(frozen=True)
class Calibration:
    p_mean: np.ndarray  # per non-empty bin: mean predicted p(LoS)
    los_rate: np.ndarray  # per non-empty bin: fraction truly LoS
    count: np.ndarray
    ece: float  # expected calibration error: count-weighted mean |los_rate - p_mean|


def calibration(p_los: np.ndarray, nlos_true: np.ndarray, bins: int = CALIBRATION_BINS) -> Calibration:
    b = np.minimum((p_los * bins).astype(np.int64), bins - 1)
    count = np.bincount(b, minlength=bins)
    keep = count > 0
    p_mean = np.bincount(b, weights=p_los, minlength=bins)[keep] / count[keep]
    los_rate = np.bincount(b, weights=(nlos_true == 0).astype(float), minlength=bins)[keep] / count[keep]
    ece = float(np.sum(count[keep] * np.abs(los_rate - p_mean)) / count.sum())
    return Calibration(p_mean, los_rate, count[keep], ece)


def reliability_figure(rows: ClassRows, run_name: str) -> str:
    """Reliability diagram (interactive: each bin's count on hover) with the bins' counts below."""
    ok = np.isfinite(rows.p_los) & (rows.nlos_true >= 0)
    cal = calibration(rows.p_los[ok], rows.nlos_true[ok])
    fig = make_subplots(rows=2, cols=1, shared_xaxes=True, row_heights=[0.75, 0.25], vertical_spacing=0.05)
    fig.add_scatter(x=[0, 1], y=[0, 1], mode="lines", name="perfectly calibrated",
                    line=dict(color="black", dash="dash", width=1), row=1, col=1)
    fig.add_scatter(x=cal.p_mean, y=cal.los_rate, mode="lines+markers", name=f"cascade (ECE {cal.ece:.3f})",
                    customdata=cal.count, hovertemplate="p(LoS) %{x:.2f}: %{y:.2f} truly LoS, n = %{customdata}",
                    line=dict(color="#1f77b4"), row=1, col=1)
    fig.add_bar(x=cal.p_mean, y=cal.count, name="measurements per bin", width=0.08, marker_color="#1f77b4",
                showlegend=False, row=2, col=1)
    fig.update_layout(height=480, width=560, legend=dict(x=0.02, y=0.98), margin=dict(t=30))
    fig.update_yaxes(title_text="fraction truly LoS", range=[-0.02, 1.02], row=1, col=1)
    fig.update_yaxes(title_text="count", type="log", row=2, col=1)
    fig.update_xaxes(title_text="predicted p(LoS), bin mean", range=[0, 1], row=2, col=1)
    caption = (f"{run_name}: calibration curve (reliability diagram) of p(LoS) in {CALIBRATION_BINS} bins against "
               f"the true class; expected calibration error ECE = {cal.ece:.3f}; counts per bin below")
    return figure_html(fig, f"calib-{run_name}", caption)


def class_section(rows: ClassRows | None, run_name: str) -> list[str]:
    if rows is None or len(rows.t_s) == 0:
        return []
    parts = [timeline_figure(rows, run_name)]
    labelled = np.isfinite(rows.p_los) & (rows.nlos_true >= 0)
    if labelled.any():
        parts.append(confusion_table(rows))
        parts.append(reliability_figure(rows, run_name))
    elif rows.has_pred:
        parts.append(f"<p>{html.escape(run_name)}: no true labels match the predictions; no confusion matrix or "
                     "calibration curve.</p>")
    return parts
