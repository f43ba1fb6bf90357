"""``oluc demo``: the whole product end to end on simulated data, written as a user would run it.

Simulate the lab sessions, label them from the Motive export (clock aligned automatically), train the cascade and
the stationary-ANN baseline, localize the venue walks and the office loop with every method and both estimators,
and write one report. Each step is the same ``oluc`` sub-command a user would type, run in-process.
"""

from __future__ import annotations

import contextlib
import logging
import shlex
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from app.cli import run_captured
from calib.io.atomic import make_dirs, write_text_atomic
from calib.io.trajectory import read_trajectory, write_trajectory
from fusion.estimators import get_estimator

log = logging.getLogger(__name__)

# How each lab session is labelled: the paper labels its LoS session LoS throughout; the NLoS session's obstacles are
# in its site file, so the geometry says which ranges they block.
LAB_SCENARIOS = {"lab-los": "0", "lab-nlos": "geometry"}
VENUES = tuple(f"venue-{shape}-{k}" for shape in ("line", "rectangle", "lemniscate") for k in (1, 2, 3))
LOOP = "office-loop"


@dataclass(frozen=True)
class Method:
    """One way of turning a run's ranges into a trajectory: a correction and the localize options it needs."""

    correction: str
    estimator: str
    args: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        get_estimator(self.estimator)  # a name the registry (``oluc localize --method``) knows

    @property
    def name(self) -> str:
        return f"{self.correction}+{self.estimator}"


@dataclass
class DemoResult:
    out: Path
    report: Path
    runs: list[Path] = field(default_factory=list)
    commands: list[str] = field(default_factory=list)  # every oluc command run, for the report's provenance
    seconds: dict[str, float] = field(default_factory=dict)


@contextlib.contextmanager
def _quiet(logger_name: str) -> Iterator[None]:
    """Warnings only as errors while the block runs: the cascade warns on every file whose inputs leave its
    training domain, which the demo's many localize calls would repeat screenfuls of."""
    lg = logging.getLogger(logger_name)
    before = lg.level
    lg.setLevel(logging.ERROR)
    try:
        yield
    finally:
        lg.setLevel(before)


def methods(models_dir: Path, lab_labels: Sequence[Path]) -> list[Method]:
    oluc = ("--model", str(models_dir / "oluc.json"))
    return [
        Method("raw", "rls"),
        Method("raw", "gtsam"),
        Method("offset", "rls", ("--offset-from", *map(str, lab_labels))),
        Method("pm6", "rls", ("--pm-threshold-db", "6")),
        Method("stationary-ann", "rls", ("--model", str(models_dir / "stationary.json"))),
        Method("oluc", "rls", oluc),
        Method("oluc", "gtsam", oluc),
    ]


def _ann_fusion(runs: Sequence[Path], loop_run: Path, models_dir: Path) -> None:
    """The paper's ANN fusion: a net from raw+RLS positions to mocap positions, trained on the venue walks (and
    scored there, as the paper did), then applied to the unseen office loop."""
    from app import ann_fusion
    from models.ann_fusion import train_ann_fusion

    xs, ys = zip(*(ann_fusion.pairs(read_trajectory(run / "estimates" / "raw+rls.csv"),
                                    read_trajectory(run / "truth.csv")) for run in runs))
    net = train_ann_fusion(np.vstack(xs), np.vstack(ys))
    net.save(models_dir / "ann_fusion.npz")
    for run in [*runs, loop_run]:
        est = read_trajectory(run / "estimates" / "raw+rls.csv")
        write_trajectory(ann_fusion.apply(net, est), run / "estimates" / "ann-fusion+rls.csv")


# Sessions of 2 minutes keep the whole demo within a few minutes on a 2-core machine; the benchmarks and the
# acceptance figures use the scenarios' own 5-minute sessions.
DEMO_MINUTES = 2.0


def run_demo(
    out: Path, *, seed: int = 0, minutes: float | None = DEMO_MINUTES, venues: Sequence[str] = VENUES
) -> DemoResult:
    """Everything the demo does; returns where the report is. ``minutes`` sets every simulated session's length
    (None: the scenarios' own)."""
    res = DemoResult(out, out / "report.html")
    sim, models_dir = out / "sim", out / "models"
    make_dirs(models_dir)
    dur = () if minutes is None else ("--minutes", str(minutes))

    def oluc(argv: Sequence) -> None:
        res.commands.append(shlex.join(["oluc", *map(str, argv)]))
        run_captured(argv)

    def step(name: str) -> None:
        res.seconds[name] = time.perf_counter()
        print(f"[demo] {name} ...", flush=True)

    def done(name: str) -> None:
        res.seconds[name] = round(time.perf_counter() - res.seconds[name], 2)

    step("simulate lab sessions")
    for k, sc in enumerate(LAB_SCENARIOS):
        oluc(["simulate", sc, "--out", sim / sc, "--seed", seed + k, *dur])
    # The stationary set keeps its own length: each tape-measured placement needs its dwell time.
    oluc(["simulate", "lab-stationary", "--out", sim / "lab-stationary", "--seed", seed + len(LAB_SCENARIOS)])
    done("simulate lab sessions")

    step("label lab sessions from mocap")
    lab_labels = []
    for sc, nlos in LAB_SCENARIOS.items():
        run = sim / sc
        f = run / "labels.mocap.uwb.csv"
        oluc(["calib", "labels", "--mocap", run / "mocap.csv", "--uwb", run / "uwb.log",
              "--site", run / "site.toml", "--out", f, "--nlos", nlos])
        lab_labels.append(f)
    done("label lab sessions from mocap")

    step("train cascade and stationary-ANN")
    oluc(["train", *lab_labels, "--out", models_dir / "oluc.json", "--seed", seed])
    oluc(["train", sim / "lab-stationary" / "labels.uwb.csv", "--out", models_dir / "stationary.json",
          "--seed", seed])
    done("train cascade and stationary-ANN")

    step("simulate evaluation walks")
    runs = []
    for k, sc in enumerate((*venues, LOOP)):
        oluc(["simulate", sc, "--out", sim / sc, "--seed", seed + 100 + k, *dur])
        runs.append(sim / sc)
    done("simulate evaluation walks")

    step("localize with every method")
    with _quiet("models"):
        for run in runs:
            for m in methods(models_dir, lab_labels):
                oluc(["localize", run / "uwb.log", "--site", run / "site.toml", "--method", m.estimator,
                      "--out", run / "estimates" / f"{m.name}.csv", *m.args])
            oluc(["correct", "--model", models_dir / "oluc.json", run / "uwb.log",
                  "--out", run / "corrected.uwb.csv"])
    _ann_fusion(runs[:-1], runs[-1], models_dir)
    res.commands.append("# ann-fusion+rls: app.demo._ann_fusion, a net from raw+rls to truth on the venue walks")
    done("localize with every method")

    step("report")
    commands = out / "commands.txt"
    write_text_atomic(commands, "\n".join(res.commands) + "\n")
    oluc(["report", *runs, sim / "lab-los" / "labels.mocap.uwb.csv", "--out", res.report,
          "--title", "OLUC demo: simulated venue walks and office loop", "--commands", commands,
          "--model", models_dir / "oluc.json", "--model", models_dir / "stationary.json"])
    done("report")
    res.runs = runs
    return res
