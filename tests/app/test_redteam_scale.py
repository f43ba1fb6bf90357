"""Red team on the range-scale inputs: the site's ``[range_scale]`` / ``[range_scale_sigma]``, ``oluc calib site
--range-scale`` and ``oluc localize --sigma-scale``. A bad value is one line naming the file, key or option, exit 2,
no traceback (README "What OLUC promises"); a site written by ``calib site --range-scale`` and fed back compounds.

Found here: a range scale of 1e-300 was a traceback in multilateration (and 0.001, ranges read 1000 times too short,
was taken); ``--sigma-scale 1e-300`` or ``1e300`` was a traceback in GTSAM, and a number given for raw ranges was
dropped without a word; a prior sigma of 1e-300 made "the self-calibration graph is singular", no key; a misspelt
table (``[range_scales]``) or a key under ``[tags.T]`` was read as nothing; fed its own site, ``calib site``'s JSON
scale sigma left the site's scale out, and the offset sigmas were the corrected ranges', not raw metres.
Held: 0, negative, nan, inf, "1.0", a table, true, an anchor not in the site, ``default`` beside per-anchor keys,
a sigma without a scale (a prior about 1), --sigma-scale 0/-1/nan/abc/"auto "/AUTO, the same in oluc.toml, the
scale applied once by localize, batch, replay, track and calib site, and scale and offsets compounding.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from app.cli import main
from calib.io.site import Site, read_site, write_site
from calib.io.uwbcsv import write_uwb_csv
from calib.records.measurement import UwbTable
from fusion.synthetic import synthetic_walk
from fusion.types import Anchors

IDS = ("A1", "A2", "A3", "A4")
P_ANCHORS = np.array([[0.0, 0.0, 2.5], [12.0, 0.0, 2.2], [12.0, 9.0, 2.8], [0.0, 9.0, 2.4]])


def _walk(tmp_path: Path, duration_s: float = 8.0) -> tuple[Path, Path]:
    w = synthetic_walk(shape="lemniscate", duration_s=duration_s, anchors=Anchors(IDS, P_ANCHORS),
                       noise_sigma_m=0.03, seed=5)
    m = w.meas
    uwb = tmp_path / "walk.uwb.csv"
    write_uwb_csv(UwbTable.from_arrays(t=m.t_s, anchor=np.array(IDS)[m.anchor_idx], range_m=m.range_m), uwb)
    site = tmp_path / "site.toml"
    write_site(Site({a: p for a, p in zip(IDS, P_ANCHORS)}), site)
    site.write_text(site.read_text() + "\n[tags.T]\nheight_m = 1.2\n")
    return uwb, site


def _one_error_line(capsys: pytest.CaptureFixture, command: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"oluc {command}: error: ") and "Traceback" not in err[0], err
    return err[0]


def _localize(uwb: Path, site: Path, tmp_path: Path, *extra: str) -> int:
    return main(["localize", str(uwb), "--site", str(site), "--method", "rls", "--out", str(tmp_path / "t.csv"),
                 *extra], read_config=False)


@pytest.mark.parametrize("value", ["1e-300", "0.001", "0.49"])
def test_a_range_scale_far_below_one_is_refused_naming_the_key(tmp_path: Path, capsys: pytest.CaptureFixture,
                                                              value: str) -> None:
    """A scale is measured / true: 0.001 would stretch every range a thousandfold (1e-300: to 1e303 m, a
    traceback); the bound below is the reciprocal of the bound above (2)."""
    uwb, site = _walk(tmp_path)
    site.write_text(site.read_text() + f"\n[range_scale]\nA2 = {value}\n")
    assert _localize(uwb, site, tmp_path) == 2
    line = _one_error_line(capsys, "localize")
    assert "site.toml:" in line and "range_scale.A2" in line and "out of range" in line


@pytest.mark.parametrize("value", ["1e-300", "1e-30", "1e300", "1e30"])
def test_an_absurd_sigma_scale_is_refused_on_the_command_line(tmp_path: Path, capsys: pytest.CaptureFixture,
                                                             value: str) -> None:
    """The factor scales a corrector's sigmas (a few cm): 1e-30 or 1e30 of them cannot be meant and GTSAM's
    solve broke on them (an indeterminate system, a traceback)."""
    uwb, site = _walk(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main(["localize", str(uwb), "--site", str(site), "--method", "gtsam", "--out", str(tmp_path / "t.csv"),
              "--range-column", "range_m", "--sigma-scale", value], read_config=False)
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert exc.value.code == 2 and last.startswith("oluc localize: error: argument --sigma-scale:"), last


def test_an_absurd_sigma_scale_in_oluc_toml_is_one_line_naming_the_key(tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture) -> None:
    uwb, site = _walk(tmp_path)
    config = tmp_path / "oluc.toml"
    config.write_text("[localize]\nsigma-scale = 1e300\n")
    with pytest.raises(SystemExit) as exc:  # the config file is read with the command line, as argparse exits
        main(["--config", str(config), "localize", str(uwb), "--site", str(site), "--method", "gtsam", "--out",
              str(tmp_path / "t.csv"), "--range-column", "range_m"])
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and err[0].startswith("oluc: error: "), err
    line = err[0]
    assert "oluc.toml:2" in line and "localize.sigma-scale" in line


def _scaled_walk(tmp_path: Path, scale: float, offsets_m: NDArray[np.float64]) -> Path:
    """A 40-s walk of known height, its ranges ``scale`` times long plus ``offsets_m`` (as in
    test_calib_site_cli.py: one round at one instant, so that the scale is resolved)."""
    w = synthetic_walk(shape="lemniscate", duration_s=40.0, anchors=Anchors(IDS, P_ANCHORS), noise_sigma_m=0.01,
                       seed=3, stagger_s=0.0)
    m = w.meas
    uwb = tmp_path / "walk40.uwb.csv"
    write_uwb_csv(UwbTable.from_arrays(t=m.t_s, anchor=np.array(IDS)[m.anchor_idx],
                                       range_m=scale * m.range_m + offsets_m[m.anchor_idx]), uwb)
    return uwb


def test_a_calibrated_site_fed_back_compounds_and_its_json_sigma_is_the_files(tmp_path: Path,
                                                                             capsys: pytest.CaptureFixture) -> None:
    """``calib site --range-scale`` on the site it wrote: the scale and offsets stay (not 1.04 squared, not the
    offsets twice), and the JSON's ``range_scale_sigma`` is the sigma of the scale it reports, the one the file
    holds (it was the sigma of the remaining factor, the site's scale left out)."""
    offsets = np.array([0.25, 0.30, 0.22, 0.28])
    uwb = _scaled_walk(tmp_path, 1.04, offsets)
    _, site = _walk(tmp_path)
    s2, s3 = tmp_path / "s2.toml", tmp_path / "s3.toml"
    for given, out in ((site, s2), (s2, s3)):
        assert main(["calib", "site", str(uwb), "--site", str(given), "--out", str(out), "--json", "--sigma-m",
                     "0.02", "--range-scale"], read_config=False) == 0
        res = json.loads(capsys.readouterr().out)
        written = read_site(out)
        assert res["range_scale"]["A1"] == pytest.approx(written.range_scale_of("A1"), rel=1e-12)
        assert res["range_scale_sigma"] == pytest.approx(written.range_scale_sigma_of("A1"), rel=1e-9)
    first, second = read_site(s2), read_site(s3)
    assert first.range_scale_of("A1") == pytest.approx(1.04, abs=0.01)
    assert second.range_scale_of("A1") == pytest.approx(first.range_scale_of("A1"), abs=1e-3)
    np.testing.assert_allclose([second.range_offset_m(a) for a in IDS], [first.range_offset_m(a) for a in IDS],
                               atol=0.01)


@pytest.mark.parametrize(("table", "meant"), [("range_scales", "range_scale"), ("range_scale_m", "range_scale"),
                                              ("range_scale_sigma_m", "range_scale_sigma"),
                                              ("range_offset_m", "range_offsets_m")])
def test_a_misspelt_calibration_table_is_refused_not_kept_as_an_unknown_one(tmp_path: Path,
                                                                           capsys: pytest.CaptureFixture,
                                                                           table: str, meant: str) -> None:
    """Tables the reader does not know are kept through a round trip (an importer's own); one a letter or two off
    a calibration table was kept too, and the walk tracked on uncalibrated ranges without a word."""
    uwb, site = _walk(tmp_path)
    site.write_text(f"[{table}]\nA1 = 1.03\n\n" + site.read_text())
    assert _localize(uwb, site, tmp_path) == 2
    line = _one_error_line(capsys, "localize")
    assert "site.toml:1" in line and f"'{table}'" in line and f"did you mean '{meant}'" in line


@pytest.mark.parametrize("key", ["range_scale", "heigth_m"])
def test_an_unknown_key_in_a_tag_table_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture, key: str) -> None:
    """``range_scale = 1.03`` written under ``[tags.T]`` (where the file's last table leaves it) was read as
    nothing, as a misspelt height was."""
    uwb, site = _walk(tmp_path)
    site.write_text(site.read_text() + f"{key} = 1.03\n")
    assert _localize(uwb, site, tmp_path) == 2
    line = _one_error_line(capsys, "localize")
    assert f"tags.T.{key}" in line and "height_m" in line


