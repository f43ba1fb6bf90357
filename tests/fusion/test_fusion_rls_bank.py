"""RlsBank: many tags' RLS in arrays, a round at a time, against the scalar filter range for range."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_fusion_rls import _CONFIGS, ANCHORS, _spiky

from fusion.multilateration import multilaterate
from fusion.rls import REJECT_GATE, Rls, RlsConfig
from fusion.rls_bank import RlsBank
from fusion.synthetic import synthetic_walk


def _walks(n_tags: int):
    return [_spiky(synthetic_walk(shape="rectangle", duration_s=8.0, anchors=ANCHORS, noise_sigma_m=0.1, seed=10 + k),
                   frac=0.1, seed=k, jump_at=4.0 + 0.5 * k) for k in range(n_tags)]


@pytest.mark.parametrize("small_round", [0, 100], ids=["arrays", "floats"])
@pytest.mark.parametrize("cfg", [_CONFIGS[2], _CONFIGS[3], _CONFIGS[4]], ids=["2d", "3d", "3d-no-gate"])
def test_a_round_of_many_tags_gives_each_the_scalar_filters_state(cfg, small_round):
    walks = _walks(5)
    # Tags at different heights share a bank (2-D); each starts from its own fix.
    rlss = [Rls(ANCHORS, config=cfg if cfg.height_m is None else dataclasses.replace(cfg, height_m=1.0 + 0.1 * k))
            for k in range(len(walks))]
    states = [r.initial_state(0.0, multilaterate(
        ANCHORS.p_site, np.linalg.norm(ANCHORS.p_site - np.array([3.0 + k, 4.0, 1.0]), axis=1),
        height_m=r.config.height_m)) for k, r in enumerate(rlss)]
    bank = RlsBank(rlss[0], capacity=2, small_round=small_round)  # grows as tags come
    slots = [bank.add(r, s) for r, s in zip(rlss, states)]
    n = min(len(m) for m in walks)
    gated = 0
    for j in range(n):
        # Round j: range j of every tag but one (a tag may sit a round out).
        take = [k for k in range(len(walks)) if (j + k) % 7]
        for k in take:
            m = walks[k]
            states[k], step = rlss[k].update(states[k], float(m.t_s[j]), int(m.anchor_idx[j]), float(m.range_m[j]),
                                             float(m.sigma_m[j]))
            gated += step.rejected == REJECT_GATE
        bank.update(np.array([slots[k] for k in take]), np.array([walks[k].t_s[j] for k in take]),
                    np.array([walks[k].anchor_idx[j] for k in take]), np.array([walks[k].range_m[j] for k in take]),
                    np.array([walks[k].sigma_m[j] for k in take]))
        pos = bank.positions(np.array([slots[k] for k in take]))
        for row, k in enumerate(take):
            np.testing.assert_allclose(pos[row], rlss[k].position(states[k]), rtol=0, atol=1e-12)
            np.testing.assert_allclose(bank.cov_site(slots[k]), rlss[k].cov_site(states[k]), rtol=0, atol=1e-12)
            assert bank.t[slots[k]] == states[k].t_s
            assert tuple(bank.counts[slots[k]]) == (states[k].gate_rejects or (0,) * len(ANCHORS))
    assert cfg.gate_sigma is None or gated > 0  # the gate fired in the scalar filter, and the bank followed it
    np.testing.assert_array_equal(bank.cov_diag(np.array(slots[:1]))[0], np.diag(rlss[0].cov_site(states[0])))


def test_the_bank_refuses_what_it_cannot_hold():
    rls = Rls(ANCHORS, config=RlsConfig(height_m=1.2))
    state = rls.initial_state(0.0, multilaterate(ANCHORS.p_site, np.full(4, 5.0), height_m=1.2))
    bank = RlsBank(rls)
    k = bank.add(rls, state)
    with pytest.raises(ValueError, match="one range per slot"):
        bank.update(np.array([k, k]), np.zeros(2), np.zeros(2, dtype=np.int64), np.full(2, 5.0), np.full(2, 0.1))
    with pytest.raises(ValueError, match="sigma_m"):
        bank.update(np.array([k]), np.array([0.1]), np.array([0]), np.array([5.0]), np.array([0.0]))
    with pytest.raises(ValueError, match="options"):
        bank.add(Rls(ANCHORS, config=RlsConfig(height_m=1.2, gate_sigma=2.0)), state)
