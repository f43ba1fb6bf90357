"""The C99 export: compiled with gcc (strict flags), run on 1,000 samples, compared with numpy."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from calib.errors import InputError
from models.export_c import export_c, generate_c
from models.synthetic import random_cascade

HARNESS = r"""
#include <stdio.h>
#include "oluc_cascade.h"
int main(void)
{
    float f[OLUC_CASCADE_N_FEATURES];
    double v[4];
    oluc_cascade_result r;
    while (scanf("%lf %lf %lf", &v[0], &v[1], &v[2]) == 3) {
        oluc_cascade_measurement((float)v[0], (float)v[1], (float)v[2], &r);
        printf("%.9g %.9g %.9g %.9g %.9g %.9g %.9g\n", r.p_los, r.range_m, r.sigma_m, r.range_los_m,
               r.sigma_los_m, r.range_nlos_m, r.sigma_nlos_m);
    }
    (void)f;
    return 0;
}
"""


def _gcc(*args: str) -> None:
    proc = subprocess.run(["gcc", *args], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def _samples(n: int) -> np.ndarray:
    rng = np.random.default_rng(11)
    return np.column_stack([rng.uniform(0.5, 25, n), rng.uniform(-105, -75, n), rng.uniform(-115, -78, n)])


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is not installed")
@pytest.mark.parametrize("combine", ["routed", "mixture", "guarded"])
def test_exported_c_matches_python(tmp_path: Path, combine: str) -> None:
    if combine == "guarded":
        from dataclasses import replace

        from models.guard import KNOTS_P, MixtureGuard

        model = replace(random_cascade(combine="mixture", seed=6), guard=MixtureGuard(KNOTS_P, (0.0, 0.3, 0.6, 0.9, 1.0)))
    else:
        model = random_cascade(combine=combine, seed=6)
    export_c(model, tmp_path)
    (tmp_path / "main.c").write_text(HARNESS)
    exe = tmp_path / "cascade"
    obj = tmp_path / "oluc_cascade.o"
    # the generated code under strict flags (no float -> double promotion: MCUs without a double FPU care)
    _gcc("-std=c99", "-O2", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-Wshadow", "-Wconversion",
         "-Wdouble-promotion", "-c", str(tmp_path / "oluc_cascade.c"), "-o", str(obj))
    _gcc("-std=c99", "-O2", "-Wall", "-o", str(exe), str(tmp_path / "main.c"), str(obj), "-lm")
    raw = _samples(1000)
    # the C side sees float32 inputs: give Python the same values
    raw32 = raw.astype(np.float32).astype(np.float64)
    stdin = "\n".join(f"{a!r} {b!r} {c!r}" for a, b, c in raw32.tolist()) + "\n"
    proc = subprocess.run([str(exe)], input=stdin, capture_output=True, text=True, check=True, timeout=60)
    got = np.array([[float(v) for v in line.split()] for line in proc.stdout.splitlines()])
    assert got.shape == (1000, 7)
    x = np.column_stack([raw32, raw32[:, 1] - raw32[:, 2]])
    out = model.predict(x)
    ref = np.column_stack([out.p_los, out.range_m, out.sigma_m, out.range_los_m, out.sigma_los_m,
                           out.range_nlos_m, out.sigma_nlos_m])
    # float32 arithmetic: p within 1e-4, ranges within 0.1 mm, sigmas within 1e-4 relative
    np.testing.assert_allclose(got[:, 0], ref[:, 0], atol=1e-4)
    for j in (3, 5):
        np.testing.assert_allclose(got[:, j], ref[:, j], atol=1e-4)
    for j in (4, 6):
        np.testing.assert_allclose(got[:, j], ref[:, j], rtol=1e-4)
    near_threshold = np.abs(out.p_los - model.p_threshold) < 1e-4
    ok = ~near_threshold
    np.testing.assert_allclose(got[ok, 1], ref[ok, 1], atol=1e-4)
    np.testing.assert_allclose(got[ok, 2], ref[ok, 2], rtol=1e-4)


def test_generated_source_is_dependency_free() -> None:
    header, source = generate_c(random_cascade(), "uwb_fix")
    includes = [line for line in (header + source).splitlines() if line.startswith("#include")]
    assert includes == ['#include <math.h>', '#include "uwb_fix.h"']
    assert "malloc" not in source and "double" not in source
    assert "void uwb_fix(const float features[UWB_FIX_N_FEATURES], uwb_fix_result *out);" in header


def test_export_rejects_a_bad_name(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="C identifier"):
        export_c(random_cascade(), tmp_path, name="9-lives")
