"""Model files: the one checker (models.check) refuses at load, as one ModelError line naming the file and the
field, what would give empty or infinite corrections or a traceback; every command that reads a model uses it."""

from __future__ import annotations

import copy
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from cli_support import overwrite_bytes, read_or_refuse
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.cli import main
from calib.errors import ModelError, OlucError
from models.artifact import _canonical, load_model, save_model
from models.cascade import CascadeModel
from models.export_c import generate_c
from models.synthetic import random_cascade

SITE = 'frame = "ENU"\n[anchors]\nA1 = [0.0, 0.0, 2.1]\nA2 = [5.0, 0.0, 2.1]\nA3 = [0.0, 5.0, 2.1]\n'
REPO = Path(__file__).resolve().parents[2]
RECORDING = "".join(f"{1.0 + 0.1 * i:.1f} R,{100 * i},A{1 + i % 3},{4.0 + 0.01 * i:.2f},-80.0,-85.0\n"
                    for i in range(30))


@pytest.fixture(scope="module")
def good_doc(tmp_path_factory) -> dict:
    p = tmp_path_factory.mktemp("m") / "m.json"
    save_model(random_cascade(seed=2), p)
    return json.loads(p.read_text())


_GOOD: list[dict] = []


def _good() -> dict:
    """The same document as ``good_doc``, for the fuzz test (a fixture would be printed in every failure)."""
    if not _GOOD:
        with tempfile.TemporaryDirectory() as d:
            save_model(random_cascade(seed=2), Path(d) / "m.json")
            _GOOD.append(json.loads((Path(d) / "m.json").read_text()))
    return _GOOD[0]


def _sealed(doc: dict) -> str:
    """The file text with its checksum recomputed (the sha is unkeyed: anyone editing a file can do this)."""
    doc = copy.deepcopy(doc)
    doc["sha256"] = hashlib.sha256(_canonical(doc.get("model")).encode()).hexdigest()
    return json.dumps(doc)


def _edited(doc: dict, edit) -> str:
    doc = copy.deepcopy(doc)
    edit(doc["model"])
    return _sealed(doc)


def _load_text(tmp_path: Path, text: str) -> ModelError:
    p = tmp_path / "m.json"
    p.write_text(text)
    with pytest.raises(ModelError) as exc:
        load_model(p)
    assert str(p) in str(exc.value) and "\n" not in str(exc.value)
    return exc.value


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity", "1e400", "-1e999"])
@pytest.mark.parametrize("where", ["p_threshold", "weight", "info"])
def test_nan_or_infinity_anywhere_is_refused(tmp_path, good_doc, token, where):
    doc = copy.deepcopy(good_doc)
    marker = 123456.789
    if where == "p_threshold":
        doc["model"]["p_threshold"] = marker
    elif where == "weight":
        doc["model"]["regressors"]["nlos"]["nets"][1]["weights"][2][3][4] = marker
    else:
        doc["model"]["info"]["note"] = {"loss": [1.0, marker]}  # the free-form block: json.loads took NaN there
    text = _sealed(doc).replace(repr(marker), token)
    err = _load_text(tmp_path, text)
    assert "not an OLUC model file" in str(err)


def test_deep_nesting_is_one_line_through_the_cli(tmp_path, capsys):
    p = tmp_path / "m.json"
    p.write_text("[" * 200_000 + "]" * 200_000)
    rc = main(["export-c", "--model", str(p), "--out", str(tmp_path / "c")])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.splitlines()) == 1 and "nested 200000 deep" in err, err
    # deep inside the info block of an otherwise good file
    good = tmp_path / "g.json"
    save_model(random_cascade(), good)
    doc = json.loads(good.read_text())
    text = json.dumps(doc).replace('"info": {', '"info": {"deep": ' + "[" * 5000 + "]" * 5000 + ', ', 1)
    assert "nested 5003 deep, at most 64" in str(_load_text(tmp_path, text))


def _set(path: tuple, value):
    def edit(m: dict) -> None:
        node = m
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value
    return edit


