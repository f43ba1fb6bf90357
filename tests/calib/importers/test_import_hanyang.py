"""``oluc import hanyang``: cleaned static files as labelled CSVs, walks as run directories scored like the authors."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from refusal_support import edit_line, refusal

from app.cli import main
from calib.errors import InputError
from calib.importers import hanyang
from calib.io.site import read_site
from calib.io.trajectory import read_trajectory
from calib.io.uwbcsv import read_uwb_csv
from calib.records.measurement import UwbTable

RUNS = ("los_A_case1", "los_A_case2", "los_B_case3", "nlos_A_case1", "nlos_A_case2", "nlos_B_case3")


@pytest.fixture(scope="session")
def imported(hanyang_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """The full import as a user runs it, once: (output folder, the --json report)."""
    out = tmp_path_factory.mktemp("hanyang")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["import", "hanyang", str(hanyang_dir), "--out", str(out), "--json"]) == 0
    return out, json.loads(buf.getvalue())


def _source_run(hanyang_dir: Path, name: str) -> Path:
    cls, traj, case = re.fullmatch(r"(los|nlos)_([AB])_case(\d+)", name).groups()
    return hanyang_dir / "Dynamic_measurements" / cls.upper() / f"Trajectory_{traj}" / f"Case_{case}"


# ---- static ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def static(imported: tuple[Path, dict]) -> dict[str, UwbTable]:
    """The two static CSVs, read back with the project's own reader."""
    out, _ = imported
    return {c: read_uwb_csv(out / f"static_{c}.uwb.csv") for c in ("los", "nlos")}


def test_static_rows_after_cleaning(imported: tuple[Path, dict], static: dict[str, UwbTable]) -> None:
    _, report = imported
    los, nlos = static["los"], static["nlos"]
    assert (len(los), len(nlos)) == (34414, 32690)
    assert report["rows"]["static_los.uwb.csv"] == 34414 and report["rows"]["static_nlos.uwb.csv"] == 32690
    assert np.all(los.nlos == 0) and np.all(nlos.nlos == 1)
    # 767 files, 15 without a data row (14 header-only, one whose only row is empty): 752 groups
    assert len(set(los.group.tolist()) | set(nlos.group.tolist())) == 752
    assert set(los.get("prf_mhz").tolist()) == {64.0} and set(los.extra["channel"].tolist()) == {"5"}
    for t in (los, nlos):
        assert np.all(np.isfinite(t.range_m)) and np.all(np.isfinite(t.rss_dbm)) and np.all(np.isfinite(t.fppl_dbm))


def test_static_dropped_lines_by_reason(hanyang_dir: Path, imported: tuple[Path, dict]) -> None:
    _, report = imported
    dropped = report["dropped"]
    assert dropped[hanyang.FOOTER] == 748 * 6
    assert dropped[hanyang.HEADER_ONLY] == 14
    assert dropped[hanyang.NUL_LINE] == 1
    assert dropped[hanyang.BLANK] == 1
    assert dropped[hanyang.NEG_INF] == 1
    # every line below a header is either a kept row or counted: nothing vanishes silently
    n_lines = 0
    for path in hanyang.static_files(hanyang_dir):
        lines = path.read_bytes().split(b"\n")
        n_lines += len(lines) - 1 - (lines[-1] == b"")
    line_reasons = (hanyang.FOOTER, hanyang.NUL_LINE, hanyang.BLANK, hanyang.NEG_INF)
    assert n_lines == 67104 + sum(dropped[r] for r in line_reasons)


def test_static_truth_from_folder_and_file_names(static: dict[str, UwbTable]) -> None:
    for cls, table in static.items():
        groups = sorted(set(table.group.tolist()))
        assert all(g.startswith(f"{cls.upper()}/height_") for g in groups)
        for g in groups[::50]:
            m = re.fullmatch(r"N?LOS/height_([\d.]+)cm/([\d.]+)m", g)
            h, d = float(m.group(1)) / 100, float(m.group(2))
            rows = table.group == g
            np.testing.assert_allclose(table.true_range_m[rows], math.sqrt(d * d + (h - 1.0) ** 2))
            assert len(set(table.anchor[rows].tolist())) == 1
    # the data README's raw bias: LoS 0.236 m, NLoS 0.275 m
    assert float(np.sqrt(np.mean(static["los"].bias_m ** 2))) == pytest.approx(0.236, abs=0.002)
    assert float(np.sqrt(np.mean(static["nlos"].bias_m ** 2))) == pytest.approx(0.275, abs=0.002)


