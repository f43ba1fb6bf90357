"""``oluc import fontaine``: IIoT19/IIoT20 as labelled UWB CSVs with links as groups, and IIoT19's site."""

from __future__ import annotations

import contextlib
import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest
from refusal_support import edit_line, refusal

from app.cli import main
from calib.errors import InputError
from calib.importers import fontaine
from calib.io.site import read_site
from calib.io.uwbcsv import read_uwb_csv


@pytest.fixture(scope="module")
def imported(fontaine_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The import as a user runs it: ``oluc import fontaine SRC --out DIR --json``."""
    out = tmp_path_factory.mktemp("fontaine")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["import", "fontaine", str(fontaine_dir), "--out", str(out), "--json"]) == 0
    report = json.loads(buf.getvalue())
    assert report["rows"] == {"iiot19.uwb.csv": 17160, "iiot20.uwb.csv": 3925}
    assert {Path(p).name for p in report["written"]} == {"iiot19.uwb.csv", "iiot20.uwb.csv", "iiot19.site.toml"}
    return out


def _features(fontaine_dir: Path, name: str) -> list[dict[str, str]]:
    with open(fontaine_dir / name, newline="") as fh:
        return list(csv.DictReader(fh))


def test_row_counts_labels_and_links(imported: Path) -> None:
    t19 = read_uwb_csv(imported / "iiot19.uwb.csv")
    t20 = read_uwb_csv(imported / "iiot20.uwb.csv")
    assert len(t19) == 17160 and len(t20) == 3925
    assert int(np.sum(t19.nlos == 1)) == 12138 and int(np.sum(t19.nlos == 0)) == 5022
    assert np.all(t20.nlos == 0)
    assert len(set(t19.group.tolist())) == 248
    assert len(set(t20.group.tolist())) == 8
    # IIoT20: 4 tag locations, each seen by 2 anchors
    links20 = set(zip(t20.extra["location"].tolist(), t20.anchor.tolist()))
    assert len({loc for loc, _ in links20}) == 4 and all(
        sum(1 for loc2, _ in links20 if loc2 == loc) == 2 for loc, _ in links20)
    assert len(set(t19.anchor.tolist())) == 19
    # no clock: t is absent, not invented
    assert not t19.has("t") and not t20.has("t")
    # channel and PRF travel with the rows for the cascade's training domain
    assert set(t19.extra["channel"].tolist()) == {"1"} and set(t20.extra["channel"].tolist()) == {"3"}
    assert set(t19.get("prf_mhz").tolist()) == {64.0}


def test_info_shows_groups_and_raw_bias(imported: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["info", str(imported / "iiot19.uwb.csv"), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["groups"] == 248 and s["rows"] == 17160
    assert s["raw_bias_rmse_los_m"] == pytest.approx(0.130, abs=0.002)
    assert s["raw_bias_rmse_nlos_m"] == pytest.approx(0.440, abs=0.002)


def test_bias_is_recomputed_not_read(fontaine_dir: Path, imported: Path) -> None:
    """The published error column has opposite signs in the two files; the bias is range - truth in both."""
    for name, out in (("features_IIoT_19.csv", "iiot19.uwb.csv"), ("features_IIoT_20.csv", "iiot20.uwb.csv")):
        rows = _features(fontaine_dir, name)
        table = read_uwb_csv(imported / out)
        sign = -1.0 if name.endswith("19.csv") else 1.0  # IIoT19 publishes truth - range, IIoT20 range - truth
        np.testing.assert_allclose(table.bias_m, sign * np.array([float(r["error"]) for r in rows]) / 1000, atol=1e-6)
        want = np.array([(float(r["estimated_range"]) - float(r["distance_GT"])) / 1000 for r in rows])
        np.testing.assert_allclose(table.bias_m, want, atol=1e-9)
        np.testing.assert_array_equal(table.rss_dbm, [float(r["RX_power"]) for r in rows])
        np.testing.assert_array_equal(table.fppl_dbm, [float(r["FP_power"]) for r in rows])
        np.testing.assert_array_equal(table.get("cir_pwr"), [float(r["CIRpower"]) for r in rows])


def test_site_positions_explain_the_truth(imported: Path) -> None:
    """Each link's true range is the distance from its anchor to its tag location in the site file."""
    site = read_site(imported / "iiot19.site.toml")
    table = read_uwb_csv(imported / "iiot19.uwb.csv")
    assert len(site.anchors) == 19 and len(site.points) == 14
    p_anchor = site.p_anchors_site(table.anchor.tolist())
    p_tag = np.array([site.points[k] for k in table.extra["location"].tolist()])
    np.testing.assert_allclose(np.linalg.norm(p_anchor - p_tag, axis=1), table.true_range_m, atol=1e-5)
    # metres, not millimetres: the hall is tens of metres across
    assert 10.0 < float(np.ptp(site.p_anchors_site()[:, 0])) < 40.0


# ---- bad input: file, line and column are named ------------------------------------------------------------

_FEAT_HEADER = (
    "fp_ampl1,fp_ampl2,fp_ampl3,std_noise,CIRpower,RXPACC,fpindex,RX_power,FP_power,Pd,Pr,"
    "estimated_range,distance_GT,error,label"
)
_FEAT_ROW = "1958,3287,3313,88,17640,1518,46350,-91.274,-111.719,20.445,1.22,{rng},4704.25,219.25,{label}"
_META_HEADER = (
    ",channel,prf,x_tag,y_tag,z_tag,x_anchor,y_anchor,z_anchor,anchorNumber,estimated_range,location_ID,NLOS"
)
_META_ROW = "{i},1,64,{xt},6100,1498,12324,1611,2549,{anchor},{rng},10,{cls}"


def _write_pair(tmp_path: Path, rows: list[dict]) -> tuple[Path, Path]:
    feat = tmp_path / "features_IIoT_19.csv"
    meta = tmp_path / "meta_IIoT_19.csv"
    feat.write_text(_FEAT_HEADER + "\n" + "".join(
        _FEAT_ROW.format(rng=r.get("rng", 4485), label=r.get("label", 1)) + "\n" for r in rows))
    meta.write_text(_META_HEADER + "\n" + "".join(
        _META_ROW.format(i=i, xt=r.get("xt", 13259), anchor=r.get("anchor", "10.0"),
                         rng=r.get("meta_rng", r.get("rng", 4485)), cls=r.get("cls", "NLOS")) + "\n"
        for i, r in enumerate(rows)))
    return feat, meta


def test_small_pair_reads(tmp_path: Path) -> None:
    feat, meta = _write_pair(tmp_path, [{}, {"label": 0, "cls": "LOS", "rng": 4700}])
    t = fontaine.read_fontaine_features(feat, meta, subset="iiot19")
    assert t.anchor.tolist() == ["10", "10"] and t.group.tolist() == ["iiot19:10-10"] * 2
    np.testing.assert_allclose(t.range_m, [4.485, 4.700])
    assert t.nlos.tolist() == [1, 0]


@pytest.mark.parametrize(
    ("rows", "which", "line", "column"),
    [
        ([{}, {"rng": "4x85"}], "features", 3, "estimated_range"),
        ([{}, {"label": 2}], "features", 3, "label"),
        ([{}, {"meta_rng": 9999}], "meta", 3, "estimated_range"),
        ([{}, {"label": 0}], "meta", 3, "NLOS"),
    ],
)
def test_bad_rows_name_file_line_column(tmp_path: Path, rows: list[dict], which: str, line: int, column: str) -> None:
    feat, meta = _write_pair(tmp_path, rows)
    with pytest.raises(InputError) as exc:
        fontaine.read_fontaine_features(feat, meta, subset="iiot19")
    e = exc.value
    assert e.path == str(feat if which == "features" else meta)
    assert (e.line, e.column) == (line, column)


def test_rows_that_do_not_line_up(tmp_path: Path) -> None:
    feat, meta = _write_pair(tmp_path, [{}, {}])
    meta.write_text("\n".join(meta.read_text().splitlines()[:2]) + "\n")
    with pytest.raises(InputError, match="line up") as exc:
        fontaine.read_fontaine_features(feat, meta, subset="iiot19")
    assert exc.value.path == str(meta)


def test_missing_column_and_ragged_row(tmp_path: Path) -> None:
    feat, meta = _write_pair(tmp_path, [{}])
    feat.write_text(feat.read_text().replace("RX_power", "RXpow"))
    with pytest.raises(InputError) as exc:
        fontaine.read_fontaine_features(feat, meta, subset="iiot19")
    assert (exc.value.line, exc.value.column) == (1, "RX_power")
    feat, meta = _write_pair(tmp_path, [{}, {}])
    feat.write_text(feat.read_text() + "1,2,3\n")
    with pytest.raises(InputError) as exc:
        fontaine.read_fontaine_features(feat, meta, subset="iiot19")
    assert exc.value.line == 4 and exc.value.path == str(feat)


def test_site_rejects_a_moving_anchor(tmp_path: Path) -> None:
    _, meta = _write_pair(tmp_path, [{}, {}])
    edit_line(meta, 3, ",12324,", ",12000,")
    assert refusal(fontaine.read_iiot19_site, meta, match="moved") == (str(meta), 3, "x_anchor")


def test_site_in_metres(tmp_path: Path) -> None:
    _, meta = _write_pair(tmp_path, [{}])
    site = fontaine.read_iiot19_site(meta)
    np.testing.assert_allclose(site.anchors["10"], [12.324, 1.611, 2.549])
    np.testing.assert_allclose(site.points["10"], [13.259, 6.100, 1.498])
