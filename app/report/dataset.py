"""A labelled UWB CSV drawn as the paper draws its data (Figs. 2, 4, 5) and per anchor."""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from app.report.classes import class_section, rows_of_table
from app.report.static import bias_figure, fig_to_img, plt
from calib.errors import InputError
from calib.records.measurement import UwbTable

PM_THRESHOLD_DB = 6.0
MAX_SCATTER_POINTS = 20_000


def _subsample(n: int, rng: np.random.Generator) -> np.ndarray:
    return np.sort(rng.choice(n, MAX_SCATTER_POINTS, replace=False)) if n > MAX_SCATTER_POINTS else np.arange(n)


def _raw_vs_true(t: UwbTable, name: str) -> str:
    los, nlos = t.nlos == 0, t.nlos == 1
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.scatter(t.true_range_m[los], t.range_m[los], s=2, c="tab:green", label="LoS")
    ax.scatter(t.true_range_m[nlos], t.range_m[nlos], s=2, c="tab:red", label="NLoS")
    lim = [0, float(np.nanmax(t.true_range_m)) * 1.05]
    ax.plot(lim, lim, "r--", label="ideal (raw = true)")
    ax.set_xlabel("true range (m)")
    ax.set_ylabel("raw range (m)")
    ax.legend()
    return fig_to_img(fig, f"{name}: raw range against true range, LoS green and NLoS red, the dashed line where they "
                           "would be equal (the paper's Fig. 2); the bias itself is drawn per anchor below")


def _pm_figures(t: UwbTable, name: str) -> list[str]:
    los, nlos = t.nlos == 0, t.nlos == 1
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.scatter(t.true_range_m[los], t.pm_db[los], s=2, c="tab:green", label="LoS")
    ax.scatter(t.true_range_m[nlos], t.pm_db[nlos], s=2, c="tab:red", label="NLoS")
    ax.axhline(PM_THRESHOLD_DB, color="r", ls="--", label=f"{PM_THRESHOLD_DB:g} dB threshold")
    ax.set_xlabel("true range (m)")
    ax.set_ylabel("PM = RSS - FPPL (dB)")
    ax.legend()
    pm = fig_to_img(fig, f"{name}: power difference PM = RSS - FPPL against true range per class, with the fixed "
                         f"{PM_THRESHOLD_DB:g} dB rule (NLoS above it) that the PM-threshold baseline uses (the paper's "
                         "Fig. 4)")
    fig = plt.figure(figsize=(7, 6))
    ax3 = fig.add_subplot(projection="3d")
    for mask, c, lab in ((los, "tab:green", "LoS"), (nlos, "tab:red", "NLoS")):
        ax3.scatter(t.range_m[mask], t.fppl_dbm[mask], t.rss_dbm[mask], s=2, c=c, label=lab)
    ax3.set_xlabel("raw range (m)")
    ax3.set_ylabel("FPPL (dBm)")
    ax3.set_zlabel("RSS (dBm)")
    ax3.legend()
    cube = fig_to_img(fig, f"{name}: the cascade's three inputs, raw range, first-path power FPPL and received power "
                           "RSS, per class (the paper's Fig. 5)")
    return [pm, cube]


def dataset_section(path: Path, table: UwbTable) -> str:
    if not np.isfinite(table.true_range_m).any():
        raise InputError("neither a run directory nor a labelled UWB CSV (no true_range_m)", path=path)
    t = table.select(_subsample(len(table), np.random.default_rng(0)))
    name = html.escape(path.name)
    parts = [f"<h2>Data set {name}</h2>", f"<p>{len(table)} measurements; LoS {(table.nlos == 0).sum()}, NLoS "
             f"{(table.nlos == 1).sum()}; figures draw {len(t)} of them</p>", _raw_vs_true(t, path.name)]
    bias = bias_figure(t, path.name)
    if bias:
        parts.append(bias)
    if t.has("pm_db") and np.isfinite(t.pm_db).any():
        parts += _pm_figures(t, path.name)
    if "p_los" in table.extra:
        parts += class_section(rows_of_table(table, path.name), path.name)
    return "\n".join(parts)
