"""The packages keep small functions: none over 100 lines, none with more than 8 positional parameters."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("app", "calib", "fusion", "models")
MAX_LINES = 100
MAX_POSITIONAL = 8


def _functions(path: Path) -> list[ast.FunctionDef | ast.AsyncFunctionDef]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    return [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]


def _positional(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    """Positional parameters, not counting a method's self/cls (keyword-only ones are free)."""
    params = [*fn.args.posonlyargs, *fn.args.args]
    if params and params[0].arg in ("self", "cls"):
        params = params[1:]
    return len(params)


def _sources() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def shape_violations(paths: list[Path]) -> list[str]:
    out = []
    for path in paths:
        for fn in _functions(path):
            where = f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}:{fn.lineno} {fn.name}"
            n_lines = (fn.end_lineno or fn.lineno) - fn.lineno + 1
            if n_lines > MAX_LINES:
                out.append(f"{where}: {n_lines} lines (at most {MAX_LINES})")
            if _positional(fn) > MAX_POSITIONAL:
                out.append(f"{where}: {_positional(fn)} positional parameters (at most {MAX_POSITIONAL})")
    return out


def test_the_packages_have_sources() -> None:
    assert len(_sources()) > 50


def test_no_long_function_and_no_long_positional_list() -> None:
    assert shape_violations(_sources()) == []


@pytest.mark.parametrize(("body", "expected"), [
    ("def f(a, b, c, d, e, f, g, h, i):\n    pass\n", "9 positional parameters"),
    ("def f():\n" + "    x = 1\n" * 100, "101 lines"),
])
def test_the_check_catches_a_violation(tmp_path: Path, body: str, expected: str) -> None:
    src = tmp_path / "bad.py"
    src.write_text(body, encoding="utf-8")
    (found,) = shape_violations([src])
    assert expected in found


def test_keyword_only_options_and_self_do_not_count(tmp_path: Path) -> None:
    src = tmp_path / "ok.py"
    src.write_text("class C:\n    def m(self, a, b, c, d, e, f, g, h, *, i, j, k):\n        pass\n", encoding="utf-8")
    assert shape_violations([src]) == []