def test_static_clock_is_the_loggers(hanyang_dir: Path, static: dict[str, UwbTable]) -> None:
    los = static["los"]
    assert np.all(np.diff(los.t_s) >= 0)
    src = hanyang_dir / "Static_measurements/LOS/height_100.0cm/10m.csv"
    with open(src, newline="") as fh:
        first = next(csv.DictReader(fh))
    rows = los.group == "LOS/height_100.0cm/10m"
    assert los.t_s[rows][0] == float(first["timestamp"])
    assert los.range_m[rows][0] == float(first["Distance"])


# ---- dynamic -----------------------------------------------------------------------------------------------


def test_all_six_runs_import(imported: tuple[Path, dict]) -> None:
    out, report = imported
    assert sorted(p.name for p in (out / "dynamic").iterdir()) == sorted(RUNS)
    for name in RUNS:
        d = out / "dynamic" / name
        uwb = read_uwb_csv(d / "uwb.csv")
        assert len(uwb) == report["rows"][f"dynamic/{name}/uwb.csv"] > 5000
        assert np.all(np.diff(uwb.t_s) >= 0)
        site = read_site(d / "site.toml")
        assert sorted(site.anchors) == sorted(set(uwb.anchor.tolist()))
        assert site.tag_height_m() == 1.0
        truth = read_trajectory(d / "truth.csv")
        w0, w1 = site.eval_window_s
        assert truth.t_s[0] <= w0 < w1 <= truth.t_s[-1]
        for b in ("LS", "ESKF"):
            assert len(read_trajectory(d / "baselines" / f"{b}.csv")) > 1000
        # one epoch for every stream: the earliest sample of the run is at 0 s
        firsts = [uwb.t_s[0], truth.t_s[0]]
        firsts += [read_trajectory(d / "baselines" / f"{b}.csv").t_s[0] for b in ("LS", "ESKF")]
        assert min(firsts) == 0.0


def test_run_keeps_the_sources_anchors_and_truth(hanyang_dir: Path, imported: tuple[Path, dict]) -> None:
    out, _ = imported
    name = "los_A_case2"  # the run whose truth has samples with |z| >= 0.5 m
    src = _source_run(hanyang_dir, name)
    site = read_site(out / "dynamic" / name / "site.toml")
    for path in src.glob("A*.csv"):
        with open(path, newline="") as fh:
            row = next(csv.DictReader(fh))
        np.testing.assert_array_equal(site.anchors[row["field.id"]], [float(row[f"field.{a}"]) for a in "xyz"])
    with open(src / "trajectory.csv", newline="") as fh:
        z = np.array([float(r["z"]) for r in csv.DictReader(fh)])
    truth = read_trajectory(out / "dynamic" / name / "truth.csv")
    assert len(truth) == int(np.sum(np.abs(z) < 0.5)) < len(z)
    np.testing.assert_allclose(truth.p_site[:, 2], z[np.abs(z) < 0.5] + 1.0)


def _rmsd(path: Path) -> dict[tuple[str, str], float]:
    """The authors' RMSD_results.txt, read here on its own: ``LS RMSE: 1.57 m`` / ``LS RMSE_2d: 1.03``."""
    out = {}
    for line in path.read_text().splitlines():
        if line.strip():
            key, value = line.split(":")
            method, metric = key.split()
            out[(method, "rmse_2d_m" if metric.endswith("_2d") else "rmse_3d_m")] = float(value.split()[0])
    return out


@pytest.mark.parametrize("name", RUNS)
def test_score_reproduces_the_authors_rmse(
    name: str, hanyang_dir: Path, imported: tuple[Path, dict], capsys: pytest.CaptureFixture[str]
) -> None:
    out, _ = imported
    d = out / "dynamic" / name
    ref = _rmsd(_source_run(hanyang_dir, name) / "RMSD_results.txt")
    assert len(ref) == 4
    for b in ("LS", "ESKF"):
        est = str(d / "baselines" / f"{b}.csv")
        assert main(["score", est, "--truth", str(d / "truth.csv"), "--site", str(d / "site.toml"), "--json"]) == 0
        got = json.loads(capsys.readouterr().out)
        for metric in ("rmse_2d_m", "rmse_3d_m"):
            assert got[metric] == pytest.approx(ref[(b, metric)], rel=0.01), (b, metric)


def test_read_rmsd_results_agrees(hanyang_dir: Path) -> None:
    src = _source_run(hanyang_dir, "nlos_B_case3")
    ref = _rmsd(src / "RMSD_results.txt")
    got = hanyang.read_rmsd_results(src / "RMSD_results.txt")
    assert {(m, k): v for m, d in got.items() for k, v in d.items()} == ref


