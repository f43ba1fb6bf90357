from __future__ import annotations

import base64
import hashlib
import io
import json
import re

import numpy as np
import pytest
from PIL import Image

from app import installed_version
from app.cli import main
from app.report import LOOP_CLOSED_M, build_report, load_run
from app.report.classes import calibration, confusion_counts, rows_of_run
from app.report.static import bias_figure
from calib.errors import InputError
from calib.io.site import Site, write_site
from calib.io.trajectory import Trajectory, write_trajectory
from calib.io.uwbcsv import read_measurements, write_uwb_csv
from calib.records.measurement import UwbTable

ANCHORS = {"A1": np.array([0.0, 0, 2]), "A2": np.array([8.0, 0, 2]), "A3": np.array([0.0, 8, 2])}
METHODS = (("raw+rls", 0.4), ("oluc+rls", 0.1), ("oluc+gtsam", 0.05))


def _labels(rng: np.random.Generator, n: int = 300) -> UwbTable:
    true = rng.uniform(1, 9, n)
    nlos = rng.integers(0, 2, n)
    anchor = rng.choice(list(ANCHORS), n)
    bias = np.select([anchor == "A1", anchor == "A2"], [0.1, 0.2], 0.4) + 0.6 * nlos
    return UwbTable.from_arrays(t=np.sort(rng.uniform(0, 60, n)), anchor=anchor, range_m=true + bias,
                                true_range_m=true, nlos=nlos)


def _run_dir(tmp_path, *, closed: bool = False, name: str = "walk", corrected: bool = True):
    """A demo-like run: truth, site, estimates/, baselines/, labels.uwb.csv and corrected.uwb.csv (p_los)."""
    rng = np.random.default_rng(0)
    run = tmp_path / name
    t = np.linspace(0, 60, 601)
    # 6 rad of a circle (open: start and end 1.4 m apart) or a full turn (closed).
    w = 2 * np.pi / 60 if closed else 0.1
    truth = np.column_stack([5 * np.cos(w * t), 5 * np.sin(w * t), np.full_like(t, 1.0)])
    write_trajectory(Trajectory(t, truth), run / "truth.csv")
    write_site(Site(ANCHORS, eval_window_s=(5.0, 55.0)), run / "site.toml")
    for method, noise in METHODS:
        write_trajectory(Trajectory(t, truth + rng.normal(0, noise, truth.shape)), run / "estimates" / f"{method}.csv")
    write_trajectory(Trajectory(t, truth + 0.3), run / "baselines" / "LS.csv")
    labels = _labels(rng)
    write_uwb_csv(labels, run / "labels.uwb.csv")
    if corrected:
        # A classifier right 80 % of the time, confident either way.
        right = rng.uniform(size=len(labels)) < 0.8
        p = np.where((labels.nlos == 0) == right, 0.9, 0.1)
        keep = {k: v for k, v in labels.columns.items() if k not in ("true_range_m", "nlos")}
        write_uwb_csv(UwbTable(keep, extra={"p_los": np.array([f"{v:g}" for v in p], dtype=object)}),
                      run / "corrected.uwb.csv")
    return run


def _images(doc: str) -> list[Image.Image]:
    found = re.findall(r'<img alt="[^"]*" src="data:image/png;base64,([A-Za-z0-9+/=]+)"', doc)
    return [Image.open(io.BytesIO(base64.b64decode(m))) for m in found]


def _plotly_figures(doc: str) -> list[dict]:
    """The figure specs plotly.py writes: Plotly.newPlot("id", data, layout, config)."""
    figs = []
    for m in re.finditer(r'Plotly\.newPlot\(\s*"([^"]+)",\s*(\[.*?\]),\s*(\{.*?\}),\s*\{"displaylogo"', doc, re.S):
        figs.append({"id": m.group(1), "data": json.loads(m.group(2)), "layout": json.loads(m.group(3))})
    return figs


def _captions(doc: str) -> list[str]:
    return re.findall(r"<figcaption>(.*?)</figcaption>", doc, re.S)


