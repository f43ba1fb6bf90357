"""The model file: one JSON document, loadable without torch.

Layout::

    {"format": "oluc-cascade", "format_version": 1, "sha256": "<hex of the canonical model text>",
     "model": {"features": [...], "standardizer": {"mean": [...], "std": [...]},
               "lanann": [<mlp>, ...], "regressors": {"los": {...}, "nlos": {...}},
               "combine": "routed", "p_threshold": 0.5,
               "domain": {"features": {name: {min, max, p01, p99}}, "channels": [...] | null, "prf_mhz": [...] | null},
               "baselines": {"constant_offset": {...}, "pm_tuned_threshold_db": ...},
               "info": {"data_sha256": ..., "split": ..., "config": ..., "metrics": ..., "versions": ..., ...}}}

An <mlp> is ``{"activations": [...], "weights": [[[...]]], "biases": [[...]]}`` with weights (n_in, n_out) for
x @ W + b. JSON writes every float64 in its shortest exact form, so weights survive the round trip bit for bit,
and the checksum over the canonical text of ``model`` catches a truncated or edited file.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from calib.errors import ModelError
from calib.io.atomic import write_text_atomic
from calib.io.inputfile import read_regular
from calib.io.jsonsafe import json_safe
from models.cascade import CLASSES, CascadeModel, Regressor
from models.check import check_model_body, check_model_outputs
from models.features import ALL_FEATURES, Domain, Standardizer
from models.guard import MixtureGuard
from models.infer import Mlp

FORMAT = "oluc-cascade"
FORMAT_VERSION = 1


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def model_to_dict(model: CascadeModel) -> dict:
    regs = {}
    for c in CLASSES:
        r = model.regressors[c]
        regs[c] = {
            "nets": [n.as_dict() for n in r.nets],
            "sigma_net": r.sigma_net.as_dict(),
            "target": r.target,
            "out_mean": r.out_mean,
            "out_std": r.out_std,
            "log_sigma_offset": r.log_sigma_offset,
            "sigma_m": r.sigma_m,
        }
    return {
        "features": list(model.features),
        "standardizer": model.standardizer.as_dict(),
        "lanann": [n.as_dict() for n in model.lanann],
        "regressors": regs,
        "combine": model.combine,
        "p_threshold": model.p_threshold,
        "domain": None if model.domain is None else model.domain.as_dict(),
        "baselines": json_safe(model.baselines),
        "info": json_safe(model.info),
        **({} if model.guard is None else {"guard": model.guard.as_dict()}),
    }


def model_from_dict(d: Mapping) -> CascadeModel:
    feats = tuple(str(f) for f in d["features"])
    unknown = [f for f in feats if f not in ALL_FEATURES]
    if unknown:
        raise ModelError(f"the model uses feature(s) {unknown}, which this version of OLUC does not know")
    regs = {}
    for c in CLASSES:
        r = d["regressors"][c]
        regs[c] = Regressor(
            nets=tuple(Mlp.from_dict(n) for n in r["nets"]),
            sigma_net=Mlp.from_dict(r["sigma_net"]),
            target=r["target"],
            out_mean=float(r["out_mean"]),
            out_std=float(r["out_std"]),
            log_sigma_offset=float(r["log_sigma_offset"]),
            sigma_m=float(r["sigma_m"]),
        )
    return CascadeModel(
        features=feats,
        standardizer=Standardizer.from_dict(d["standardizer"]),
        lanann=tuple(Mlp.from_dict(n) for n in d["lanann"]),
        regressors=regs,
        combine=d.get("combine", "routed"),
        p_threshold=float(d.get("p_threshold", 0.5)),
        domain=None if d.get("domain") is None else Domain.from_dict(d["domain"]),
        baselines=dict(d.get("baselines") or {}),
        info=dict(d.get("info") or {}),
        guard=None if d.get("guard") is None else MixtureGuard.from_dict(d["guard"]),
    )


def save_model(model: CascadeModel, path: str | Path) -> None:
    """Write the model file (parent folders are created); a model :func:`load_model` would refuse is refused here."""
    body = model_to_dict(model)
    check_model_body(body)
    doc = {"format": FORMAT, "format_version": FORMAT_VERSION,
           "sha256": hashlib.sha256(_canonical(body).encode()).hexdigest(), "model": body}
    write_text_atomic(path, json.dumps(doc, allow_nan=False) + "\n")


# A model file is a few megabytes at most; reading anything larger would only fill memory.
MAX_BYTES = 256 * 1024 * 1024
# The format nests about seven levels (model.regressors.los.nets[0].weights[0][0]); the free-form info block a few
# more. Deeper is no model file, and Python's JSON parser would hit its recursion limit with a traceback.
MAX_DEPTH = 64
_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')


def _depth(text: str) -> int:
    """How deeply the JSON text nests arrays and objects (strings left out)."""
    b = np.frombuffer(_STRING.sub("", text).encode("utf-8"), dtype=np.uint8)
    step = np.isin(b, (ord("["), ord("{"))).astype(np.int64) - np.isin(b, (ord("]"), ord("}")))
    return int(np.cumsum(step).max(initial=0))


def _no_constant(name: str) -> float:
    raise ModelError(f"{name} is not a number a model file may hold (only finite numbers)")


def _finite_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):  # 1e400 parses as inf
        raise ModelError(f"{text[:40]} is out of the float range")
    return v


def _parse(text: str, p: Path) -> Any:
    depth = _depth(text)
    if depth > MAX_DEPTH:
        raise ModelError(f"{p}: not an OLUC model file (arrays or objects nested {depth} deep, at most {MAX_DEPTH})")
    try:
        return json.loads(text, parse_constant=_no_constant, parse_float=_finite_float)
    except ModelError as exc:
        raise ModelError(f"{p}: not an OLUC model file ({exc})") from None
    except json.JSONDecodeError as exc:
        raise ModelError(f"{p}: not an OLUC model file (invalid JSON at line {exc.lineno}: {exc.msg}); "
                         f"it may be truncated or corrupt") from None
    except RecursionError:
        raise ModelError(f"{p}: not an OLUC model file (nested too deeply)") from None


def load_model(path: str | Path) -> CascadeModel:
    """Read a model file; anything that is not an intact OLUC cascade of a known version, with every value checked
    by :func:`models.check.check_model_body` and finite outputs, is a ModelError naming the file and the field."""
    p = Path(path)
    try:
        raw = read_regular(p, MAX_BYTES)
    except FileNotFoundError:
        raise ModelError(f"{p}: model file not found") from None
    except OSError as exc:
        raise ModelError(f"{p}: cannot read the model file ({exc.strerror or exc})") from None
    if len(raw) > MAX_BYTES:
        raise ModelError(f"{p}: larger than {MAX_BYTES // (1024 * 1024)} MiB: not an OLUC model file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ModelError(f"{p}: not an OLUC model file (not UTF-8 text at byte {exc.start})") from None
    doc = _parse(text, p)
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        fmt = doc.get("format") if isinstance(doc, dict) else None
        raise ModelError(f"{p}: not an OLUC model file (format is {str(fmt)[:40]!r}, expected {FORMAT!r})")
    version = doc.get("format_version")
    if version != FORMAT_VERSION:
        raise ModelError(f"{p}: model file format version {str(version)[:20]!r}; "
                         f"this OLUC reads version {FORMAT_VERSION}")
    body = doc.get("model")
    if not isinstance(body, dict):
        raise ModelError(f"{p}: the model file has no model section")
    digest = hashlib.sha256(_canonical(body).encode()).hexdigest()
    if digest != doc.get("sha256"):
        raise ModelError(f"{p}: checksum mismatch: the model file is corrupt or was edited")
    try:
        check_model_body(body)
        model = model_from_dict(body)
        check_model_outputs(model)
    except ModelError as exc:
        raise ModelError(f"{p}: {exc}") from None
    except (KeyError, TypeError, ValueError, IndexError, OverflowError) as exc:
        # What the checker let through but the classes refuse (their own invariants): still one line.
        raise ModelError(f"{p}: the model file is inconsistent ({type(exc).__name__}: {exc})") from None
    return model
