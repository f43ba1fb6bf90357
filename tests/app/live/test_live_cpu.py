"""What keeps a tag's live path cheap (issue 16) gives the same numbers as the longer way round."""

from __future__ import annotations

import dataclasses
import math
import os
import queue
import time

import gtsam
import numpy as np
import pytest
import serial
from live_support import open_raw_pty
from test_live_pipeline import SITE, FixedCorrector, R, Recorder

from app.live.pipeline import PassThroughCorrector, TagPipeline, TagUpdate, raw_same
from app.live.secondary import SecondaryBudget, SecondaryWorker
from app.live.serial_reader import ReceivedLine, _posix_fds
from app.live.session import PortSpec, build_routed_session
from app.live.wiring import CascadeCorrector, estimator_factory
from calib.io.site import Site, TagSpec
from fusion.multilateration import initial_fix
from fusion.smoother import FixedLagSmoother, SmootherConfig
from fusion.synthetic import DEFAULT_ANCHORS, synthetic_walk
from fusion.types import group_epochs
from models.synthetic import random_cascade


def test_the_one_reading_corrections_are_the_batch_of_ones():
    rng = np.random.default_rng(0)
    for corrector in (CascadeCorrector(random_cascade(seed=0)), PassThroughCorrector()):
        for _ in range(20):
            r, rss = float(rng.uniform(0.5, 30.0)), float(rng.uniform(-100.0, -75.0))
            fp = float(rng.choice([rss - rng.uniform(0.0, 12.0), math.nan]))
            c = corrector.correct(anchor=np.array(["A1"], dtype=object),
                                  measured={"range_m": np.array([r]), "rss_dbm": np.array([rss]),
                                            "fppl_dbm": np.array([fp])})
            one = corrector.correct_one("A1", r, rss, fp)
            np.testing.assert_array_equal(one, (c.p_los[0], c.range_m[0], c.sigma_m[0]))


def test_raw_ranges_are_the_corrected_ones_only_without_a_model_or_an_offset():
    assert raw_same(PassThroughCorrector(), 0.10, {})
    assert raw_same(PassThroughCorrector(), 0.10, {"A1": 0.0})
    assert not raw_same(PassThroughCorrector(), 0.10, {"A1": 0.2})
    assert not raw_same(PassThroughCorrector(sigma_m=0.2), 0.10, {})
    assert not raw_same(FixedCorrector(), 0.10, {})


def _routed(site: Site, updates: list[TagUpdate]):  # type: ignore[no-untyped-def]
    class _NoSource:
        def start(self) -> None: ...

        def stop(self, *, timeout_s: float = 5.0) -> None: ...

        def counters(self):  # type: ignore[no-untyped-def]
            from app.live.serial_reader import SourceCounters

            return SourceCounters()

    return build_routed_session([PortSpec("T1")], site=site, corrector=PassThroughCorrector(),
                                estimator_factory=estimator_factory(site), make_source=lambda s, q: _NoSource(),
                                sinks=[updates.append], secondary_budget=SecondaryBudget(max_age_s=None))


def _walk_lines(n_rounds: int) -> list[bytes]:
    p_tag = np.array([3.0, 2.0, 1.1])
    return [R(a, float(np.linalg.norm(SITE.anchors[a] - p_tag)), t_ms=k)
            for k in range(n_rounds) for a in ("A1", "A2", "A3")]


