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
from pathlib import Path
from typing import Any, Mapping

from calib.atomic import write_text_atomic
from calib.errors import ModelError
from models.cascade import CLASSES, CascadeModel, Regressor
from models.features import ALL_FEATURES, Domain, Standardizer
from models.infer import Mlp

FORMAT = "oluc-cascade"
FORMAT_VERSION = 1


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def _json_safe(value: Any) -> Any:
    """NaN/inf -> None, numpy scalars -> Python, tuples -> lists (the info block is free-form)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if hasattr(value, "item") and callable(value.item):
        return _json_safe(value.item())
    return value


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
        "baselines": _json_safe(model.baselines),
        "info": _json_safe(model.info),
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
    )


def save_model(model: CascadeModel, path: str | Path) -> None:
    """Write the model file (parent folders are created)."""
    body = model_to_dict(model)
    doc = {"format": FORMAT, "format_version": FORMAT_VERSION,
           "sha256": hashlib.sha256(_canonical(body).encode()).hexdigest(), "model": body}
    write_text_atomic(path, json.dumps(doc, allow_nan=False) + "\n")


def load_model(path: str | Path) -> CascadeModel:
    """Read a model file; anything that is not an intact OLUC cascade of a known version is a ModelError."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ModelError(f"{p}: model file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ModelError(f"{p}: cannot read the model file ({exc})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ModelError(f"{p}: not an OLUC model file (invalid JSON at line {exc.lineno}: {exc.msg}); "
                         f"it may be truncated or corrupt") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ModelError(f"{p}: not an OLUC model file (format is {doc.get('format') if isinstance(doc, dict) else None!r}, "
                         f"expected {FORMAT!r})")
    version = doc.get("format_version")
    if version != FORMAT_VERSION:
        raise ModelError(f"{p}: model file format version {version!r}; this OLUC reads version {FORMAT_VERSION}")
    body = doc.get("model")
    if not isinstance(body, dict):
        raise ModelError(f"{p}: the model file has no model section")
    digest = hashlib.sha256(_canonical(body).encode()).hexdigest()
    if digest != doc.get("sha256"):
        raise ModelError(f"{p}: checksum mismatch: the model file is corrupt or was edited")
    try:
        return model_from_dict(body)
    except ModelError as exc:
        raise ModelError(f"{p}: {exc}") from None
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise ModelError(f"{p}: the model file is inconsistent ({type(exc).__name__}: {exc})") from None