# ---- cleaning rules and bad input on small files -------------------------------------------------------------

_HEADER = (
    "timestamp,Transmission #,Reception #,maxNoise,Distance,Channel,FirstPathAmp1,FirstPathAmp2,FirstPathAmp3,"
    "Max Growth CIR,Rx Preamble Count,Standard Noise,RSSI(dBm),RSSI_fp(dBm),rtd_init,rtd_resp,resp_rx_ts,"
    "poll_tx_ts,resp_tx_ts,poll_rx_ts,anchor_id"
)


def _row(t: float, *, dist: str = "10.03", cir: str = "6759", rssi: str = "-79.5", anchor: str = "12.0") -> str:
    return (f"{t},6642,6640,1236.0,{dist},5.0,14808.0,14198.0,9559.0,{cir},230.0,48.0,{rssi},-81.03,"
            f"72110257.0,72105904.0,-1,-1,-1,-1,{anchor}")


def _static(tmp_path: Path, lines: list[str], *, cls: str = "LOS", name: str = "10m.csv") -> Path:
    p = tmp_path / cls / "height_150.0cm" / name
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(("\n".join([_HEADER, *lines]) + "\n").encode("latin-1"))
    return p


def test_each_pitfall_is_cleaned_and_counted(tmp_path: Path) -> None:
    p = _static(tmp_path, [
        _row(1.0),
        "\x00" * 40,
        _row(2.0, cir="a Growth CIR: 2598"),
        ",,,,,,,,,,,,, ,,,,,,,",
        "",
        _row(3.0, rssi="-inf"),
        _row(4.0, anchor="1anchor_id: 12"),
        "Distance Mean,10.07", "Distance Std,0.02", "RSSI(dBm) Mean,-79.5", "RSSI(dBm) Std,0.3",
        "RSSI_fp(dBm) Mean,-80.7", "RSSI_fp(dBm) Std,0.2",
    ], cls="NLOS")
    table, cleaning = hanyang.read_hanyang_static(p)
    assert table.t_s.tolist() == [1.0, 2.0, 4.0]
    assert cleaning.dropped == {hanyang.NUL_LINE: 1, hanyang.BLANK: 2, hanyang.NEG_INF: 1, hanyang.FOOTER: 6}
    assert cleaning.spliced == {"Max Growth CIR": 1, "anchor_id": 1}
    assert np.isnan(table.get("cir_pwr")[1]) and table.get("cir_pwr")[0] == 6759.0
    assert table.anchor.tolist() == ["12"] * 3
    assert table.group.tolist() == ["NLOS/height_150.0cm/10m"] * 3 and np.all(table.nlos == 1)
    np.testing.assert_allclose(table.true_range_m, math.hypot(10.0, 0.5))


def test_header_only_file(tmp_path: Path) -> None:
    p = tmp_path / "LOS" / "height_50.0cm" / "52m.csv"
    p.parent.mkdir(parents=True)
    p.write_text(_HEADER + "\n")
    table, cleaning = hanyang.read_hanyang_static(p)
    assert len(table) == 0 and cleaning.dropped == {hanyang.HEADER_ONLY: 1}


@pytest.mark.parametrize(
    ("lines", "line", "column"),
    [
        ([_row(1.0), _row(2.0, dist="1O.2")], 3, "Distance"),
        ([_row(1.0), _row(2.0, rssi="nan")], 3, "RSSI(dBm)"),
        ([_row(1.0), _row(2.0, anchor="7.0")], 3, "anchor_id"),
        ([_row(2.0), _row(1.0)], 3, "timestamp"),
        ([_row(1.0), _row(2.0) + ",extra"], 3, None),
    ],
)
def test_bad_static_rows_name_file_line_column(tmp_path: Path, lines: list[str], line: int, column: str | None) -> None:
    p = _static(tmp_path, lines)
    with pytest.raises(InputError) as exc:
        hanyang.read_hanyang_static(p)
    assert (exc.value.path, exc.value.line, exc.value.column) == (str(p), line, column)


def test_static_missing_column_and_bad_name(tmp_path: Path) -> None:
    p = _static(tmp_path, [_row(1.0)])
    p.write_text(p.read_text().replace("RSSI_fp(dBm)", "RSSI_fp"))
    with pytest.raises(InputError) as exc:
        hanyang.read_hanyang_static(p)
    assert (exc.value.line, exc.value.column) == (1, "RSSI_fp(dBm)")
    with pytest.raises(InputError, match="height_"):
        hanyang.parse_static_path(tmp_path / "LOS" / "h150" / "10m.csv")


