"""Import a script of bench/ as a module, for tests that run a benchmark's chain on a small case."""

from __future__ import annotations

import functools
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

BENCH_DIR = Path(__file__).resolve().parents[1] / "bench"


@functools.cache
def load_bench(name: str) -> ModuleType:
    """bench/<name>.py, imported once."""
    spec = importlib.util.spec_from_file_location(name, BENCH_DIR / f"{name}.py")
    if spec is None or spec.loader is None:
        raise ImportError(f"no benchmark {name} in {BENCH_DIR}")
    mod = importlib.util.module_from_spec(spec)
    # dataclasses resolve their module through sys.modules while the class is built
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod
