"""What ``oluc report`` is given: run directories, trajectory CSVs and UWB CSVs, told apart by layout and header,
and the methods' scores against truth."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calib.errors import InputError
from calib.io.inputfile import open_regular
from calib.io.site import Site, read_site
from calib.io.trajectory import Trajectory, read_trajectory, read_truth
from fusion.metrics import bias_reduction_rate, interpolate_truth, position_errors, score

# A walk "closes" when its truth at the estimate's first and last time is this close (2-D): only then is the
# distance between the estimate's start and end an error rather than the walk's own shape.
LOOP_CLOSED_M = 0.5

RUN_LAYOUT = f"""\
inputs, told apart by what they are:
  RUN/                 a run directory: every trajectory CSV under RUN/estimates/ (OLUC's, named
                       <correction>+<estimator>.csv, e.g. oluc+gtsam.csv) and RUN/baselines/ (other systems')
                       is scored against RUN/truth.csv inside RUN/site.toml's [eval] window_s; RUN/corrected.uwb.csv
                       (p_los, from `oluc correct`) and RUN/labels.uwb.csv (true class and range) draw the class
                       timeline, confusion matrix, calibration curve and per-anchor bias
  TRAJ.csv             a trajectory CSV (t,x,y,z): scored against --truth, else the truth.csv of the run it lies in
                       (RUN/estimates/TRAJ.csv) or beside it; files sharing one truth are compared in one section
  DATA.uwb.csv         a labelled UWB CSV (true_range_m, nlos): raw against true range, per-anchor bias against
                       distance, PM against distance, range/FPPL/RSS per class
loop-closure error (start-to-end distance of the estimate) is reported only for walks whose truth starts and ends
within {LOOP_CLOSED_M} m (truth at the estimate's first and last time), or for every walk with --loop"""


@dataclass(frozen=True)
class MethodResult:
    name: str
    traj: Trajectory
    rmse_2d_m: float | None
    rmse_3d_m: float | None
    mean_2d_m: float | None
    p95_2d_m: float | None
    loop_closure_m: float | None
    # 1 - mean 2-D error / mean 2-D error of raw ranges with the same estimator (BRIEF's "bias reduction rate").
    mean_2d_reduction: float | None
    t_err_s: np.ndarray
    err_2d_m: np.ndarray
    truth_gap_m: float | None  # 2-D distance between truth at this estimate's first and last time
    path: Path | None = None


@dataclass
class RunResult:
    name: str
    path: Path | None  # the run directory, where there is one
    site: Site | None
    truth: Trajectory | None
    methods: list[MethodResult] = field(default_factory=list)
    loop_forced: bool = False


def input_kind(path: Path) -> str:
    """``run``, ``trajectory`` or ``measurements``, from the layout and the CSV header."""
    if path.is_dir():
        return "run"
    if path.suffix == ".log":
        return "measurements"
    try:
        with open_regular(path) as fh:
            header = {c.strip() for c in fh.readline().decode("latin-1").split(",")}
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", path=path) from None
    if "anchor" in header:
        return "measurements"
    if {"t", "x", "y", "z"} <= header:
        return "trajectory"
    raise InputError("neither a trajectory CSV (header t,x,y,z) nor a UWB CSV (header with anchor, range_m); "
                     "see oluc report --help", path=path, line=1)


def truth_gap_m(truth: Trajectory, t_start_s: float, t_end_s: float) -> float:
    p, _ = interpolate_truth(truth, np.array([t_start_s, t_end_s]))
    return float(np.hypot(*(p[1, :2] - p[0, :2])))


def _score_one(name: str, traj: Trajectory, run: RunResult, path: Path | None) -> MethodResult:
    if len(traj) == 0:
        raise InputError("holds no estimates (a header only): nothing to report", path=path)
    try:
        return _scored(name, traj, run, path)
    except InputError as exc:
        if exc.path is not None:
            raise
        raise InputError(exc.reason, path=path) from None


def _scored(name: str, traj: Trajectory, run: RunResult, path: Path | None) -> MethodResult:
    truth, window = run.truth, (run.site.eval_window_s if run.site is not None else None)
    gap = truth_gap_m(truth, traj.t_s[0], traj.t_s[-1]) if truth is not None and len(traj) else None
    loop = run.loop_forced or (gap is not None and gap <= LOOP_CLOSED_M)
    if truth is None and not loop:
        return MethodResult(name, traj, None, None, None, None, None, None, np.zeros(0), np.zeros(0), gap, path)
    s = score(traj, truth, window_s=window, loop=loop)
    t_err, e2 = (position_errors(traj, truth, window_s=window)[:2] if truth is not None else (np.zeros(0), np.zeros(0)))
    return MethodResult(name, traj, s.rmse_2d_m, s.rmse_3d_m, s.mean_2d_m, s.p95_2d_m, s.loop_closure_m, None,
                        t_err, e2, gap, path)


def _estimator_of(name: str) -> str | None:
    return name.split("+", 1)[1] if "+" in name else None


def score_methods(run: RunResult, named: Sequence[tuple[str, Trajectory, Path | None]]) -> RunResult:
    """Score every trajectory and each one's reduction of mean 2-D error against raw ranges, same estimator."""
    scored = [_score_one(n, t, run, p) for n, t, p in named]
    means = {m.name: m.mean_2d_m for m in scored}
    for m in scored:
        est = _estimator_of(m.name)
        ref = means.get(f"raw+{est}") if est else None
        red = None
        if ref and m.mean_2d_m is not None and not m.name.startswith("raw+"):
            red = bias_reduction_rate(m.mean_2d_m, ref)
        run.methods.append(MethodResult(**{**m.__dict__, "mean_2d_reduction": red}))
    return run


def _method_name(f: Path) -> str:
    return f"authors {f.stem}" if f.parent.name == "baselines" else f.stem


def _read_optional(run_dir: Path) -> tuple[Site | None, Trajectory | None]:
    site = read_site(run_dir / "site.toml") if (run_dir / "site.toml").exists() else None
    truth = read_truth(run_dir / "truth.csv") if (run_dir / "truth.csv").exists() else None
    return site, truth


def load_run(run_dir: Path, *, loop: bool = False) -> RunResult:
    files = sorted((run_dir / "estimates").glob("*.csv")) + sorted((run_dir / "baselines").glob("*.csv"))
    if not files:
        raise InputError("run directory has no estimates/*.csv or baselines/*.csv to report (a trajectory CSV "
                         "can be given by itself; see oluc report --help)", path=run_dir)
    site, truth = _read_optional(run_dir)
    run = RunResult(run_dir.name, run_dir, site, truth, loop_forced=loop)
    return score_methods(run, [(_method_name(f), read_trajectory(f), f) for f in files])


def _context_of(traj_file: Path) -> Path | None:
    """The run directory a trajectory file belongs to: the one holding its estimates/ or baselines/, else its own
    folder when that holds a truth.csv."""
    parent = traj_file.resolve().parent
    if parent.name in ("estimates", "baselines") and (parent.parent / "truth.csv").exists():
        return parent.parent
    if (parent / "truth.csv").exists() and traj_file.name != "truth.csv":
        return parent
    return None


def load_trajectories(files: list[Path], *, truth_file: Path | None = None, site_file: Path | None = None,
                      loop: bool = False) -> list[RunResult]:
    """Trajectory files, grouped by the truth they are scored against (one report section each)."""
    groups: dict[Path | None, list[Path]] = {}
    for f in files:
        groups.setdefault(None if truth_file is not None else _context_of(f), []).append(f)
    runs = []
    for ctx, members in groups.items():
        site, truth = _read_optional(ctx) if ctx is not None else (None, None)
        if truth_file is not None:
            truth = read_truth(truth_file)
        if site_file is not None:
            site = read_site(site_file)
        name = ctx.name if ctx is not None else (truth_file.stem if truth_file is not None else "trajectories")
        run = RunResult(name, ctx, site, truth, loop_forced=loop)
        names = [_method_name(f) for f in members]
        named = [(n if names.count(n) == 1 else f"{f.parent.name}/{n}", read_trajectory(f), f)
                 for n, f in zip(names, members)]
        runs.append(score_methods(run, named))
    return runs
