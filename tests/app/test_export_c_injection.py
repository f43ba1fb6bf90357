"""export-c: nothing from a model file reaches the generated C unchecked. An edited model (its unkeyed sha
recomputed) whose data hash closes the C comment and adds a constructor calling system() is refused in one line."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from app.cli import main
from calib.errors import ModelError
from models.artifact import _canonical, save_model
from models.export_c import export_c, generate_c
from models.infer import Mlp
from models.synthetic import random_cascade

INJECTION = 'x */ __attribute__((constructor)) void f(){system("id");} /*'
CC = shutil.which("cc") or shutil.which("gcc")


def _injected_file(tmp_path: Path, value: str = INJECTION) -> Path:
    p = tmp_path / "m.json"
    save_model(random_cascade(seed=4), p)
    doc = json.loads(p.read_text())
    doc["model"]["info"]["data_sha256"] = value
    doc["sha256"] = hashlib.sha256(_canonical(doc["model"]).encode()).hexdigest()
    p.write_text(json.dumps(doc))
    return p


@pytest.mark.parametrize("value", [INJECTION, "a" * 63 + "\n", "A" * 64, "0" * 64 + "*/", 7])
def test_a_data_hash_that_is_no_hex_digest_is_refused_through_the_cli(tmp_path, capsys, value):
    model = _injected_file(tmp_path, value)
    out = tmp_path / "c"
    rc = main(["export-c", "--model", str(model), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert f"{model}: model.info.data_sha256: must be a SHA-256 digest" in err
    assert not out.exists() or not list(out.iterdir())


def test_an_in_memory_model_cannot_inject_either():
    model = random_cascade()
    with pytest.raises(ModelError, match="data_sha256"):
        generate_c(dataclasses.replace(model, info={"data_sha256": INJECTION}))
    evil = dataclasses.replace(model, features=("range_m", "rss_dbm", "fppl_dbm", "pm_db */ int x; /*"))
    with pytest.raises(ModelError, match="unknown feature"):
        generate_c(evil)


def test_numbers_float32_cannot_hold_are_refused_not_printed_as_inff():
    model = random_cascade()
    net = model.lanann[0]
    w0 = net.weights[0].copy()
    w0[0, 0] = 1e39  # finite in float64: the Mlp accepts it, float32 (and C) cannot hold it
    bad = dataclasses.replace(model, lanann=(Mlp((w0, *net.weights[1:]), net.biases, net.activations),))
    with pytest.raises(ModelError, match="no finite float32"):
        generate_c(bad)


def _outside_comments(text: str) -> str:
    return re.sub(r"/\*.*?\*/", " ", text, flags=re.S)


@pytest.mark.skipif(CC is None or shutil.which("nm") is None, reason="no C compiler or nm")
def test_exported_object_holds_the_model_and_nothing_else(tmp_path):
    sha = hashlib.sha256(b"training data").hexdigest()
    model = dataclasses.replace(random_cascade(seed=9), info={"data_sha256": sha})
    h, c = export_c(model, tmp_path)
    for text in (h.read_text(), c.read_text()):
        code = _outside_comments(text)
        assert "*/" not in code and "__attribute__" not in code and "system" not in code
    assert f"Model data hash: {sha}" in h.read_text()
    obj = tmp_path / "m.o"
    proc = subprocess.run([CC, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-c", str(c), "-o", str(obj)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    nm = subprocess.run(["nm", str(obj)], capture_output=True, text=True, check=True).stdout
    defined = {ln.split()[-1] for ln in nm.splitlines() if len(ln.split()) == 3 and ln.split()[1] in "TDRB"}
    undefined = {ln.split()[-1] for ln in nm.splitlines() if ln.split()[0] == "U"}
    assert defined == {"oluc_cascade", "oluc_cascade_measurement"}
    assert undefined <= {"expf", "tanhf", "sqrtf"}, undefined
    if shutil.which("objdump"):
        sections = subprocess.run(["objdump", "-h", str(obj)], capture_output=True, text=True, check=True).stdout
        assert ".init_array" not in sections and ".ctors" not in sections
