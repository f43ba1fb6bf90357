"""Training: it learns a synthetic cascade, is seeded, stops early, searches a grid, trains one-class data."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from calib.errors import InputError
from models.synthetic import synthetic_links
from models.train import train_cascade
from models.training.config import LANANN_DEFAULT, LBCANN_DEFAULT, NBCANN_DEFAULT, NetConfig, TrainConfig
from models.training.cv import cross_validate
from models.training.grid import grid_configs


def fast(config: TrainConfig = TrainConfig(), **kw) -> TrainConfig:
    def f(c: NetConfig) -> NetConfig:
        return replace(c, max_epochs=40, patience=8, **kw)

    return replace(config, lanann=f(config.lanann), lbcann=f(config.lbcann), nbcann=f(config.nbcann),
                   sigma=f(config.sigma))


@pytest.fixture(scope="module")
def table():
    return synthetic_links(n_links=60, rows_per_link=25, seed=0)


@pytest.fixture(scope="module")
def trained(table):
    return train_cascade(table, config=fast(), seed=0)


def test_defaults_follow_table_i() -> None:
    assert (LANANN_DEFAULT.layers, LANANN_DEFAULT.units, LANANN_DEFAULT.activation) == (2, 10, "sigmoid")
    assert (LANANN_DEFAULT.lr, LANANN_DEFAULT.batch_size) == (0.05, 256)
    assert (LBCANN_DEFAULT.layers, LBCANN_DEFAULT.units, LBCANN_DEFAULT.activation) == (3, 11, "relu")
    assert (NBCANN_DEFAULT.layers, NBCANN_DEFAULT.units) == (3, 18)
    assert LBCANN_DEFAULT.lr == NBCANN_DEFAULT.lr == 0.025 and LBCANN_DEFAULT.batch_size == 512


def test_learns_the_synthetic_cascade(trained) -> None:
    test = trained.figures["test"]
    assert test["accuracy"] > 0.95
    # each regressor beats raw ranges and the constant offset of its class on held-out links
    assert test["lbcann_rmse_los_m"] < test["raw_rmse_los_m"]
    assert test["nbcann_rmse_nlos_m"] < 0.5 * test["baselines"]["offset_class"]["rmse_nlos_m"]
    assert test["rmse_nlos_m"] < 0.5 * test["raw_rmse_nlos_m"]
    info = trained.model.info
    assert len(info["data_sha256"]) == 64 and info["split"]["kind"] == "grouped"
    assert set(info["versions"]) >= {"oluc", "numpy", "torch", "python"}
    assert info["metrics"]["test"]["n"] == test["n"]
    assert trained.model.domain is not None and trained.model.domain.channels == ("5",)


def test_a_network_can_read_a_subset_of_the_features(table) -> None:
    cfg = fast(members=1)
    cfg = replace(cfg, nbcann=replace(cfg.nbcann, inputs=("rss_dbm", "fppl_dbm", "pm_db")))
    model = train_cascade(table, config=cfg).model
    i_range = model.features.index("range_m")
    for net in (*model.regressors["nlos"].nets, model.regressors["nlos"].sigma_net):
        assert np.all(net.weights[0][i_range] == 0.0)
        assert np.any(net.weights[0][model.features.index("pm_db")] != 0.0)
    assert np.any(model.regressors["los"].nets[0].weights[0][i_range] != 0.0)
    with pytest.raises(ValueError, match="subset"):
        NetConfig(layers=1, units=2, activation="relu", lr=0.1, batch_size=8, inputs=("snr",))


def test_early_stopping_stops_before_the_epoch_limit(trained) -> None:
    nets = trained.model.info["networks"]
    for name in ("lanann", "lbcann", "nbcann"):
        for epochs, best in zip(nets[name]["epochs"], nets[name]["best_epoch"]):
            assert best <= epochs and (epochs < 40 or best >= 32)
    assert len(trained.model.regressors["nlos"].nets) == NBCANN_DEFAULT.members


def test_training_is_deterministic(table) -> None:
    cfg = fast(members=1)
    a = train_cascade(table, config=cfg, seed=3).model
    b = train_cascade(table, config=cfg, seed=3).model
    for x, y in zip(a.lanann[0].weights, b.lanann[0].weights):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(a.regressors["los"].nets[0].weights, b.regressors["los"].nets[0].weights):
        np.testing.assert_array_equal(x, y)
    assert a.info["data_sha256"] == b.info["data_sha256"]


@pytest.mark.slow
def test_two_workers_give_the_same_model() -> None:
    small = synthetic_links(n_links=30, rows_per_link=8, seed=4)
    cfg = fast(members=1)
    a = train_cascade(small, config=cfg, seed=1, workers=1).model
    b = train_cascade(small, config=cfg, seed=1, workers=2).model
    for x, y in zip(a.regressors["nlos"].nets[0].weights, b.regressors["nlos"].nets[0].weights):
        np.testing.assert_array_equal(x, y)


def test_sigma_is_calibrated_on_the_validation_rows(trained) -> None:
    val = trained.figures["validation"]["sigma"]
    # the scale is fitted so that validation residuals have unit variance in sigma units
    for name in ("lbcann_los", "nbcann_nlos"):
        assert 0.55 < val[name]["within_1sigma"] < 0.85
        assert val[name]["within_2sigma"] > 0.85


def test_direct_range_target_and_a_reduced_feature_set(table) -> None:
    res = train_cascade(table, config=replace(fast(members=1), target="range", features=("range_m", "rss_dbm")))
    assert res.model.features == ("range_m", "rss_dbm")
    assert res.model.regressors["los"].target == "range"
    assert res.figures["test"]["rmse_all_m"] is not None


def test_one_class_data_trains_that_class_only() -> None:
    """All-LoS data (RCV, IIoT20): no LaNANN to train; the model calls every range LoS and corrects it with the
    LoS regressor, which beats the raw range on held-out links; cross-validation works the same way."""
    los_only = synthetic_links(n_links=40, rows_per_link=20, nlos_share=0.0, seed=0)
    res = train_cascade(los_only, config=fast(members=1), seed=0)
    m = res.model
    assert "lanann" not in m.info["networks"] and "one_class" in m.info
    out = m.predict(m.table_features(los_only))
    assert np.all(out.p_los > 1 - 1e-12)
    np.testing.assert_allclose(out.range_m, out.range_los_m)
    test = res.figures["test"]
    assert test["rmse_nlos_m"] is None and test["rmse_los_m"] < test["raw_rmse_los_m"]
    cv = cross_validate(los_only, k=3, config=fast(members=1), seed=0)
    assert cv["accuracy"] == 1.0 and cv["rmse_los_m"] < cv["raw_rmse_los_m"]


def test_clamped_net_is_the_net_on_clipped_inputs() -> None:
    from models.infer import Mlp
    from models.training.jobs import clamped as _clamped

    rng = np.random.default_rng(3)
    net = Mlp((rng.normal(size=(4, 6)), rng.normal(size=(6, 1))), (rng.normal(size=6), rng.normal(size=1)),
              ("relu",))
    lo, hi = np.array([-1.0, -0.5, -2.0, 0.0]), np.array([1.0, 0.5, 2.0, 0.1])
    z = rng.normal(scale=3.0, size=(200, 4))
    np.testing.assert_allclose(_clamped(net, lo, hi).forward(z), net.forward(np.clip(z, lo, hi)), atol=1e-12)


def test_regressors_do_not_extrapolate_beyond_their_class(trained, table) -> None:
    """Far outside the training rows, each regressor's output is what it gives at the edge of its box."""
    m = trained.model
    x = m.table_features(table)[:1].copy()
    far = np.repeat(x, 2, axis=0)
    far[0, 1:] += 50.0 * m.standardizer.std[1:]
    far[1, 1:] += 500.0 * m.standardizer.std[1:]
    out = m.predict(far, exact=True)
    np.testing.assert_allclose(out.range_los_m[0], out.range_los_m[1], atol=1e-9)
    np.testing.assert_allclose(out.range_nlos_m[0], out.range_nlos_m[1], atol=1e-9)


