"""Issue 5 acceptance on real data: Fontaine IIoT19 with whole links held out, and the transfer to IIoT20."""

from __future__ import annotations

from pathlib import Path

import pytest

from calib.importers.fontaine import load_subset
from models.evaluate import metrics, predictions
from models.train import train_cascade
from models.training.cv import cross_validate

pytestmark = [pytest.mark.slow, pytest.mark.data]


@pytest.fixture(scope="module")
def iiot19(fontaine_dir: Path):
    return load_subset(fontaine_dir, "iiot19")


def test_grouped_5_fold_cv_on_iiot19(iiot19) -> None:
    cv = cross_validate(iiot19, k=5, seed=0, workers=2)
    assert cv["n"] == 17160 and cv["cv"]["groups"] == 248
    assert cv["raw_rmse_los_m"] == pytest.approx(0.130, abs=0.001)
    assert cv["raw_rmse_nlos_m"] == pytest.approx(0.440, abs=0.001)
    assert cv["accuracy"] >= 0.90
    base = cv["baselines"]
    assert cv["accuracy"] > base["pm_tuned"]["accuracy"] > base["pm_fixed"]["accuracy"]
    # each regressor on its own class (the paper's Table II) against raw and the constant offset of that class
    assert cv["lbcann_rmse_los_m"] < base["offset_class"]["rmse_los_m"] < cv["raw_rmse_los_m"]
    assert cv["nbcann_rmse_nlos_m"] < base["offset_class"]["rmse_nlos_m"] < cv["raw_rmse_nlos_m"]
    # the combined output (the guarded mixture): never worse than raw on LoS rows, better than raw on NLoS rows
    assert cv["rmse_los_m"] <= cv["raw_rmse_los_m"]
    assert cv["rmse_los_m"] < base["offset_class_lanann"]["rmse_los_m"]
    assert cv["rmse_nlos_m"] < cv["raw_rmse_nlos_m"]
    # p(LoS) calibrated on validation: within 0.1 of the LoS share in every bin on average
    assert cv["p_los_ece"] < 0.1


def test_trained_on_iiot19_evaluated_on_iiot20(iiot19, fontaine_dir: Path) -> None:
    model = train_cascade(iiot19, seed=0, test_frac=0.0, workers=2).model
    iiot20 = load_subset(fontaine_dir, "iiot20")
    notes = model.domain_notes(iiot20)
    assert any("channel" in n for n in notes)  # channel 3 against channel 1
    m = metrics(predictions(model, iiot20, warn=False))
    assert m["n"] == 3925 and m["rmse_nlos_m"] is None
    assert m["accuracy"] > 0.95
    assert m["rmse_los_m"] < m["raw_rmse_los_m"]