@pytest.mark.parametrize(("table", "key"), [("range_scale_sigma", "default"), ("range_offsets_sigma_m", "A1"),
                                            ("anchors_sigma_m", "A3")])
def test_a_sigma_too_small_to_be_a_survey_is_refused_naming_the_key(tmp_path: Path, capsys: pytest.CaptureFixture,
                                                                   table: str, key: str) -> None:
    """A prior sigma of 1e-300 is positive and finite, but its precision (1/sigma^2) is not: ``calib site`` said
    only "the self-calibration graph is singular", no file, no key."""
    uwb, site = _walk(tmp_path)
    site.write_text(site.read_text() + f"\n[{table}]\n{key} = 1e-300\n")
    assert main(["calib", "site", str(uwb), "--site", str(site), "--out", str(tmp_path / "s2.toml"),
                 "--range-scale"], read_config=False) == 2
    line = _one_error_line(capsys, "calib")
    assert "site.toml:" in line and f"{table}.{key}" in line and "out of range" in line


def test_a_sigma_scale_with_no_corrector_to_scale_is_said_not_dropped_silently(
        tmp_path: Path, capsys: pytest.CaptureFixture, caplog: pytest.LogCaptureFixture) -> None:
    """Raw ranges have no corrector's sigma: ``--sigma-scale 3`` on them did nothing, and the JSON's 1 was the
    only sign."""
    uwb, site = _walk(tmp_path)
    assert _localize(uwb, site, tmp_path, "--sigma-scale", "3", "--json") == 0
    assert json.loads(capsys.readouterr().out)["sigma_scale"] == 1.0
    assert any("--sigma-scale" in r.getMessage() and "--sigma-m" in r.getMessage() for r in caplog.records
               if r.levelname == "WARNING")


