"""Where the live path meets ``models`` (the cascade, as a :class:`Corrector`) and ``fusion`` (the estimators, as
:class:`Estimator` factories). The only module of ``app.live`` that imports either."""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Callable, Mapping, Sequence, cast

import numpy as np
from numpy.typing import NDArray

from app.live.pipeline import (
    Corrector,
    EstimatorFactory,
    PassThroughCorrector,
    PositionEstimate,
    RangeMeasurement,
    SmootherFactory,
)
from calib.errors import InputError
from calib.io.site import Site
from calib.records.correction import Correction
from calib.records.features import MEASURED, feature_columns
from fusion.estimator import EstimatorOptions, StreamFix, StreamingEstimator, choose_height
from fusion.estimators import LIVE_ESTIMATOR, LIVE_SMOOTHER, get_estimator
from fusion.localize import DEFAULT_SIGMA_M, site_anchors
from fusion.rls import Rls
from fusion.rls_bank import RlsBank
from fusion.streaming import BankedRlsStream, DiagEstimate, StartFixes
from fusion.types import Anchors
from models.artifact import load_model
from models.cascade import CascadeModel

log = logging.getLogger(__name__)

RAW_MODEL = "raw"  # ``--model raw``: no correction, every range taken as LoS


class CascadeCorrector:
    """The trained cascade (numpy inference, no torch) as a :class:`Corrector`: p(LoS), the corrected range under
    the model's own ``combine`` rule and its sigma. A reading lacking a feature the model uses gives NaN."""

    def __init__(self, model: CascadeModel, *, name: str = "cascade") -> None:
        self.model = model
        self._name = name
        # The one-reading path reuses buffers inside the model; tags on other threads share the model.
        self._lock = threading.Lock()

    @property
    def name(self) -> str:
        return self._name

    def correct(self, *, anchor: NDArray, measured: Mapping[str, NDArray[np.float64]]) -> Correction:
        values = {m: np.asarray(measured[m], dtype=np.float64).reshape(-1) for m in MEASURED}
        if len(values["range_m"]) == 1:
            with self._lock:
                c = self.model.predict_one(*(float(values[m][0]) for m in MEASURED))
            return Correction(np.array([c.p_los]), np.array([c.range_m]), np.array([c.sigma_m]))
        return self.model.predict(feature_columns(self.model.features, values)).correction()

    def correct_one(self, anchor: str, range_m: float, rss_dbm: float, fppl_dbm: float,
                    ) -> tuple[float, float, float]:
        """One reading, as :meth:`correct` takes a batch of one (the same numbers), without the arrays."""
        with self._lock:
            c = self.model.predict_one(float(range_m), float(rss_dbm), float(fppl_dbm))
        return float(c.p_los), float(c.range_m), float(c.sigma_m)


def load_corrector(model: str) -> Corrector:
    """The corrector for ``--model``: a model file (``oluc train``'s), or ``raw`` for ranges as the radio reports
    them. A missing, corrupt or foreign file is a ModelError naming it."""
    if model == RAW_MODEL:
        return PassThroughCorrector()
    path = Path(model)
    if not path.exists():
        raise InputError(f"no such model file (give a trained model, or '{RAW_MODEL}' for uncorrected ranges)",
                         path=model)
    cascade = load_model(path)
    log.info("model %s: features %s, combine %s", path, ", ".join(cascade.features), cascade.combine)
    return CascadeCorrector(cascade, name=path.name)