@pytest.mark.parametrize("offsets", [{}, {"A2": 0.3}])
def test_without_a_model_the_raw_range_estimate_is_the_estimate_and_with_an_offset_its_own(offsets):
    site = Site(SITE.anchors, tags={"T1": TagSpec(1.1)}, range_offsets_m=offsets)
    updates: list[TagUpdate] = []
    session = _routed(site, updates)
    session.start()
    try:
        # received now: the secondary worker is not behind (it would keep only the newest range of each anchor)
        session.router.process_batch([ReceivedLine("T1", 10.0 + 0.033 * k, time.perf_counter(), raw)
                                      for k, raw in enumerate(_walk_lines(10))])
        deadline = time.monotonic() + 10.0
        while not session.idle() and time.monotonic() < deadline:
            time.sleep(0.005)
    finally:
        session.close()
    own = [u for u in updates if not u.follow_up]
    with_est = [u for u in own if u.estimate is not None]
    assert len(own) == 30 and len(with_est) > 20
    raws = [u.raw_estimate for u in updates if u.raw_estimate is not None]
    if not offsets:
        assert all(u.raw_estimate is u.estimate for u in own)  # no second estimator: the same estimate
        assert not any(u.follow_up for u in updates)
    else:
        assert all(u.raw_estimate is None for u in own) and len(raws) == len(with_est)
        assert max(abs(a.p_tag_site - b.estimate.p_tag_site).max() for a, b in zip(raws, with_est)) > 1e-3


def test_the_secondary_worker_is_woken_by_a_range_that_may_close_an_epoch():
    p = TagPipeline("T1", queue.Queue(), site=SITE, corrector=FixedCorrector(), estimator=Recorder(),
                    raw_estimator=Recorder(), secondary_budget=SecondaryBudget())
    # Every anchor of the site since the last wake, or an anchor answering again (it opens the next epoch).
    assert [p._wakes(a, 0.01 * k) for k, a in enumerate(("A1", "A2", "A3", "A1", "A2", "A3"))] == [False, False,
                                                                                                 True] * 2
    assert [p._wakes(a, 1.0 + 0.01 * k) for k, a in enumerate(("A1", "A2", "A1", "A3", "A2"))] == [
        False, False, True, False, True]
    # Or an epoch (0.1 s) after the first range since the last wake: the smoother's epoch ends by time alone.
    assert [p._wakes(a, t) for a, t in (("A1", 2.0), ("A2", 2.12), ("A3", 2.15), ("A1", 2.2))] == [
        False, True, False, True]


def test_an_item_that_does_not_wake_the_worker_is_taken_at_its_poll():
    fed: list[float] = []
    w = SecondaryWorker("T1", lambda it: fed.append(it.t_host_s), budget=SecondaryBudget(max_anchor_hz=1e6))
    w.start()
    try:
        time.sleep(0.01)  # the worker is waiting
        t0 = time.perf_counter()
        w.submit(_Item("A1", 1.0, t0), wake=False)
        deadline = time.monotonic() + 5.0
        while not fed and time.monotonic() < deadline:
            time.sleep(0.001)
        assert fed == [1.0]
    finally:
        w.stop()


def test_the_worker_rests_once_its_short_steps_add_up():
    rests: list[float] = []
    w = SecondaryWorker("T1", lambda it: None, budget=SecondaryBudget(duty=0.25))
    w._stopping.wait = lambda s: rests.append(s) or False  # type: ignore[method-assign]
    for _ in range(9):
        w._rest(1e-4)  # 0.1 ms steps: none rests alone
    assert rests == []
    w._rest(1e-4)
    assert rests == [pytest.approx(3e-3)]  # 1 ms of steps at duty 0.25: 3 ms of rest
    w._rest(5e-3)
    assert rests[1] == pytest.approx(15e-3)


@dataclasses.dataclass(frozen=True)
class _Item:
    anchor: str
    t_host_s: float
    t_rx_perf_s: float


def test_a_pyserial_port_is_read_through_its_file_descriptor_and_another_through_read():
    master, slave, path = open_raw_pty()
    try:
        ser = serial.Serial(path, 115200, timeout=0.1)
        try:
            fd, abort = _posix_fds(ser)
            assert fd == ser.fileno() and abort == ser.pipe_abort_read_r
        finally:
            ser.close()
    finally:
        os.close(master)
        os.close(slave)
    assert _posix_fds(Recorder()) == (None, None)  # type: ignore[arg-type]


