"""``oluc calib labels`` names the likely mistake: --mocap and --uwb swapped, the wrong --up-axis."""

from __future__ import annotations

import pytest

from app.cli import main


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("labels") / "run"
    assert main(["simulate", "lab-los", "--out", str(d), "--minutes", "0.5"]) == 0
    return d


def _labels(run, tmp_path, mocap, uwb, *extra):
    return main(["calib", "labels", "--mocap", str(run / mocap), "--uwb", str(run / uwb), "--site",
                 str(run / "site.toml"), "--out", str(tmp_path / "l.uwb.csv"), *extra])


@pytest.mark.parametrize("mocap,uwb,says", [
    ("uwb.log", "mocap.csv", "--mocap and --uwb are swapped"),
    ("labels.uwb.csv", "mocap.csv", "--mocap and --uwb are swapped"),
    ("mocap.csv", "mocap.csv", "given as --uwb, but it is a motion-capture file: did you mean --mocap?"),
    ("uwb.log", "uwb.log", "given as --mocap, but it holds UWB ranges: did you mean --uwb?"),
])
def test_swapped_or_mistaken_files_are_named(run, tmp_path, capsys, mocap, uwb, says):
    assert _labels(run, tmp_path, mocap, uwb) == 2
    err = capsys.readouterr().err
    assert says in err and len(err.strip().splitlines()) == 1


def test_the_wrong_up_axis_suggests_the_right_one_and_writes_nothing(run, tmp_path, capsys):
    assert _labels(run, tmp_path, "mocap.csv", "uwb.log", "--up-axis", "z") == 2
    err = capsys.readouterr().err
    assert "under the floor" in err and "give --up-axis y" in err
    assert list(tmp_path.iterdir()) == []  # no labels, no site with anchors below the floor


def test_the_right_files_and_axis_label(run, tmp_path, capsys):
    assert _labels(run, tmp_path, "mocap.csv", "uwb.log", "--up-axis", "y") == 0
    assert (tmp_path / "l.uwb.csv").is_file()