def test_run_report_scores_methods_and_embeds_figures(tmp_path):
    run = _run_dir(tmp_path)
    out = tmp_path / "r" / "report.html"
    runs = build_report([run], out)
    doc = out.read_text()
    methods = {m.name: m for m in runs[0].methods}
    assert set(methods) == {"raw+rls", "oluc+rls", "oluc+gtsam", "authors LS"}
    assert methods["oluc+gtsam"].rmse_2d_m < methods["oluc+rls"].rmse_2d_m < methods["raw+rls"].rmse_2d_m
    # Reduction of mean 2-D error is against raw with the same estimator: oluc+rls vs raw+rls.
    expected = 1 - methods["oluc+rls"].mean_2d_m / methods["raw+rls"].mean_2d_m
    assert methods["oluc+rls"].mean_2d_reduction == pytest.approx(expected)
    assert methods["authors LS"].mean_2d_reduction is None
    assert "reduction of mean 2-D error vs raw ranges, same estimator" in doc and "bias reduction" not in doc
    imgs = _images(doc)
    assert len(imgs) == 2  # per-anchor bias, class timeline
    for im in imgs:
        assert np.asarray(im.convert("L")).std() > 5
    assert [f["id"] for f in _plotly_figures(doc)] == ["traj-walk", "err-walk", "calib-walk"]
    assert not re.search(r"<script[^>]+src=", doc)  # plotly.js inline, nothing fetched
    assert len(list((tmp_path / "r" / "report_tum").glob("*.tum"))) == 4


def test_method_selector_lists_every_method_and_marks_start_and_end(tmp_path):
    out = tmp_path / "report.html"
    build_report([_run_dir(tmp_path)], out)
    traj, err, _ = _plotly_figures(out.read_text())
    names = ["oluc+gtsam", "oluc+rls", "raw+rls", "authors LS"]
    for fig in (traj, err):
        buttons = fig["layout"]["updatemenus"][0]["buttons"]
        assert [b["label"] for b in buttons] == ["all methods", *names]
        # Picking one method shows its traces and the truth/anchors, hides the other methods'.
        visible = buttons[1]["args"][0]["visible"]
        shown = {fig["data"][i].get("legendgroup", fig["data"][i].get("name")) for i, v in enumerate(visible) if v}
        assert "oluc+gtsam" in shown and not shown & {"oluc+rls", "raw+rls", "authors LS"}
    ends = [d for d in traj["data"] if d.get("text") == ["start", "end"]]
    assert len(ends) == 1 + len(names)  # the truth's and each method's


def test_trajectory_files_are_scored_against_the_run_they_lie_in(tmp_path):
    run = _run_dir(tmp_path)
    out = tmp_path / "t.html"
    runs = build_report([run / "estimates" / "oluc+rls.csv", run / "baselines" / "LS.csv"], out)
    assert len(runs) == 1 and runs[0].name == "walk"
    from_dir = {m.name: m for m in load_run(run).methods}
    for m in runs[0].methods:
        assert m.rmse_2d_m == pytest.approx(from_dir[m.name].rmse_2d_m)
    assert {m.name for m in runs[0].methods} == {"oluc+rls", "authors LS"}