def test_isolated_faults_are_single_exchanges_not_nlos_stretches() -> None:
    from models.training.data import isolated_faults

    t = np.arange(60) * 0.1
    bias = np.full(60, 0.05)
    bias[20:35] = 1.2          # a sustained NLoS stretch: kept
    bias[10] = 3.0             # one late lock: a fault
    bias[50] = -2.0            # and one early: a fault
    group = np.array(["s/A1"] * 60)
    order = np.random.default_rng(0).permutation(60)  # time order is restored per link
    flagged = isolated_faults(bias[order], group, t[order])
    assert sorted(order[flagged].tolist()) == [10, 50]
    two = isolated_faults(np.concatenate([bias, bias]), np.array(["a"] * 60 + ["b"] * 60), None)
    assert np.flatnonzero(two).tolist() == [10, 50, 70, 110]


def test_too_few_labelled_rows_are_refused() -> None:
    tiny = synthetic_links(n_links=2, rows_per_link=4, nlos_share=0.5, seed=0)
    with pytest.raises(InputError, match="at least 10 labelled rows"):
        train_cascade(tiny, config=fast())


def test_grid_points_and_search(table) -> None:
    grid = {"layers": [2, 3], "units": [6], "activation": ["relu"], "lr_factor": [1.0, 0.5]}
    cfgs = grid_configs(TrainConfig(), grid)
    assert all(len(v) == 4 for v in cfgs.values())
    assert {c.lr for c in cfgs["lanann"]} == {0.05, 0.025}
    with pytest.raises(InputError, match="unknown grid key"):
        grid_configs(TrainConfig(), {"dropout": [0.1]})
    res = train_cascade(table, config=fast(members=1), grid={"units": [4, 12], "layers": [2]})
    assert res.model.info["networks"]["lbcann"]["config"]["units"] in (4, 12)
    assert res.model.lanann[0].hidden_units in ((4, 4), (12, 12))


