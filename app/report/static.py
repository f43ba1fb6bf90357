"""Figures embedded as PNG (matplotlib) and the page's style."""

from __future__ import annotations

import base64
import html
import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from calib.records.measurement import UwbTable  # noqa: E402

__all__ = ["CSS", "bias_figure", "fig_to_img", "plt"]

CSS = (
    "body{font-family:sans-serif;max-width:1200px;margin:2em auto;color:#222}"
    "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:4px 8px;text-align:right}"
    "td:first-child,th:first-child{text-align:left}figure{margin:1em 0}img{max-width:100%}"
    "figcaption{font-size:90%;color:#444}caption{text-align:left;font-size:90%;color:#444;padding:2px 0;white-space:nowrap}"
    "dl.provenance dt{font-weight:bold}dl.provenance dd{font-family:monospace;white-space:pre-wrap}"
)

MAX_BIAS_ANCHORS = 16
BIAS_BIN_M = 0.5


def fig_to_img(fig: plt.Figure, caption: str) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    cap = html.escape(caption)
    return f'<figure><img alt="{cap}" src="data:image/png;base64,{data}"><figcaption>{cap}</figcaption></figure>'


def _binned_median(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if len(x) == 0:
        return np.zeros(0), np.zeros(0)
    b = np.floor(x / BIAS_BIN_M).astype(np.int64)
    centres, medians = [], []
    for k in np.unique(b):
        sel = b == k
        if sel.sum() >= 5:
            centres.append((k + 0.5) * BIAS_BIN_M)
            medians.append(float(np.median(y[sel])))
    return np.array(centres), np.array(medians)


def bias_figure(t: UwbTable, title: str) -> str | None:
    """Per anchor, raw range minus true range against true range, LoS and NLoS, with the LoS median per 0.5 m."""
    ok = np.isfinite(t.true_range_m)
    if not ok.any():
        return None
    t = t.select(np.flatnonzero(ok))
    anchors = sorted(set(t.anchor.tolist()))[:MAX_BIAS_ANCHORS]
    bias = t.bias_m
    # The y-range follows the bulk of the biases, not the NLoS tail, so a 0.1 m LoS bias stays visible.
    lo, hi = np.percentile(bias, [1, 99])
    pad = 0.1 * max(hi - lo, 0.05)
    cols = min(4, len(anchors))
    rows = -(-len(anchors) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), sharex=True, sharey=True, squeeze=False)
    for ax, a in zip(axes.flat, anchors):
        sel = t.anchor == a
        los, nlos = sel & (t.nlos == 0), sel & (t.nlos == 1)
        ax.scatter(t.true_range_m[los], bias[los], s=1.5, c="tab:green", alpha=0.5, label="LoS")
        ax.scatter(t.true_range_m[nlos], bias[nlos], s=1.5, c="tab:red", alpha=0.5, label="NLoS")
        cx, med = _binned_median(t.true_range_m[los], bias[los])
        ax.plot(cx, med, "k-", lw=1.2, label="LoS median")
        ax.axhline(0, color="0.4", lw=0.6)
        ax.set_title(f"anchor {a}", fontsize=9)
    for ax in axes.flat[len(anchors):]:
        ax.set_visible(False)
    axes[0, 0].set_ylim(lo - pad, hi + pad)
    axes[0, 0].legend(fontsize=6, markerscale=4)
    for ax in axes[-1]:
        ax.set_xlabel("true range (m)")
    for ax in axes[:, 0]:
        ax.set_ylabel("bias = range_m - true (m)")
    shown = "" if len(set(t.anchor.tolist())) <= MAX_BIAS_ANCHORS else f" (first {MAX_BIAS_ANCHORS} anchors)"
    caption = (f"{title}: ranging bias (raw range minus true range) against true distance, one panel per anchor{shown}"
               f"; black: LoS median per {BIAS_BIN_M:g} m; y-axis spans the 1st-99th percentile of the bias "
               f"({lo:.2f} to {hi:.2f} m)")
    return fig_to_img(fig, caption)
