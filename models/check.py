"""The model checker: every value of a model file's ``model`` section, before anything is built from it.

One function, :func:`check_model_body`, used by :func:`models.artifact.load_model` (which every command that reads
a model goes through: evaluate, correct, localize, track, replay, export-c, the demo). It refuses, as a
:class:`~calib.errors.ModelError` naming the field, what would otherwise give empty or infinite corrections
silently or a traceback: a value of the wrong type or shape, a number that is not finite or does not fit a
float32 (the networks run in float32, on the host and in the C export), a standard deviation that is not
positive, an unknown feature or activation, a data hash that is not a SHA-256 hex digest. Then
:func:`check_model_outputs` runs the built model where it was trained and requires finite outputs, which catches
weights that overflow only in combination.
"""

from __future__ import annotations

import math
import re
from typing import Any, Mapping

import numpy as np

from calib.errors import ModelError
from models.cascade import CLASSES
from models.features import ALL_FEATURES
from models.infer import ACTIVATIONS

F32_MAX = float(np.finfo(np.float32).max)
F32_TINY = float(np.finfo(np.float32).tiny)  # smallest normal float32: a std below it blows z up to inf
# exp() of a log sigma offset beyond this overflows float32 (ln F32_MAX is about 88.7)
LOG_SIGMA_LIMIT = 80.0
SHA256_HEX = re.compile(r"[0-9a-f]{64}")



def _fail(field: str, reason: str) -> ModelError:
    return ModelError(f"{field}: {reason}")


def _kind(v: Any) -> str:
    return type(v).__name__ if not isinstance(v, (int, float)) or isinstance(v, bool) else repr(v)[:40]


def _num(v: Any, field: str, *, positive: bool = False, limit: float = F32_MAX) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _fail(field, f"must be a number, not {_kind(v)}")
    try:
        x = float(v)
    except OverflowError:
        raise _fail(field, "is too large for a float") from None
    if not math.isfinite(x) or abs(x) > limit:
        raise _fail(field, f"{x!r} is not a finite number within +-{limit:.4g}")
    if positive and not x >= F32_TINY:
        raise _fail(field, f"{x!r} must be positive (at least {F32_TINY:.3g})")
    return x


def _dict(v: Any, field: str) -> Mapping[str, Any]:
    if not isinstance(v, dict):
        raise _fail(field, f"must be an object, not {_kind(v)}")
    return v


def _list(v: Any, field: str, n: int | None = None, *, nonempty: bool = False) -> list:
    if not isinstance(v, list):
        raise _fail(field, f"must be a list, not {_kind(v)}")
    if n is not None and len(v) != n:
        raise _fail(field, f"has {len(v)} entries, expected {n}")
    if nonempty and not v:
        raise _fail(field, "must not be empty")
    return v


def _vector(v: Any, field: str, n: int | None = None, *, nonempty: bool = False, **kw: Any) -> list[float]:
    return [_num(x, f"{field}[{i}]", **kw) for i, x in enumerate(_list(v, field, n, nonempty=nonempty))]


def _mlp(v: Any, field: str, n_in: int) -> None:
    """A network: ``weights`` (n_in, n_out) per layer, ``biases`` (n_out,), ``activations`` between layers, one
    output at the end."""
    d = _dict(v, field)
    weights = _list(d.get("weights"), f"{field}.weights", nonempty=True)
    biases = _list(d.get("biases"), f"{field}.biases", len(weights))
    acts = _list(d.get("activations"), f"{field}.activations", len(weights) - 1)
    for i, a in enumerate(acts):
        if a not in ACTIVATIONS:
            raise _fail(f"{field}.activations[{i}]", f"{str(a)[:40]!r} is not one of {', '.join(ACTIVATIONS)}")
    rows = n_in
    for i, w in enumerate(weights):
        name = f"{field}.weights[{i}]"
        w = _list(w, name, rows, nonempty=True)
        # the bias gives the layer's width: one source, so that a bad row is named rather than the good ones
        cols = len(_vector(biases[i], f"{field}.biases[{i}]", nonempty=True))
        for r, row in enumerate(w):
            _vector(row, f"{name}[{r}]", cols)
        rows = cols
    if rows != 1:
        raise _fail(f"{field}.weights[{len(weights) - 1}]", f"has {rows} outputs, a network of the cascade has 1")


def _regressor(v: Any, field: str, n_in: int) -> None:
    d = _dict(v, field)
    for i, net in enumerate(_list(d.get("nets"), f"{field}.nets", nonempty=True)):
        _mlp(net, f"{field}.nets[{i}]", n_in)
    _mlp(d.get("sigma_net"), f"{field}.sigma_net", n_in)
    if d.get("target") not in ("bias", "range"):
        raise _fail(f"{field}.target", "must be \"bias\" or \"range\"")
    _num(d.get("out_mean"), f"{field}.out_mean")
    _num(d.get("out_std"), f"{field}.out_std", positive=True)
    _num(d.get("log_sigma_offset"), f"{field}.log_sigma_offset", limit=LOG_SIGMA_LIMIT)
    _num(d.get("sigma_m"), f"{field}.sigma_m", positive=True)


def _features(v: Any) -> list[str]:
    feats = _list(v, "model.features", nonempty=True)
    for i, f in enumerate(feats):
        if f not in ALL_FEATURES:
            raise _fail(f"model.features[{i}]", f"{str(f)[:40]!r} is not a feature this OLUC knows "
                                                f"({', '.join(ALL_FEATURES)})")
    if len(set(feats)) != len(feats) or "range_m" not in feats:
        raise _fail("model.features", "must name each feature once, range_m among them")
    return feats


