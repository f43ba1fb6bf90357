"""The demo end to end (short sessions): every method on every run, one report with its figures."""

from __future__ import annotations

import base64
import hashlib
import io
import re

import numpy as np
import pytest
from PIL import Image

from app.cli import main
from app.report import load_run


@pytest.mark.slow
def test_demo_writes_a_report_with_every_method(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--minutes", "0.75"]) == 0
    printed = capsys.readouterr().out
    assert f"report: {(out / 'report.html').resolve()}" in printed
    doc = (out / "report.html").read_text()
    imgs = re.findall(r'<img alt="[^"]*" src="data:image/png;base64,([A-Za-z0-9+/=]+)"', doc)
    assert len(imgs) >= 2 * 10 + 4  # per run: bias per anchor, class timeline; the lab data set's four
    assert doc.count("Plotly.newPlot(") >= 3 * 10  # per run: trajectories, errors, calibration curve
    prov = doc.split('id="provenance"')[1]
    assert hashlib.sha256((out / "models" / "oluc.json").read_bytes()).hexdigest() in prov
    assert "oluc train " in prov and "oluc report " in prov
    for data in imgs[:5]:
        assert np.asarray(Image.open(io.BytesIO(base64.b64decode(data))).convert("L")).std() > 5
    run = load_run(out / "sim" / "venue-line-1")
    names = {m.name for m in run.methods}
    assert {"raw+rls", "raw+gtsam", "offset+rls", "pm6+rls", "stationary-ann+rls", "oluc+rls", "oluc+gtsam",
            "ann-fusion+rls"} <= names
    assert all(m.rmse_2d_m is not None and np.isfinite(m.rmse_2d_m) for m in run.methods)
    loop = load_run(out / "sim" / "office-loop")
    assert all(m.loop_closure_m is not None for m in loop.methods)
