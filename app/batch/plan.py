"""Which runs and methods a batch covers, and which of its (run, method) tasks are already done.

A method is ``<correction>+<estimator>`` as ``oluc report`` names estimates: ``raw`` ranges, the ``oluc``
cascade, or ``ann-fusion`` (raw ranges, the estimates corrected by a trained ANN-fusion net: ``oluc localize
--ann-fusion``), through one of the estimators ``oluc localize --method`` offers. A task is done when its output folder
holds a record whose key (a hash of the method, the run's input files, the model file and the OLUC version) equals
the key computed now: so a changed walk, site, truth or model reruns exactly the tasks it touches.
"""

from __future__ import annotations

import glob
import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from app import installed_version
from calib.errors import InputError
from fusion.estimators import METHODS as ESTIMATORS

log = logging.getLogger(__name__)

CORRECTIONS = ("oluc", "raw", "ann-fusion")
ANN_FUSION = "ann-fusion"
RECORD_FORMAT = "oluc-batch-task/1"
_GLOB_CHARS = set("*?[")
_MEASUREMENT_SUFFIXES = (".csv", ".log")


def method_names() -> tuple[str, ...]:
    """Every method ``oluc batch --method`` accepts, e.g. ``oluc+gtsam`` or ``raw+rls``."""
    return tuple(f"{c}+{e}" for c in CORRECTIONS for e in ESTIMATORS)


def default_methods(*, has_model: bool) -> tuple[str, ...]:
    """The cascade through RLS and the GTSAM smoother (with a model), and raw ranges through both."""
    raw = ("raw+rls", "raw+gtsam")
    return (("oluc+rls", "oluc+gtsam") + raw) if has_model else raw


def split_method(method: str) -> tuple[str, str]:
    """(correction, estimator) of a method name; ValueError for a name not in :func:`method_names`."""
    if method not in method_names():
        raise ValueError(f"unknown batch method {method!r}")
    correction, estimator = method.split("+", 1)
    return correction, estimator


@dataclass(frozen=True)
class RunInput:
    """One walk: its measurements (uwb.csv / uwb.log, or a UWB CSV / recording given alone), the site file and
    the truth trajectory where one exists. ``name`` is the folder the outputs go to under the batch's DIR."""

    name: str
    uwb: Path
    site: Path
    truth: Path | None


@dataclass(frozen=True)
class TaskSpec:
    """What a worker needs for one (run, method): paths only, so that the inputs travel by file system, not
    through the scheduler. model_sha256: the model file's hash, the worker-side cache key."""

    run: RunInput
    method: str
    model: Path | None
    model_sha256: str | None
    out_dir: Path
    key: str
    ann_fusion: Path | None = None  # the ANN-fusion net of an ann-fusion+ method

    @property
    def csv_path(self) -> Path:
        return self.out_dir / f"{self.method}.csv"

    @property
    def tum_path(self) -> Path:
        return self.out_dir / f"{self.method}.tum"

    @property
    def record_path(self) -> Path:
        return self.out_dir / f"{self.method}.json"


