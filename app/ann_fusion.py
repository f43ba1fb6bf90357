"""The ANN-fusion baseline of ``oluc localize`` (the paper's ref. [41]): a network from an estimator's positions to
the truth, applied to the track the estimator gives for this walk.

It lives in app, not in fusion: the network is a model (:mod:`models.ann_fusion`), and fusion does not import
models. The net is either a trained one (``--ann-fusion NET``) or trained here on walks with truth
(``--ann-fusion-from RUN...``), each localized by the same method and range options as the walk it is applied to,
so that it learns to correct what it is given.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError
from calib.io.trajectory import Trajectory, read_truth
from models.ann_fusion import AnnFusion, pair_with_truth, train_ann_fusion

log = logging.getLogger(__name__)

# What localizes one walk from its parsed arguments: app.commands.localize's compute step, passed in so that this
# module does not import the command that imports it.
Localize = Callable[[argparse.Namespace], Trajectory]


def add_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("position baseline (ANN fusion, the paper's ref. [41])")
    x = g.add_mutually_exclusive_group()
    x.add_argument("--ann-fusion", metavar="NET",
                   help="correct the estimates' x, y with this trained ANN-fusion net (.npz, e.g. the demo's "
                        "models/ann_fusion.npz, or one --ann-fusion-save wrote); z passes through, the estimator's "
                        "covariances are not written (they do not describe the corrected positions)")
    x.add_argument("--ann-fusion-from", nargs="+", metavar="RUN",
                   help="train the ANN-fusion net on these run directories (uwb, site.toml, truth.csv), each "
                        "localized by this --method and range options, then correct this walk's estimates with it")
    g.add_argument("--ann-fusion-save", metavar="NET", help="also save the net --ann-fusion-from trained (.npz)")


def check_options(args: argparse.Namespace) -> None:
    if getattr(args, "ann_fusion_save", None) and not getattr(args, "ann_fusion_from", None):
        raise InputError("--ann-fusion-save saves the net --ann-fusion-from trains: give --ann-fusion-from")


def _run_files(run: str) -> tuple[Path, Path]:
    """(site.toml, truth.csv) of a training run directory, both required."""
    d = Path(run)
    if not d.is_dir():
        raise InputError("--ann-fusion-from takes run directories (uwb, site.toml, truth.csv)", path=run)
    site, truth = d / "site.toml", d / "truth.csv"
    for f in (site, truth):
        if not f.is_file():
            raise InputError(f"a training run for --ann-fusion-from needs {f.name}", path=run)
    return site, truth


def pairs(est: Trajectory, truth: Trajectory) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(estimate, truth) pairs, tag by tag where both trajectories carry tags."""
    if est.tag is None or truth.tag is None:
        return pair_with_truth(est.t_s, est.p_site, truth.t_s, truth.p_site)
    xs, ys = [], []
    for tag in dict.fromkeys(est.tag.tolist()):
        e, tr = est.for_tag(tag), truth.for_tag(tag)
        if len(tr) >= 2:
            x, y = pair_with_truth(e.t_s, e.p_site, tr.t_s, tr.p_site)
            xs.append(x)
            ys.append(y)
    if not xs:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.vstack(xs), np.vstack(ys)


def train_from_runs(args: argparse.Namespace, localize: Localize) -> AnnFusion:
    """The net trained on ``args.ann_fusion_from``, each run localized as ``args`` say for this walk."""
    xs, ys = [], []
    for run in args.ann_fusion_from:
        site, truth_path = _run_files(run)
        one = argparse.Namespace(**{**vars(args), "uwb": run, "site": str(site), "ann_fusion": None,
                                    "ann_fusion_from": None, "ann_fusion_save": None, "height_from": None})
        x, y = pairs(localize(one), read_truth(truth_path))
        log.info("ANN fusion: %d pairs from %s", len(x), run)
        xs.append(x)
        ys.append(y)
    x_all, y_all = np.vstack(xs), np.vstack(ys)
    if len(x_all) < 10:
        raise InputError(f"--ann-fusion-from: only {len(x_all)} estimates lie within the truth's time span (10 "
                         "needed)", path=args.ann_fusion_from[0])
    net = train_ann_fusion(x_all, y_all)
    if args.ann_fusion_save:
        net.save(args.ann_fusion_save)
    return net


def ann_fusion_net(args: argparse.Namespace, localize: Localize) -> tuple[AnnFusion, dict] | None:
    """The net ``args`` ask for and its summary entry, or None where no ANN-fusion option is given."""
    if getattr(args, "ann_fusion", None):
        return AnnFusion.load(args.ann_fusion), {"net": str(args.ann_fusion)}
    if getattr(args, "ann_fusion_from", None):
        net = train_from_runs(args, localize)
        return net, {"trained_on": [str(r) for r in args.ann_fusion_from], "saved": args.ann_fusion_save}
    return None


def apply(net: AnnFusion, traj: Trajectory) -> Trajectory:
    """The estimates with the net's horizontal correction; the estimator's covariances no longer describe the
    corrected positions, so they are not kept."""
    return Trajectory(traj.t_s, net.predict(traj.p_site), None, traj.tag)