class LiveEstimator:
    """A fusion streaming estimator (:mod:`fusion.streaming`, from the registry) on the live path's values: a
    :class:`RangeMeasurement` by anchor id in, a :class:`PositionEstimate` out. ``prior`` (a smoother's start) is the
    per-range estimator's estimate after this range; estimators that start on their own ignore it."""

    def __init__(self, stream: StreamingEstimator, anchors: Anchors, *, sigma_scale: float = 1.0) -> None:
        self.stream = stream
        self._index = {a: i for i, a in enumerate(anchors.ids)}
        self._sigma_scale = sigma_scale  # on every range's sigma (a smoother's: see live_sigma_scale)
        # A stream's cheaper paths, where it has them: its estimate with the covariance's diagonal (no (3, 3)
        # array made and taken apart per range), whether it would use a prior now (no (3, 3) made for nothing).
        self._update_diag: Callable[[float, int, float, float], DiagEstimate | None] | None = getattr(
            stream, "update_diag", None)
        self._needs_prior: Callable[[], bool] | None = getattr(stream, "needs_prior", None)

    def flush(self) -> list[PositionEstimate]:
        """The stream's estimates of what it still holds at the end of the ranges (a smoother's open epoch); none
        for a stream without ``flush``."""
        flush = getattr(self.stream, "flush", None)
        if flush is None:
            return []
        return [PositionEstimate(f.t_s, f.p_tag_site, None if f.cov_site is None else f.cov_site.diagonal().copy())
                for f in flush()]

    def batched(self) -> bool:
        """Whether :meth:`update_many` takes this tag's ranges together with other tags' in one step."""
        return isinstance(self.stream, BankedRlsStream)

    @staticmethod
    def update_many(estimators: Sequence["LiveEstimator"], ms: Sequence[RangeMeasurement],
                    ) -> list[PositionEstimate | None]:
        """One measurement for each of ``estimators`` (distinct tags, all :meth:`batched`), in one step."""
        streams = [e.stream for e in estimators]
        if not all(isinstance(st, BankedRlsStream) for st in streams):
            raise TypeError("update_many takes batched estimators only")
        fixes = BankedRlsStream.update_many_diag(
            cast("list[BankedRlsStream]", streams),
            [m.t_host_s for m in ms], [e._index[m.anchor] for e, m in zip(estimators, ms)],
            [m.range_m for m in ms], [m.sigma_m for m in ms])
        return [None if f is None else PositionEstimate(f[0], f[1], f[2]) for f in fixes]

    def update(self, m: RangeMeasurement, prior: PositionEstimate | None = None) -> PositionEstimate | None:
        if self._update_diag is not None:  # a stream of its own start: no prior
            fix = self._update_diag(m.t_host_s, self._index[m.anchor], m.range_m, m.sigma_m)
            return None if fix is None else PositionEstimate(*fix)
        start = None
        if prior is not None and (self._needs_prior is None or self._needs_prior()):
            cov = None if prior.cov_site is None else np.diag(prior.cov_site)
            start = StreamFix(prior.t_host_s, prior.p_tag_site, cov)
        est = self.stream.update(m.t_host_s, self._index[m.anchor], m.range_m, m.sigma_m * self._sigma_scale, start)
        if est is None:
            return None
        return PositionEstimate(est.t_s, est.p_tag_site,
                                None if est.cov_site is None else est.cov_site.diagonal().copy())


def _factory(site: Site, method: str, sigma_scale: float = 1.0) -> Callable[[str], LiveEstimator]:
    anchors = site_anchors(site)
    estimator = get_estimator(method)

    def make(tag: str) -> LiveEstimator:
        options = EstimatorOptions(height=choose_height(site_height_m=site.tag_height_m(tag), tag=tag))
        return LiveEstimator(estimator.stream(anchors, options), anchors, sigma_scale=sigma_scale)

    return make


def estimator_factory(site: Site, method: str = LIVE_ESTIMATOR) -> EstimatorFactory:
    """Per tag, a fresh streaming estimator on ``site`` (the RLS; 2-D at the tag's height where the site gives
    one)."""
    return _factory(site, method)


def banked_estimator_factory(site: Site) -> EstimatorFactory:
    """Per tag, the live RLS with its state in one :class:`~fusion.rls_bank.RlsBank` all tags share, so that the
    router takes a round of many tags' ranges in one numpy step (:meth:`LiveEstimator.update_many`); the estimates
    are :func:`estimator_factory`'s."""
    anchors = site_anchors(site)
    banks: dict[int, RlsBank] = {}  # one bank for every tag (2-D tags at their own heights, 3-D ones apart)
    # The tags' start fixes solved together, on the router's thread when the first is due: on a pool of threads
    # (2-4 ms of CPU each, holding the GIL) 50 tags starting at once stalled the lines for up to 1.5 s on a loaded
    # host, and a thread started per tag held the router up to 30 ms each.
    fixes = StartFixes(anchors)

    def make(tag: str) -> LiveEstimator:
        options = EstimatorOptions(height=choose_height(site_height_m=site.tag_height_m(tag), tag=tag))
        rls = Rls(anchors, config=options.rls_config())
        bank = banks.get(rls.dim)
        if bank is None:
            bank = banks[rls.dim] = RlsBank(rls)
        return LiveEstimator(BankedRlsStream(rls, bank, fixes=fixes), anchors)

    return make


def smoother_factory(site: Site, method: str = LIVE_SMOOTHER, *, sigma_scale: float = 1.0) -> SmootherFactory:
    """Per tag, a fresh streaming smoother on ``site`` (the fixed-lag smoother, fusion's default options, 2-D where
    the site says), every range's sigma times ``sigma_scale`` (:func:`live_sigma_scale`)."""
    return _factory(site, method, sigma_scale)


def live_sigma_scale(corrector: Corrector) -> float:
    """The factor on a cascade's sigmas for the live smoother, as ``oluc localize --sigma-scale auto`` takes it for
    its smoothers: the raw ranges' sigma over the cascade's reference LoS sigma (its sigmas are calibrated on held-out
    rows of its training data, and a walk's corrected ranges miss by more: bench/accuracy_hanyang.py), so that the
    live track follows ``localize``'s. 1 without a cascade; the RLS keeps the calibrated sigmas."""
    if isinstance(corrector, CascadeCorrector):
        return float(DEFAULT_SIGMA_M / corrector.model.reference_sigma_m)
    return 1.0