@pytest.mark.parametrize(("path", "value", "field", "reason"), [
    (("standardizer", "std", 1), 0.0, "model.standardizer.std[1]", "must be positive"),
    (("standardizer", "std", 0), -2.0, "model.standardizer.std[0]", "must be positive"),
    (("standardizer", "std", 2), 1e-45, "model.standardizer.std[2]", "must be positive"),
    (("regressors", "los", "out_std"), 0.0, "model.regressors.los.out_std", "must be positive"),
    (("regressors", "nlos", "sigma_m"), 0, "model.regressors.nlos.sigma_m", "must be positive"),
    (("regressors", "los", "log_sigma_offset"), 300.0, "model.regressors.los.log_sigma_offset", "within"),
    (("lanann", 0, "weights", 0, 1, 2), 1e39, "model.lanann[0].weights[0][1][2]", "within"),
    (("standardizer", "mean", 0), -1e39, "model.standardizer.mean[0]", "within"),
    (("regressors", "los", "out_mean"), 10**400, "model.regressors.los.out_mean", "too large"),
    (("lanann", 0, "weights", 1, 0, 0), "0.5", "model.lanann[0].weights[1][0][0]", "must be a number"),
    (("lanann", 0, "weights", 1, 0, 0), True, "model.lanann[0].weights[1][0][0]", "must be a number"),
    (("lanann", 0, "weights", 1, 0), [0.5], "model.lanann[0].weights[1][0]", "expected 10"),
    (("lanann", 0, "weights", 0), [[1.0] * 10] * 3, "model.lanann[0].weights[0]", "expected 4"),
    (("lanann", 0, "biases", 0), [], "model.lanann[0].biases[0]", "must not be empty"),
    (("lanann", 0, "biases"), [], "model.lanann[0].biases", "expected"),
    (("lanann", 0, "activations", 0), "swish", "model.lanann[0].activations[0]", "not one of"),
    (("lanann", 0, "weights", 2), [[1.0, 2.0]] * 10, "model.lanann[0].weights[2][0]", "expected 1"),
    (("lanann", 0, "biases", 2), [1.0, 2.0], "model.lanann[0].weights[2][0]", "expected 2"),
    (("lanann",), [], "model.lanann", "must not be empty"),
    (("regressors", "nlos"), 5, "model.regressors.nlos", "must be an object"),
    (("regressors", "los", "target"), "speed", "model.regressors.los.target", "bias"),
    (("features", 1), "rssi", "model.features[1]", "not a feature"),
    (("features",), ["rss_dbm", "fppl_dbm", "pm_db", "rss_dbm"], "model.features", "range_m"),
    (("combine",), None, "model.combine", "routed"),
    (("p_threshold",), 1.0, "model.p_threshold", "(0, 1)"),
    (("domain",), {"features": {"range_m": {"min": 0}}}, "model.domain.features.range_m.max", "number"),
    (("baselines", "pm_tuned_threshold_db"), None, "model.baselines.pm_tuned_threshold_db", "number"),
    (("baselines", "constant_offset", "anchor_m"), {"A1": "x"}, "model.baselines.constant_offset.anchor_m.A1",
     "number"),
    (("info",), [1, 2], "model.info", "must be an object"),
    (("info", "data_sha256"), "abc", "model.info.data_sha256", "SHA-256"),
])
def test_bad_fields_are_refused_at_load_naming_the_field(tmp_path, good_doc, path, value, field, reason):
    err = _load_text(tmp_path, _edited(good_doc, _set(path, value)))
    assert f": {field}: " in str(err) and reason in str(err), str(err)


def test_weights_overflowing_only_together_are_refused_by_their_outputs(tmp_path, good_doc):
    def edit(m: dict) -> None:
        for layer in (0, 1):  # each finite in float32, their product is not
            w = m["regressors"]["los"]["nets"][0]["weights"][layer]
            for row in w:
                row[:] = [1e20] * len(row)
    err = _load_text(tmp_path, _edited(good_doc, edit))
    assert "weights overflow" in str(err)


def test_save_refuses_what_load_would_refuse(tmp_path):
    m = random_cascade()
    w = list(m.lanann[0].weights)
    w[0] = w[0].copy()
    w[0][0, 0] = 1e39  # finite in float64, inf in float32
    bad = CascadeModel(m.features, m.standardizer, (type(m.lanann[0])(tuple(w), m.lanann[0].biases,
                                                                       m.lanann[0].activations),),
                       m.regressors, baselines=m.baselines, info=m.info)
    with pytest.raises(ModelError, match=r"model.lanann\[0\].weights\[0\]\[0\]\[0\]"):
        save_model(bad, tmp_path / "m.json")
    assert not (tmp_path / "m.json").exists()