def test_cross_validation_pools_held_out_folds(table) -> None:
    cv = cross_validate(table, k=3, config=fast(members=1), seed=0)
    assert cv["n"] == len(table) and len(cv["folds"]) == 3
    assert sum(f["n"] for f in cv["folds"]) == len(table)
    assert cv["cv"] == {"k": 3, "split": "grouped", "split_reason": cv["cv"]["split_reason"], "seed": 0,
                        "inner_val_frac": 0.2, "groups": 60, "target": "bias"}
    assert "whole links held out" in cv["cv"]["split_reason"] and cv["warnings"] == []
    assert cv["accuracy"] > 0.9


def test_shrinkage_fits_the_validation_rows_and_stays_in_0_1() -> None:
    import torch

    from models.training.jobs import shrinkage as _shrinkage

    g = torch.Generator().manual_seed(0)
    target = torch.randn(5000, generator=g)
    assert _shrinkage(target, target) == pytest.approx(1.0)
    assert _shrinkage(2.0 * target, target) == pytest.approx(0.5)
    assert _shrinkage(-target, target) == 0.0
    assert _shrinkage(torch.randn(5000, generator=g), target) < 0.05
    assert _shrinkage(torch.zeros(5000), target) == 1.0  # an untrained output is the offset already


# --- the stacked scheme (issue 19) ---------------------------------------------------------------------------------


def test_stacked_adam_is_torch_adam_per_member() -> None:
    """The flat-block Adam with per-member lr and weight decay takes torch.optim.Adam's steps, member by member."""
    import torch

    from models.stacked import _adam_step

    g = torch.Generator().manual_seed(0)
    p0 = torch.randn(3, 7, generator=g)
    grads = [torch.randn(3, 7, generator=g) for _ in range(5)]
    lr, wd = [0.05, 0.01, 0.2], [0.0, 1e-3, 0.1]
    p = p0.clone()
    state = {"t": 0, "m": torch.zeros_like(p), "v": torch.zeros_like(p)}
    for gr in grads:
        _adam_step(p, gr, state, torch.tensor(lr).unsqueeze(1), torch.tensor(wd).unsqueeze(1))
    for i in range(3):
        q = p0[i].clone().requires_grad_(True)
        opt = torch.optim.Adam([q], lr=lr[i], weight_decay=wd[i])
        for gr in grads:
            q.grad = gr[i].clone()
            opt.step()
        torch.testing.assert_close(p[i], q.detach(), rtol=1e-5, atol=1e-6)