def test_a_trajectory_file_outside_a_run_is_scored_against_truth_given(tmp_path, capsys):
    run = _run_dir(tmp_path)
    mine = tmp_path / "elsewhere" / "mine.csv"
    mine.parent.mkdir()
    mine.write_bytes((run / "estimates" / "oluc+gtsam.csv").read_bytes())
    out = tmp_path / "o" / "mine.html"
    assert main(["report", str(mine), "--truth", str(run / "truth.csv"), "--site", str(run / "site.toml"),
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"report written to {out}" in printed
    assert f"TUM copies of its 1 trajectories written to {tmp_path / 'o' / 'mine_tum'}/" in printed
    assert (tmp_path / "o" / "mine_tum" / "truth__mine.tum").exists()
    expected = {m.name: m for m in load_run(run).methods}["oluc+gtsam"].rmse_2d_m
    assert f"<td>{expected:.3f}</td>" in out.read_text()


def test_a_csv_that_is_neither_is_refused_naming_its_header(tmp_path):
    p = tmp_path / "odd.csv"
    p.write_text("time,east,north\n1,2,3\n")
    with pytest.raises(InputError, match=r"odd.csv:1: neither a trajectory CSV \(header t,x,y,z\)"):
        build_report([p], tmp_path / "o.html")


def test_a_run_without_estimates_names_the_layout(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="estimates/\\*.csv or baselines/\\*.csv"):
        build_report([tmp_path / "empty"], tmp_path / "o.html")


def test_help_says_the_input_layout_and_what_is_written(capsys):
    with pytest.raises(SystemExit):
        main(["report", "--help"])
    text = capsys.readouterr().out
    for needle in ("RUN/estimates/", "RUN/baselines/", "RUN/truth.csv", "trajectory CSV (t,x,y,z)", "--truth",
                   "<OUT stem>_tum/", f"within {LOOP_CLOSED_M} m", "examples:", "(default: off)"):
        assert needle in text, needle


def test_loop_closure_only_where_truth_closes_or_with_loop(tmp_path):
    open_run = load_run(_run_dir(tmp_path, name="open"))
    closed_run = load_run(_run_dir(tmp_path, name="closed", closed=True))
    forced = load_run(tmp_path / "open", loop=True)
    assert all(m.loop_closure_m is None and m.truth_gap_m > LOOP_CLOSED_M for m in open_run.methods)
    assert all(m.loop_closure_m is not None and m.truth_gap_m <= LOOP_CLOSED_M for m in closed_run.methods)
    assert all(m.loop_closure_m is not None for m in forced.methods)
    out = tmp_path / "loops.html"
    build_report([tmp_path / "open", tmp_path / "closed"], out)
    doc = out.read_text()
    summary = doc.split("Loop-closure error (m)")[1].split("</table>")[0]
    assert "closed" in summary and ">open<" not in summary
    assert "not a loop" in doc and "does not return to its start" in doc


def test_trajectory_without_truth_gets_loop_closure_only_with_loop(tmp_path):
    t = np.linspace(0, 10, 11)
    p = tmp_path / "lone" / "est.csv"
    write_trajectory(Trajectory(t, np.column_stack([np.sin(t), np.cos(t), t * 0])), p)
    plain = build_report([p], tmp_path / "a.html")[0].methods[0]
    looped = build_report([p], tmp_path / "b.html", loop=True)[0].methods[0]
    assert plain.loop_closure_m is None and plain.rmse_2d_m is None
    assert looped.loop_closure_m == pytest.approx(np.hypot(np.sin(10), np.cos(10) - 1))


def test_predicted_class_is_joined_to_the_true_class(tmp_path):
    run = _run_dir(tmp_path)
    rows = rows_of_run(read_measurements(run / "corrected.uwb.csv"), read_measurements(run / "labels.uwb.csv"))
    labels = read_measurements(run / "labels.uwb.csv")
    assert np.array_equal(rows.nlos_true, labels.nlos)
    acc = np.mean((rows.p_los < 0.5) == (rows.nlos_true == 1))
    assert 0.7 < acc < 0.9


def test_confusion_counts_and_calibration_error():
    y = np.array([0] * 6 + [1] * 4)
    p = np.array([0.9] * 5 + [0.2] + [0.8] * 2 + [0.1] * 2)
    assert confusion_counts(p, y).tolist() == [[5, 1], [2, 2]]
    # Every prediction 0.95 while half are truly LoS: ECE = |0.5 - 0.95|.
    assert calibration(np.full(100, 0.95), np.repeat([0, 1], 50)).ece == pytest.approx(0.45)
    # A calibrated forecaster: 75 % LoS at p = 0.75, 25 % at p = 0.25.
    y2 = np.array([0, 0, 0, 1, 0, 1, 1, 1])
    assert calibration(np.repeat([0.75, 0.25], 4), y2).ece == pytest.approx(0.0)


def test_a_collapsed_classifier_shows_in_the_confusion_matrix(tmp_path):
    run = _run_dir(tmp_path, corrected=False)
    labels = read_measurements(run / "labels.uwb.csv")
    keep = {k: v for k, v in labels.columns.items() if k not in ("true_range_m", "nlos")}
    write_uwb_csv(UwbTable(keep, extra={"p_los": np.full(len(labels), "0.97", dtype=object)}),
                  run / "corrected.uwb.csv")
    out = tmp_path / "c.html"
    build_report([run], out)
    doc = out.read_text()
    n_nlos = int((labels.nlos == 1).sum())
    assert f"<tr><td>true NLoS</td><td>{n_nlos} (100.0 %)</td><td>0 (0.0 %)</td></tr>" in doc
    assert f"ECE = {abs(np.mean(labels.nlos == 0) - 0.97):.3f}" in doc  # one bin: |LoS fraction - 0.97|
    assert any("predicted p(LoS)" in c and "true class" in c for c in _captions(doc))


def test_bias_against_distance_is_drawn_per_anchor_at_the_bias_scale(tmp_path):
    rng = np.random.default_rng(3)
    t = _labels(rng, 600)
    los = t.select(np.flatnonzero(t.nlos == 0))
    doc = bias_figure(los, "lab")
    assert "one panel per anchor" in doc
    lo, hi = map(float, re.search(r"\((-?[\d.]+) to (-?[\d.]+) m\)", doc).groups())
    assert 0.05 <= lo <= 0.15 and 0.35 <= hi <= 0.45  # the 0.1-0.4 m biases fill the axis, not 0-14 m
    im = _images(doc)[0]
    assert im.size[0] > 3 * 200  # three panels side by side


def test_provenance_records_version_date_commands_and_hashes(tmp_path):
    run = _run_dir(tmp_path)
    model = tmp_path / "oluc.json"
    model.write_text('{"kind": "test model"}')
    cmds = tmp_path / "commands.txt"
    cmds.write_text("oluc simulate venue-line --out x\noluc localize x/uwb.log --site x/site.toml --out y\n")
    out = tmp_path / "p.html"
    assert main(["report", str(run), "--out", str(out), "--model", str(model), "--commands", str(cmds)]) == 0
    prov = out.read_text().split('id="provenance"')[1]
    assert f"oluc {installed_version()}" in prov
    assert hashlib.sha256(model.read_bytes()).hexdigest() in prov
    assert hashlib.sha256((run / "estimates" / "oluc+rls.csv").read_bytes()).hexdigest() in prov
    assert re.search(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d UTC", prov)
    assert f"oluc report {run} --out {out} --commands {cmds} --model {model}" in prov
    assert "oluc localize x/uwb.log" in prov


def test_dataset_report_draws_the_paper_views_with_captions(tmp_path):
    rng = np.random.default_rng(1)
    n = 500
    true = rng.uniform(1, 10, n)
    nlos = rng.integers(0, 2, n)
    rss = rng.normal(-85, 3, n)
    p = tmp_path / "lab.uwb.csv"
    write_uwb_csv(UwbTable.from_arrays(anchor=["A"] * n, range_m=true + 0.1 + 0.5 * nlos, true_range_m=true,
                                       nlos=nlos, rss_dbm=rss, fppl_dbm=rss - 2 - 8 * nlos), p)
    out = tmp_path / "data.html"
    assert main(["report", str(p), "--out", str(out)]) == 0
    doc = out.read_text()
    assert "Fig. 2)" in doc and "Fig. 4)" in doc and "Fig. 5)" in doc and "view" not in doc
    assert len(_images(doc)) == 4  # raw vs true, bias per anchor, PM, range/FPPL/RSS
    assert all(len(c) > 60 for c in _captions(doc))
    assert "Plotly" not in doc  # no interactive figure, no 4.8 MB of plotly.js


def test_unlabelled_file_is_refused(tmp_path):
    p = tmp_path / "x.uwb.csv"
    write_uwb_csv(UwbTable.from_arrays(anchor=["A"], range_m=[1.0]), p)
    with pytest.raises(InputError, match="labelled"):
        build_report([p], tmp_path / "o.html")


_PROBE = (
    "<script>window.addEventListener('load',()=>setTimeout(()=>{const b=document.body;"
    "b.setAttribute('data-decoded',[...document.images].filter(i=>i.complete&&i.naturalWidth>100).length+'/'+"
    "document.images.length);"
    "b.setAttribute('data-plots',document.querySelectorAll('.js-plotly-plot .main-svg').length>0?"
    "document.querySelectorAll('.js-plotly-plot').length:0);"
    "b.setAttribute('data-menus',document.querySelectorAll('.updatemenu-container').length);"
    "b.setAttribute('data-traces',document.querySelectorAll('.js-plotly-plot .scatterlayer .trace').length);"
    "b.setAttribute('data-tables',document.querySelectorAll('table').length);"
    "b.setAttribute('data-text',JSON.stringify(['Provenance','Confusion matrix','reduction of mean 2-D error',"
    "'not a loop'].filter(s=>b.innerText.includes(s))));},500));</script></body>"
)


@pytest.mark.slow
def test_report_renders_in_headless_chromium(tmp_path):
    import subprocess

    from browser_support import chromium_cmd

    out = tmp_path / "report.html"
    build_report([_run_dir(tmp_path)], out)
    probe = tmp_path / "probe.html"
    probe.write_text(out.read_text().replace("</body>", _PROBE))
    dom = subprocess.run(chromium_cmd(tmp_path / "p1", "--virtual-time-budget=5000", "--dump-dom", probe.as_uri()),
                         capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    body = re.search(r"<body([^>]*)>", dom.stdout).group(1)
    attrs = dict(re.findall(r'data-([a-z]+)="([^"]*)"', body))
    assert attrs["decoded"] == "2/2"
    assert attrs["plots"] == "3" and attrs["menus"] == "2"  # trajectories and errors with selectors; calibration
    # Trajectories: truth + its ends + 4 methods x (line, ends) + anchors; errors: 4 x (time, CDF); calibration:
    # the diagonal and the curve.
    assert int(attrs["traces"]) == 2 + 8 + 1 + 8 + 2
    assert attrs["tables"] == "2"  # methods, confusion matrix
    assert json.loads(attrs["text"].replace("&quot;", '"')) == ["Provenance", "Confusion matrix",
                                                               "reduction of mean 2-D error", "not a loop"]