def test_offsets_and_their_sigmas_are_in_raw_metres_whatever_the_sites_scale(tmp_path: Path,
                                                                             capsys: pytest.CaptureFixture) -> None:
    """The same walk read 1.5 times long on a site whose scale says so is the same walk: the offsets written (raw
    metres, subtracted before the scale is divided out) come out 1.5 times, and so must their sigmas (they came out
    as the corrected ranges' sigmas, and the prior sigma was taken in corrected metres too)."""
    offsets = np.array([0.25, 0.30, 0.22, 0.28])
    _, site = _walk(tmp_path)
    got = {}
    for k in (1.0, 1.5):
        uwb = _scaled_walk(tmp_path, k * 1.04, k * offsets)
        given = tmp_path / f"site{k}.toml"
        sigmas = "".join(f"{a} = {0.3 * k}\n" for a in IDS)
        given.write_text(site.read_text() + f"\n[range_scale]\ndefault = {k}\n[range_offsets_sigma_m]\n{sigmas}")
        assert main(["calib", "site", str(uwb), "--site", str(given), "--out", str(tmp_path / f"out{k}.toml"),
                     "--json", "--sigma-m", "0.02"], read_config=False) == 0
        got[k] = json.loads(capsys.readouterr().out)
    for key in ("offsets_m", "offsets_sigma_m"):
        np.testing.assert_allclose([got[1.5][key][a] for a in IDS], [1.5 * got[1.0][key][a] for a in IDS],
                                   rtol=1e-3, err_msg=key)