def test_stacked_members_of_different_widths_are_their_own_networks() -> None:
    """Padding a narrow member to the stack's width changes nothing: the stack's outputs are each member's Mlp
    (unpadded, its own width) on the same inputs, before and after training, and each member stops on its own."""
    import torch

    from models.stacked import StackedMlp, StackSettings, fit_stacked, mse_per_member, seeded_nets

    g = torch.Generator().manual_seed(1)
    x, xv = torch.randn(600, 3, generator=g), torch.randn(200, 3, generator=g)
    f = lambda a: torch.sin(2 * a[:, 0]) + a[:, 1] * a[:, 2]  # noqa: E731
    y, yv = f(x), f(xv)
    nets = seeded_nets([(3, 2, 4, "relu"), (3, 2, 12, "relu"), (3, 2, 7, "relu")], [0, 1, 2], zero_output=False)
    stack = StackedMlp(nets, "relu")
    with torch.no_grad():
        for i, net in enumerate(nets):
            torch.testing.assert_close(stack.forward(x)[i], net(x)[:, 0])
    rep = fit_stacked(stack, "mse", x, y, xv, yv,
                      StackSettings((0.02, 0.02, 1e-5), (0.0, 1e-3, 0.0), 64, 0.0, 60, 4), seed=0)
    with torch.no_grad():
        out_v = stack.forward(xv)
        val = mse_per_member(out_v, yv.expand(3, -1))
    for i, units in enumerate((4, 12, 7)):
        mlp = stack.member(i)
        assert mlp.hidden_units == (units, units)
        np.testing.assert_allclose(mlp.forward(xv.double().numpy())[:, 0], out_v[i].double().numpy(), atol=1e-5)
        assert float(val[i]) == pytest.approx(rep.best_val_loss[i], rel=1e-5)   # left at its best state
    assert rep.best_val_loss[1] < 0.5 * rep.best_val_loss[2]   # a tiny learning rate learns little
    assert len(set(rep.epochs)) > 1    # members stop on their own


@pytest.mark.parametrize("activation,loss", [("sigmoid", "bce"), ("relu", "mse"), ("tanh", "nll")])
def test_stacked_gradient_is_autograds(activation, loss) -> None:
    import torch

    from models.stacked import LOSSES, StackedMlp, seeded_nets

    g = torch.Generator().manual_seed(2)
    nets = seeded_nets([(4, 3, 5, activation), (4, 3, 9, activation)], [3, 4], zero_output=False)
    stack = StackedMlp(nets, activation)
    x = torch.randn(2, 50, 4, generator=g)
    y = (torch.rand(2, 50, generator=g) > 0.5).float() if loss == "bce" else torch.randn(2, 50, generator=g)
    (auto,) = torch.autograd.grad(LOSSES[loss](stack.forward(x), y).sum(), stack.params)
    torch.testing.assert_close(stack.gradient(x, y, loss), auto, rtol=1e-4, atol=1e-6)
    assert torch.all(stack.gradient(x, y, loss)[stack.mask == 0] == 0)