def _run_name(path: Path) -> str:
    if path.is_dir():
        return path.resolve().name
    name = path.name
    for suffix in (".uwb.csv", ".uwb.log", ".csv", ".log"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return path.stem


def _run_input(path: Path, site: Path | None) -> RunInput | None:
    """The run at ``path``, or None when it is neither a run directory nor a measurement file. Paths are made
    absolute: the workers of an existing cluster do not share the client's working directory."""
    path = path.absolute()
    site = None if site is None else site.absolute()
    if path.is_dir():
        uwb = next((path / n for n in ("uwb.csv", "uwb.log") if (path / n).exists()), None)
        if uwb is None:
            return None
        own_site = path / "site.toml"
        truth = path / "truth.csv"
        chosen = own_site if own_site.exists() else site
        if chosen is None:
            raise InputError("run directory has no site.toml: give --site", path=path)
        return RunInput(_run_name(path), uwb, chosen, truth if truth.exists() else None)
    if path.is_file() and path.suffix in _MEASUREMENT_SUFFIXES:
        if site is None:
            raise InputError("a UWB CSV or recording given alone needs --site", path=path)
        return RunInput(_run_name(path), path, site, None)
    return None


def _expand(pattern: str) -> list[Path]:
    if _GLOB_CHARS & set(pattern):
        found = sorted(Path(p) for p in glob.glob(pattern))
        if not found:
            raise InputError("no file or directory matches this pattern", path=pattern)
        return found
    p = Path(pattern)
    if not p.exists():
        raise InputError("no such file or directory", path=pattern)
    return [p]


def discover_runs(patterns: Sequence[str], *, site: Path | None = None) -> list[RunInput]:
    """The runs named by paths and glob patterns, in order, each once. A path named explicitly must be a run;
    a glob's matches that are not runs (a README, an output folder) are skipped. Two runs of one name collide in
    the output folder, so they are an error."""
    runs: dict[str, RunInput] = {}
    seen: set[Path] = set()
    for pattern in patterns:
        paths = _expand(pattern)
        matched = 0
        for p in paths:
            if p.resolve() in seen:
                matched += 1
                continue
            run = _run_input(p, site)
            if run is None:
                if len(paths) == 1 and not (_GLOB_CHARS & set(pattern)):
                    raise InputError("neither a run directory (uwb.csv or uwb.log inside) nor a UWB CSV or "
                                     "recording", path=p)
                log.info("skipping %s: not a run", p)
                continue
            if run.name in runs:
                raise InputError(f"two runs are called '{run.name}' (also {runs[run.name].uwb.parent}); their "
                                 "outputs would collide", path=p)
            seen.add(p.resolve())
            runs[run.name] = run
            matched += 1
        if not matched:
            raise InputError("this pattern matches no run directory", path=pattern)
    return list(runs.values())


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def task_key(run: RunInput, method: str, model_sha256: str | None, hashes: dict[Path, str], *,
             ann_fusion: Path | None = None) -> str:
    """The content hash a finished task's record carries. ``hashes``: file hashes already computed (a site file
    shared by many runs is read once). ``ann_fusion``: the net of an ann-fusion+ method (its hash is part of the
    key of those methods only, so the others' keys stay what they were)."""
    def h(p: Path | None) -> str | None:
        if p is None:
            return None
        if p not in hashes:
            hashes[p] = file_sha256(p)
        return hashes[p]

    uses_model = split_method(method)[0] == "oluc"
    body = {"format": RECORD_FORMAT, "oluc": installed_version(), "method": method, "uwb": h(run.uwb),
            "site": h(run.site), "truth": h(run.truth), "model": model_sha256 if uses_model else None}
    if split_method(method)[0] == ANN_FUSION:
        body["ann_fusion"] = h(ann_fusion)
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def plan_tasks(runs: Sequence[RunInput], methods: Sequence[str], out_dir: Path, *,
               model: Path | None = None, ann_fusion: Path | None = None) -> list[TaskSpec]:
    """One task per (run, method), in that order."""
    for m in methods:
        split_method(m)
    if model is None and any(split_method(m)[0] == "oluc" for m in methods):
        raise InputError("the oluc+ methods need the cascade: give --model", column="--method")
    if ann_fusion is None and any(split_method(m)[0] == ANN_FUSION for m in methods):
        raise InputError("the ann-fusion+ methods need a trained net: give --ann-fusion", column="--method")
    if model is not None and not model.is_file():
        raise InputError("model file not found", path=model)
    if ann_fusion is not None:
        if not ann_fusion.is_file():
            raise InputError("ANN-fusion net not found", path=ann_fusion)
        ann_fusion = ann_fusion.absolute()
    model_sha = file_sha256(model) if model is not None else None
    model = None if model is None else model.absolute()
    out_dir = out_dir.absolute()
    hashes: dict[Path, str] = {}
    tasks = []
    for run in runs:
        for m in methods:
            uses_model = split_method(m)[0] == "oluc"
            net = ann_fusion if split_method(m)[0] == ANN_FUSION else None
            tasks.append(TaskSpec(run, m, model if uses_model else None, model_sha if uses_model else None,
                                  out_dir / run.name, task_key(run, m, model_sha, hashes, ann_fusion=net), net))
    return tasks


def finished_record(task: TaskSpec) -> dict | None:
    """The record of ``task`` if it already finished with these inputs, else None (missing, stale or unreadable
    records mean: run it again)."""
    try:
        record = json.loads(task.record_path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        log.warning("%s: unreadable (%s); running the task again", task.record_path, exc)
        return None
    if not isinstance(record, dict) or record.get("key") != task.key:
        return None
    if not (task.csv_path.is_file() and task.tum_path.is_file()):
        return None
    return record