def _cmd(name: str, model: Path, d: Path) -> list[str]:
    rec, site = d / "r.uwb.log", d / "site.toml"
    return {
        "evaluate": ["evaluate", "--model", model, rec],
        "correct": ["correct", "--model", model, rec, "--out", d / "c.csv"],
        "localize": ["localize", rec, "--site", site, "--model", model, "--out", d / "t.csv"],
        "track": ["track", "--port", d / "no-such-port", "--site", site, "--model", model],
        "replay": ["replay", rec, "--site", site, "--model", model],
        "export-c": ["export-c", "--model", model, "--out", d / "c"],
    }[name]


@pytest.mark.parametrize("command", ["evaluate", "correct", "localize", "track", "replay", "export-c"])
def test_every_command_that_reads_a_model_refuses_a_zero_std(tmp_path, capsys, good_doc, command):
    (tmp_path / "r.uwb.log").write_text(RECORDING)
    (tmp_path / "site.toml").write_text(SITE)
    model = tmp_path / "m.json"
    model.write_text(_edited(good_doc, _set(("standardizer", "std", 0), 0.0)))
    argv = [str(a) for a in _cmd(command, model, tmp_path)]
    if command in ("track", "replay"):
        # a live command that got past its model would wait on the port or the viewer: bound it
        proc = subprocess.run([sys.executable, "-m", "app.cli", *argv], capture_output=True, text=True, timeout=120,
                              cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
        rc, err = proc.returncode, proc.stderr
    else:
        rc = main(argv)
        err = capsys.readouterr().err
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert f"{model}: model.standardizer.std[0]: 0.0 must be positive" in err


# --- fuzz: any mutation of a model file loads as a valid model or fails as an OlucError --------------------------

_json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=6),
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=4), c, max_size=3), max_leaves=6)


def _paths(node: object, prefix: tuple = ()) -> list[tuple]:
    """Every object key, and the first and last entry of every list (not all ten thousand weights)."""
    out = [prefix] if prefix else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(node, list) and node:
        for i in sorted({0, len(node) - 1}):
            out += _paths(node[i], prefix + (i,))
    return out


# The values that break a numeric model: each as likely as any other JSON value.
_special = st.sampled_from([0, 0.0, -1.0, 1e-45, 1e39, -1e39, 1e308, float("nan"), float("inf"), float("-inf"),
                            10**400, True, "1.0", None, [], {}])


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(which=st.integers(0, 10**6), value=_special | _json_values, delete=st.integers(0, 9),
       reseal=st.integers(0, 3), at=st.integers(0, 10**7), junk=st.binary(max_size=3), raw=st.integers(0, 9))
def test_fuzzed_model_files_load_or_fail_as_oluc_errors(which, value, delete, reseal, at, junk, raw):
    doc = copy.deepcopy(_good())
    paths = _paths(doc)
    path = paths[which % len(paths)]
    node = doc
    for k in path[:-1]:
        node = node[k]
    if delete == 0 and isinstance(node, dict):
        del node[path[-1]]
    else:
        node[path[-1]] = value
    try:  # mostly with the checksum recomputed, as whoever edits a model file can do
        text = _sealed(doc) if reseal else json.dumps(doc)
    except ValueError:  # NaN in the body: the canonical text refuses it; write it unsealed, as an editor would
        text = json.dumps(doc)
    data = text.encode()
    if raw == 0:  # now and then bytes overwritten too
        data = overwrite_bytes(data, at, junk)
    model = read_or_refuse(data, "m.json", load_model)
    if model is None:
        return
    # a model that loads gives finite corrections, and exports to C or says why not in one line
    r = model.predict_one(5.0, -85.0, -90.0)
    assert np.isfinite([r.range_m, r.sigma_m, r.p_los]).all()
    try:
        generate_c(model)
    except OlucError as exc:
        assert "\n" not in str(exc)


def test_evaluate_on_a_model_without_baselines_is_one_line(tmp_path, capsys, good_doc):
    model = tmp_path / "m.json"
    model.write_text(_edited(good_doc, lambda m: m.pop("baselines")))
    (tmp_path / "r.uwb.log").write_text(RECORDING)
    rc = main(["evaluate", "--model", str(model), str(tmp_path / "r.uwb.log")])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.splitlines()) == 1 and f"{model}: the model holds no baseline(s)" in err, err