def _dynamic(tmp_path: Path) -> Path:
    """A tiny Trajectory_B run: two anchors, a straight walk through the window rule's gates."""
    run = tmp_path / "LOS" / "Trajectory_B" / "Case_9"
    run.mkdir(parents=True)
    t0 = 1_700_000_000_000_000_000
    for aid, pos in (("3", "2.0,0.5,1.9"), ("12", "0.0,0.5,0.5")):
        rows = [f"{t0 + k * 100_000_000 + 7},{t0 + k * 100_000_000},{aid},{pos},{5 + 0.1 * k},-80.0,-81.0"
                for k in range(30)]
        (run / f"A{aid}.csv").write_text(
            "%time,field.stamp,field.id,field.x,field.y,field.z,field.distanceFromTag,field.rssi,field.rssi_fp\n"
            + "\n".join(rows) + "\n")
    xs = np.linspace(0.0, 12.0, 30)
    truth = [f"{float(t0 + k * 100_000_000)!r},{x},-8.0,{0.9 if k == 5 else 0.01},0.0" for k, x in enumerate(xs)]
    (run / "trajectory.csv").write_text("timestamp,x,y,z,heading_degrees\n" + "\n".join(truth) + "\n")
    for b in ("LS", "ESKF"):
        est = [f"{t0 + k * 100_000_000 + 50_000_000},{x},-8.0,1.0" for k, x in enumerate(xs)]
        (run / f"{b}.csv").write_text("timestamp,x,y,z\n" + "\n".join(est) + "\n")
    return run


def test_small_run(tmp_path: Path) -> None:
    run = hanyang.read_hanyang_dynamic_run(_dynamic(tmp_path))
    assert run.name == "los_B_case9" and run.epoch_unix_ns == 1_700_000_000_000_000_000
    assert len(run.uwb) == 60 and run.uwb.t_s[0] == 7e-9 and np.all(np.diff(run.uwb.t_s) >= 0)
    assert run.truth_dropped == 1 and len(run.truth) == 29
    np.testing.assert_allclose(run.truth.p_site[:, 2], 1.01)
    # window: first x < 8.6 (the first sample) to the first after it with x > 8.6
    first_out = int(np.argmax(np.linspace(0.0, 12.0, 30) > 8.6))
    assert run.site.eval_window_s == (0.0, pytest.approx(first_out * 0.1))
    np.testing.assert_allclose(run.baselines["LS"].t_s[:2], [0.05, 0.15])


def test_dynamic_bad_input(tmp_path: Path) -> None:
    run = _dynamic(tmp_path)
    a3 = run / "A3.csv"
    good = a3.read_text()
    edit_line(a3, 5, ",2.0,0.5,1.9,", ",2.5,0.5,1.9,")
    assert refusal(hanyang.read_hanyang_dynamic_run, run, match="moves") == (str(a3), 5, "field.x")
    a3.write_text(good)
    edit_line(a3, 5, ",-80.0,", ",loud,")
    assert refusal(hanyang.read_hanyang_dynamic_run, run) == (str(a3), 5, "field.rssi")
    lines = good.splitlines(keepends=True)
    lines[6], lines[7] = lines[7], lines[6]
    a3.write_text("".join(lines))
    assert refusal(hanyang.read_hanyang_dynamic_run, run, match="backwards") == (str(a3), 8, "%time")


def test_dynamic_window_that_never_opens(tmp_path: Path) -> None:
    run = _dynamic(tmp_path)
    tr = run / "trajectory.csv"
    tr.write_text(tr.read_text().replace(",-8.0,", ",-6.0,"))
    with pytest.raises(InputError, match="opens") as exc:
        hanyang.read_hanyang_dynamic_run(run)
    assert exc.value.path == str(tr)


def test_rmsd_results_malformed(tmp_path: Path) -> None:
    p = tmp_path / "RMSD_results.txt"
    p.write_text("LS RMSE: 1.5 m\nLS RMSE_2d: one\n")
    with pytest.raises(InputError) as exc:
        hanyang.read_rmsd_results(p)
    assert (exc.value.line, exc.value.column) == (2, "LS")


def test_cli_bad_input_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = _static(tmp_path / "Static_measurements", [_row(1.0), _row(2.0, dist="far")])
    assert main(["import", "hanyang", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{p}:3 column 'Distance'" in err[0]
