"""Synthetic labelled static links and random cascades, for tests and benchmarks (not a radio model: issue 3 writes that).

Each link has a true range, a class and its own offsets; its rows repeat the link with small jitter, as the rows of
one static link do in real data. LoS: PM of 0.5-4 dB and a small range-dependent bias. NLoS: PM of 6-20 dB and a
larger bias that grows with PM. Seeded, so every call with the same arguments gives the same table.
"""

from __future__ import annotations

import numpy as np

from calib.records.measurement import UwbTable
from models.cascade import CascadeModel, Regressor
from models.features import Standardizer
from models.infer import Mlp


def synthetic_links(
    *,
    n_links: int = 60,
    rows_per_link: int = 40,
    nlos_share: float = 0.6,
    n_anchors: int = 6,
    seed: int = 0,
) -> UwbTable:
    """A labelled table of ``n_links * rows_per_link`` rows with ``group`` = link id."""
    if n_links < 1 or rows_per_link < 1 or not 0.0 <= nlos_share <= 1.0 or n_anchors < 1:
        raise ValueError("need >= 1 link, row and anchor, and an NLoS share in [0, 1]")
    rng = np.random.default_rng(seed)
    link_nlos = rng.random(n_links) < nlos_share
    link_range = rng.uniform(1.0, 20.0, n_links)
    link_anchor = rng.integers(0, n_anchors, n_links)
    link_pm = np.where(link_nlos, rng.uniform(6.0, 20.0, n_links), rng.uniform(0.5, 4.0, n_links))
    link_off = rng.normal(0.0, 0.03, n_links)
    li = np.repeat(np.arange(n_links), rows_per_link)
    n = len(li)
    d = link_range[li]
    nl = link_nlos[li]
    rss = -78.0 - 20.0 * np.log10(d / 5.0) - np.where(nl, 3.0, 0.0) + rng.normal(0.0, 0.7, n)
    pm = link_pm[li] + rng.normal(0.0, 0.5, n)
    fppl = rss - pm
    bias = np.where(nl, 0.05 + 0.025 * link_pm[li], -0.05 + 0.006 * d) + link_off[li] + rng.normal(0.0, 0.04, n)
    return UwbTable.from_arrays(
        anchor=[f"A{a}" for a in link_anchor[li]],
        range_m=d + bias,
        rss_dbm=rss,
        fppl_dbm=fppl,
        true_range_m=d,
        nlos=nl.astype(np.int8),
        group=[f"L{i}" for i in li],
        prf_mhz=np.full(n, 64.0),
        extra={"channel": ["5"] * n},
        source="synthetic",
    )


def random_mlp(rng: np.random.Generator, n_in: int, units: tuple[int, ...], activations: tuple[str, ...],
               *, scale: float = 1.0) -> Mlp:
    """An Mlp with Gaussian weights (std ``scale`` / sqrt(fan-in)): for checks of inference paths."""
    dims = (n_in, *units, 1)
    return Mlp(
        weights=tuple(rng.normal(0.0, scale / np.sqrt(a), size=(a, b)) for a, b in zip(dims[:-1], dims[1:])),
        biases=tuple(rng.normal(0.0, 0.3, size=b) for b in dims[1:]),
        activations=tuple(activations),
    )


def _sharpen(net: Mlp, factor: float) -> Mlp:
    """The network's output times ``factor``, shifted to 0 at the mean input (so both classes occur)."""
    at_mean = net.forward(np.zeros((1, net.n_in)))[0]
    return Mlp(net.weights[:-1] + (net.weights[-1] * factor,),
               net.biases[:-1] + ((net.biases[-1] - at_mean) * factor,), net.activations)


def random_cascade(
    *,
    features: tuple[str, ...] = ("range_m", "rss_dbm", "fppl_dbm", "pm_db"),
    lanann_members: int = 1,
    los_members: int = 1,
    nlos_members: int = 3,
    combine: str = "routed",
    target: str = "bias",
    seed: int = 0,
) -> CascadeModel:
    """An untrained cascade with Table I architectures, the default ensemble sizes and random weights (for checks
    and timings of inference, the model file and the C export)."""
    rng = np.random.default_rng(seed)
    nf = len(features)
    means = {"range_m": 8.0, "rss_dbm": -85.0, "fppl_dbm": -92.0, "pm_db": 7.0}
    stds = {"range_m": 4.0, "rss_dbm": 5.0, "fppl_dbm": 7.0, "pm_db": 5.0}
    std = Standardizer(np.array([means[f] for f in features]), np.array([stds[f] for f in features]))

    def regressor(units: int, members: int, out_mean: float, out_std: float) -> Regressor:
        return Regressor(
            nets=tuple(random_mlp(rng, nf, (units,) * 3, ("relu",) * 3) for _ in range(members)),
            sigma_net=random_mlp(rng, nf, (8,), ("tanh",), scale=0.3),
            target=target,  # type: ignore[arg-type]
            out_mean=out_mean if target == "bias" else 8.0,
            out_std=out_std if target == "bias" else 4.0,
            log_sigma_offset=float(np.log(out_std)),
            sigma_m=out_std,
        )

    return CascadeModel(
        features=features,
        standardizer=std,
        lanann=tuple(_sharpen(random_mlp(rng, nf, (10, 10), ("sigmoid", "sigmoid"), scale=2.0), 10.0)
                     for _ in range(lanann_members)),
        regressors={"los": regressor(11, los_members, -0.07, 0.1), "nlos": regressor(18, nlos_members, 0.22, 0.38)},
        combine=combine,  # type: ignore[arg-type]
        baselines={
            "constant_offset": {"global_m": 0.1, "class_m": {"los": -0.07, "nlos": 0.22}, "anchor_m": {},
                                "class_anchor_m": {"los": {}, "nlos": {}}},
            "pm_tuned_threshold_db": 3.0,
        },
        info={"data_sha256": "0" * 64},
    )