def _domain(v: Any) -> None:
    if v is None:
        return
    d = _dict(v, "model.domain")
    for name, fr in _dict(d.get("features", {}), "model.domain.features").items():
        fr = _dict(fr, f"model.domain.features.{name}")
        for k in ("min", "max", "p01", "p99"):
            _num(fr.get(k), f"model.domain.features.{name}.{k}")
    if d.get("channels") is not None:
        for i, c in enumerate(_list(d["channels"], "model.domain.channels")):
            if not isinstance(c, str):
                raise _fail(f"model.domain.channels[{i}]", "must be a string")
    if d.get("prf_mhz") is not None:
        _vector(d["prf_mhz"], "model.domain.prf_mhz")


def _baselines(v: Any) -> None:
    if v is None:
        return
    d = _dict(v, "model.baselines")
    if "constant_offset" in d:
        f = "model.baselines.constant_offset"
        co = _dict(d["constant_offset"], f)
        _num(co.get("global_m"), f"{f}.global_m")
        for c, x in _dict(co.get("class_m"), f"{f}.class_m").items():
            if x is not None:
                _num(x, f"{f}.class_m.{c}")
        for a, x in _dict(co.get("anchor_m"), f"{f}.anchor_m").items():
            _num(x, f"{f}.anchor_m.{a}")
        for c, t in _dict(co.get("class_anchor_m"), f"{f}.class_anchor_m").items():
            for a, x in _dict(t, f"{f}.class_anchor_m.{c}").items():
                _num(x, f"{f}.class_anchor_m.{c}.{a}")
    if "pm_tuned_threshold_db" in d:
        _num(d["pm_tuned_threshold_db"], "model.baselines.pm_tuned_threshold_db")


def check_info(info: Any) -> None:
    """The training record is free-form, but its data hash reaches the C export: it must be a SHA-256 hex digest."""
    if info is None:
        return
    d = _dict(info, "model.info")
    sha = d.get("data_sha256")
    if sha is not None and not (isinstance(sha, str) and SHA256_HEX.fullmatch(sha)):
        raise _fail("model.info.data_sha256", "must be a SHA-256 digest (64 lowercase hex digits)")


def check_model_body(body: Any) -> None:
    """Raise ModelError naming the first bad field of a model file's ``model`` section."""
    d = _dict(body, "model")
    feats = _features(d.get("features"))
    nf = len(feats)
    st = _dict(d.get("standardizer"), "model.standardizer")
    _vector(st.get("mean"), "model.standardizer.mean", nf)
    _vector(st.get("std"), "model.standardizer.std", nf, positive=True)
    for i, net in enumerate(_list(d.get("lanann"), "model.lanann", nonempty=True)):
        _mlp(net, f"model.lanann[{i}]", nf)
    regs = _dict(d.get("regressors"), "model.regressors")
    for c in CLASSES:
        _regressor(regs.get(c), f"model.regressors.{c}", nf)
    if d.get("combine", "routed") not in ("routed", "mixture"):
        raise _fail("model.combine", "must be \"routed\" or \"mixture\"")
    p = _num(d.get("p_threshold", 0.5), "model.p_threshold")
    if not 0.0 < p < 1.0:
        raise _fail("model.p_threshold", f"{p!r} must lie in (0, 1)")
    _domain(d.get("domain"))
    _baselines(d.get("baselines"))
    check_info(d.get("info"))
    _guard(d.get("guard"))


def _guard(g: Any) -> None:
    """The mixture guard (absent in older model files): knots increasing from 0 to 1, one weight in [0, 1] each."""
    if g is None:
        return
    g = _dict(g, "model.guard")
    knots = _list(g.get("knots_p"), "model.guard.knots_p", nonempty=True)
    weights = _list(g.get("weights"), "model.guard.weights", nonempty=True)
    k = [_num(v, f"model.guard.knots_p[{i}]") for i, v in enumerate(knots)]
    w = [_num(v, f"model.guard.weights[{i}]") for i, v in enumerate(weights)]
    if len(k) < 2 or len(w) != len(k) or k[0] != 0.0 or k[-1] != 1.0 or any(b <= a for a, b in zip(k, k[1:])):
        raise _fail("model.guard", "needs knots increasing from 0 to 1 and one weight per knot")
    if not all(0.0 <= v <= 1.0 for v in w):
        raise _fail("model.guard.weights", "must lie in [0, 1]")


def check_model_outputs(model: Any) -> None:
    """Run ``model`` (a CascadeModel) at its training mean, one standard deviation either side of it and, where
    recorded, at the 1st and 99th percentiles of each feature, in float32 and float64: every output must be finite,
    every sigma positive. (At the mean alone every input of the first layer is 0, whatever its weights.)"""
    mean, std = model.standardizer.mean, model.standardizer.std
    rows = [mean, mean + std, mean - std]
    if model.domain is not None and all(f in model.domain.features for f in model.features):
        for q in ("p01", "p99"):
            rows.append(np.array([getattr(model.domain.features[f], q) for f in model.features]))
    x = np.array(rows, dtype=np.float64)
    # Every path inference may take: the C kernel's ReLU (fmaxf) turns a NaN from an overflow into 0, so it alone
    # could pass a model whose float32 numpy path gives NaN.
    paths = [("float32", lambda: model._predict_numpy(x, exact=False)),
             ("float64", lambda: model._predict_numpy(x, exact=True)),
             ("float32, C kernel", lambda: model.predict(x))]
    with np.errstate(all="ignore"):
        for label, run in paths:
            out = run()
            for name, col in out.columns().items():
                if not np.all(np.isfinite(col)) or (name.startswith("sigma") and not np.all(col > 0)):
                    raise ModelError(f"model: gives {name} = {col.tolist()} where it was trained "
                                     f"({label}): its weights overflow")