def test_grid_trains_in_stacks_and_the_legacy_scheme_stays(table) -> None:
    """The default grid's 16 settings of a network on one partition are 4 stacks (layers x activation); the legacy
    scheme trains each alone and gives a model of the same quality."""
    from models.training.assemble import make_jobs, prepare
    from models.training.data import Labelled
    from models.training.pool import _stacks

    data = Labelled.of(table)
    parts = np.arange(len(data.x)) % 5 == 0
    p = prepare(data, ~parts, parts, "bias")
    jobs = make_jobs(p, TrainConfig(), seed=0, nets=grid_configs(TrainConfig()))
    stacks = _stacks(jobs)
    assert len(jobs) == 48 and len(stacks) == 12 and all(len(s) == 4 for s in stacks)
    assert all(len({jobs[i].name for i in s}) == 1 for s in stacks)
    legacy = train_cascade(table, config=replace(fast(members=1), scheme="legacy"), seed=0).figures["test"]
    stacked = train_cascade(table, config=fast(members=1), seed=0).figures["test"]
    assert abs(legacy["accuracy"] - stacked["accuracy"]) < 0.03
    assert stacked["nbcann_rmse_nlos_m"] < 1.3 * legacy["nbcann_rmse_nlos_m"]
    with pytest.raises(ValueError, match="scheme"):
        train_cascade(table, config=replace(fast(), scheme="bogus"))


def test_isolated_faults_match_a_per_link_reference() -> None:
    """The one-sort form flags what a pass per link (in time order, ties in row order) flags."""
    from models.training.data import isolated_faults

    def reference(b, g, t):
        out = np.zeros(len(b), dtype=bool)
        for key in np.unique(g):
            idx = np.flatnonzero(g == key)
            if t is not None:
                idx = idx[np.argsort(t[idx], kind="stable")]
            if len(idx) >= 3:
                med = np.median(np.lib.stride_tricks.sliding_window_view(np.pad(b[idx], 4, mode="edge"), 9), axis=1)
                out[idx] = np.abs(b[idx] - med) > 0.75
        return out

    rng = np.random.default_rng(5)
    for n in (0, 1, 2, 500, 2000):
        g = rng.integers(0, 40, n).astype(str)
        b, t = rng.standard_t(2, n) * 0.5, np.round(rng.uniform(0, 20, n), 1)   # rounded: ties in time
        for ts in (t, None):
            np.testing.assert_array_equal(isolated_faults(b, g, ts), reference(b, g, ts))


def test_network_seeds_are_distinct_across_networks_members_and_sigma_heads():
    from models.training.jobs import ROLES, network_seeds

    for seed in (0, 1, 7):
        drawn = []
        for role in ROLES:
            s = network_seeds(seed, role, members=3)
            drawn += [s.order, s.sigma, *s.members]
        assert len(set(drawn)) == len(drawn)
    # a member's seed does not depend on how many members the network has
    assert network_seeds(0, "nbcann", 1).members == network_seeds(0, "nbcann", 2).members[:1]


def test_jobs_of_one_partition_share_no_seed(table):
    from models.training.assemble import make_jobs, prepare
    from models.training.data import Labelled

    data = Labelled.of(table)
    parts = np.arange(len(data.x)) % 3
    jobs = make_jobs(prepare(data, parts < 2, parts == 2, "bias"), TrainConfig(), seed=0)
    used = [s for j in jobs for s in (j.seeds.order, j.seeds.sigma, *j.seeds.members)]
    assert {j.name for j in jobs} == {"lanann", "lbcann", "nbcann"}
    assert len(set(used)) == len(used)


def test_training_calibrates_p_los_and_fits_the_guard_on_validation(trained) -> None:
    from models.guard import MixtureGuard

    cal = trained.model.info["calibration"]
    assert cal["temperature"] > 0
    assert trained.model.guard is not None and MixtureGuard.from_dict(cal["guard"]) == trained.model.guard


def test_the_temperature_is_folded_into_lanann(table) -> None:
    from models.synthetic import random_cascade
    from models.training.calibrate import calibrate, nlos_logit
    from models.training.data import Labelled

    data = Labelled.of(table)
    model = replace(random_cascade(features=data.features, seed=2), combine="mixture")
    cal = calibrate(model, data, temperature=True, guard=False)
    t = cal.info["calibration"]["temperature"]
    assert t != pytest.approx(1.0) and cal.guard is None
    np.testing.assert_allclose(nlos_logit(cal, data.x), nlos_logit(model, data.x) / t, rtol=1e-9, atol=1e-12)
    assert calibrate(model, data, temperature=False, guard=False).lanann == model.lanann