def _run(walk, step_s: float) -> tuple[np.ndarray, list[int]]:  # type: ignore[no-untyped-def]
    """The newest estimate after each epoch, and after each the oldest epoch the smoother still holds."""
    cfg = SmootherConfig(height_m=1.2, lag_s=1.5)
    epochs = group_epochs(walk.meas.t_s, walk.meas.anchor_idx, epoch_s=cfg.epoch_s)
    fix = initial_fix(walk.meas, walk.anchors, height_m=1.2, window_s=1.0)
    old = FixedLagSmoother.MARGINALIZE_STEP_S
    FixedLagSmoother.MARGINALIZE_STEP_S = step_s
    try:
        fls = FixedLagSmoother(walk.anchors, config=cfg, fix=fix)
    finally:
        FixedLagSmoother.MARGINALIZE_STEP_S = old
    starts = epochs.start.tolist()
    p, oldest = [], []
    for k in range(len(epochs)):
        lo, hi = starts[k], starts[k + 1]
        p.append(fls.update(float(epochs.t_s[k]), walk.meas.anchor_idx[lo:hi], walk.meas.range_m[lo:hi],
                            walk.meas.sigma_m[lo:hi]).p_site)
        keys = [gtsam.Symbol(key) for key in fls._smoother.timestamps().keys()]
        oldest.append(min(int(s.index()) for s in keys if chr(s.chr()) == "x"))
    return np.array(p), oldest


def test_the_smoother_marginalises_in_whole_steps_keeping_every_epoch_its_lag_and_the_same_estimate():
    walk = synthetic_walk(shape="rectangle", duration_s=20.0, rate_hz=10.0, anchors=DEFAULT_ANCHORS,
                          noise_sigma_m=0.1, height_m=1.2, seed=0)
    t_e = group_epochs(walk.meas.t_s, walk.meas.anchor_idx, epoch_s=0.1).t_s
    p_step, oldest_step = _run(walk, 1.0)  # lag 1.5 s: whole steps of 0.75 s
    p_each, oldest_each = _run(walk, 0.1)  # a step of 0.1 s: each epoch goes once it is lag_s old, as before
    np.testing.assert_allclose(p_step, p_each, atol=1e-9)
    for k in range(len(t_e)):
        # every epoch within the lag is held (the newest one let go is older), none a step past it
        o = oldest_step[k]
        assert o == 0 or t_e[k] - t_e[o - 1] > 1.5 - 1e-6
        assert t_e[k] - t_e[o] <= 1.5 + 0.75 + 1e-6
        assert oldest_step[k] <= oldest_each[k]
    assert max(oldest_each[k] - oldest_step[k] for k in range(len(t_e))) >= 5  # the steps did hold more


def test_the_ranges_that_wait_for_their_epochs_last_are_not_shed_for_their_age():
    """An epoch's ranges wait, without waking the worker, for the one that closes it (up to an epoch, 0.1 s): the
    age rule must not shed them when that one comes fresh, or the smoother would get one range an epoch."""
    fed: list[str] = []
    w = SecondaryWorker("T1", lambda it: fed.append(it.anchor), budget=SecondaryBudget(max_anchor_hz=1e6,
                                                                                      max_age_s=0.03))
    w.start()
    try:
        time.sleep(0.01)
        old = time.perf_counter() - 0.08  # received 80 ms ago, waiting for its epoch's last range
        for k, a in enumerate(("A1", "A2")):
            w.submit(_Item(a, 1.0 + 0.01 * k, old), wake=False)
        w.submit(_Item("A3", 1.02, time.perf_counter()), wake=True)
        deadline = time.monotonic() + 5.0
        while len(fed) < 3 and time.monotonic() < deadline:
            time.sleep(0.001)
        assert fed == ["A1", "A2", "A3"] and w.shed == 0
    finally:
        w.stop()
