"""Interactive figures (plotly): trajectories and errors with a method selector, plotly.js embedded once per page so
the report opens offline."""

from __future__ import annotations

import html
import re

import numpy as np
import plotly.graph_objects as go
import plotly.io as pio
from plotly.offline import get_plotlyjs
from plotly.subplots import make_subplots

from app.report.inputs import MethodResult, RunResult

MAX_TRACE_POINTS = 2000
PLOTLY_CALL = "Plotly.newPlot("  # what every interactive figure's script calls
TRUTH_COLOUR = "#222222"
PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22",
           "#17becf")


def plotly_script() -> str:
    """plotly.js itself, inline: no CDN, nothing fetched when the report is opened."""
    return f"<script>{get_plotlyjs()}</script>"


def _stride(n: int) -> slice:
    return slice(None, None, max(1, -(-n // MAX_TRACE_POINTS)))


def _colour(i: int) -> str:
    return PALETTE[i % len(PALETTE)]


def _selector(names: list[str], owners: list[str | None]) -> list[dict]:
    """A drop-down: all methods, or one at a time; traces owned by no method (truth, anchors) stay shown."""
    buttons = [dict(label="all methods", method="restyle", args=[{"visible": [True] * len(owners)}])]
    for n in names:
        buttons.append(dict(label=n, method="restyle", args=[{"visible": [o is None or o == n for o in owners]}]))
    return [dict(buttons=buttons, direction="down", x=0, xanchor="left", y=1.12, yanchor="top", showactive=True)]


def figure_html(fig: go.Figure, name: str, caption: str) -> str:
    """A figure's div and script (plotly.js itself is in the page's head, once) with its caption."""
    body = pio.to_html(fig, full_html=False, include_plotlyjs=False, div_id=re.sub(r"[^A-Za-z0-9_-]", "_", name),
                       config={"displaylogo": False, "responsive": True})
    return f'<figure class="interactive">{body}<figcaption>{html.escape(caption)}</figcaption></figure>'


def _ends(m: MethodResult, colour: str) -> go.Scatter:
    p = m.traj.p_site[[0, -1]]
    return go.Scatter(x=p[:, 0], y=p[:, 1], mode="markers", legendgroup=m.name, showlegend=False,
                      marker=dict(symbol=["circle", "square"], size=10, color=colour, line=dict(width=1, color="black")),
                      text=["start", "end"], hovertemplate=f"{m.name} %{{text}}<extra></extra>")


def trajectory_figure(run: RunResult) -> str:
    fig = go.Figure()
    owners: list[str | None] = []  # the method each trace belongs to; None for truth, anchors
    if run.truth is not None:
        p = run.truth.p_site[_stride(len(run.truth))]
        fig.add_scatter(x=p[:, 0], y=p[:, 1], mode="lines", name="truth", line=dict(color=TRUTH_COLOUR, width=3))
        ends = run.truth.p_site[[0, -1]]
        fig.add_scatter(x=ends[:, 0], y=ends[:, 1], mode="markers", name="truth start / end", text=["start", "end"],
                        marker=dict(symbol=["circle-open", "square-open"], size=14, color=TRUTH_COLOUR))
        owners += [None, None]
    for i, m in enumerate(run.methods):
        p = m.traj.p_site[_stride(len(m.traj))]
        fig.add_scatter(x=p[:, 0], y=p[:, 1], mode="lines", name=m.name, legendgroup=m.name,
                        line=dict(color=_colour(i), width=1.2))
        fig.add_trace(_ends(m, _colour(i)))
        owners += [m.name, m.name]
    if run.site is not None:
        pa = run.site.p_anchors_site()
        fig.add_scatter(x=pa[:, 0], y=pa[:, 1], mode="markers+text", name="anchors", text=list(run.site.anchors),
                        textposition="top center", marker=dict(symbol="triangle-up", size=12, color="red"))
        owners.append(None)
    fig.update_layout(height=620, margin=dict(t=70), updatemenus=_selector([m.name for m in run.methods], owners),
                      xaxis_title="x (m, site frame)", yaxis_title="y (m, site frame)",
                      yaxis=dict(scaleanchor="x", scaleratio=1), legend=dict(font=dict(size=10)))
    caption = (f"{run.name}: estimated trajectories (x-y, site frame) of {len(run.methods)} methods over the truth "
               "(thick black); circle = start, square = end of each; red triangles: anchors. Pick one method in the "
               "drop-down, or click legend entries to hide or show them")
    return figure_html(fig, f"traj-{run.name}", caption)


def error_figure(run: RunResult) -> str | None:
    """2-D error against time and its CDF, one colour per method, shared selector."""
    scored = [m for m in run.methods if len(m.err_2d_m)]
    if not scored:
        return None
    fig = make_subplots(rows=1, cols=2, column_widths=[0.62, 0.38], horizontal_spacing=0.08,
                        subplot_titles=("2-D error against time", "CDF of 2-D error"))
    owners = []
    for i, m in _with_colour(scored, run):
        s = _stride(len(m.err_2d_m))
        fig.add_scatter(x=m.t_err_s[s], y=m.err_2d_m[s], mode="lines", name=m.name, legendgroup=m.name,
                        line=dict(color=_colour(i), width=1), row=1, col=1)
        e = np.sort(m.err_2d_m)[s]
        fig.add_scatter(x=e, y=np.linspace(0, 1, len(e)), mode="lines", name=m.name, legendgroup=m.name,
                        showlegend=False, line=dict(color=_colour(i), width=1.5), row=1, col=2)
        owners += [m.name, m.name]
    fig.update_layout(height=430, margin=dict(t=80), updatemenus=_selector([m.name for m in scored], owners))
    fig.update_xaxes(title_text="t (s, host clock)", row=1, col=1)
    fig.update_yaxes(title_text="2-D error (m)", row=1, col=1)
    fig.update_xaxes(title_text="2-D error (m)", row=1, col=2)
    fig.update_yaxes(title_text="fraction of estimates", row=1, col=2)
    caption = (f"{run.name}: horizontal (2-D) position error of each method against time inside the evaluation "
               "window (left) and its cumulative distribution (right; further left is better)")
    return figure_html(fig, f"err-{run.name}", caption)


def _with_colour(scored: list[MethodResult], run: RunResult):
    """Each scored method with its colour index in the run (colours match the trajectory figure)."""
    index = {m.name: i for i, m in enumerate(run.methods)}
    return [(index[m.name], m) for m in scored]
