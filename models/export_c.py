"""``oluc export-c``: the cascade as dependency-free C99 (float32), for Teensy-class microcontrollers.

The output is ``<name>.h`` and ``<name>.c``; they need only ``<math.h>`` (expf, sqrtf) and no allocation. Every
network runs layer by layer on stack buffers of the widest layer, so RAM use is a few hundred bytes and the weights
live in flash (``static const``). The functions compute what :meth:`CascadeModel.predict` computes, in float32.
"""

from __future__ import annotations

import contextlib
import re
from pathlib import Path
from typing import Sequence

import numpy as np

from calib.atomic import atomic_file, new_dirs
from calib.errors import InputError, ModelError
from models.cascade import CLASSES, CascadeModel
from models.check import check_info
from models.features import ALL_FEATURES
from models.guard import MixtureGuard
from models.infer import ACTIVATIONS, Mlp

# What may stand inside a generated C comment: nothing that could end it (``*/``) or the line.
_COMMENT_SAFE = re.compile(r"[A-Za-z0-9_ ,.()-]*")


def _comment(text: str) -> str:
    """``text`` for a C comment, refused unless it is plainly safe there (the caller validated its source)."""
    if not _COMMENT_SAFE.fullmatch(text):
        raise ModelError(f"refusing to write {text[:60]!r} into a C comment")
    return text


def _f(x: float) -> str:
    """A float32 literal that round-trips (9 significant digits); a value float32 cannot hold is refused."""
    with np.errstate(over="ignore"):
        v = float(np.float32(x))
    if not np.isfinite(v):
        raise ModelError(f"the model holds {x!r}, which is no finite float32: cannot export it to C")
    if v == 0.0:
        return "0.0f"
    s = f"{v:.9g}"
    if "e" not in s and "." not in s:
        s += ".0"
    return s + "f"


def _array(name: str, values: Sequence[float], per_line: int = 8) -> str:
    vals = [_f(v) for v in values]
    lines = [", ".join(vals[i: i + per_line]) for i in range(0, len(vals), per_line)]
    body = ",\n    ".join(lines)
    return f"static const float {name}[{len(vals)}] = {{\n    {body}\n}};\n"


def _net_code(prefix: str, net: Mlp) -> tuple[str, str, int]:
    """Weight tables and a function ``static float <prefix>(const float *z)`` returning the network's output."""
    decl: list[str] = []
    body: list[str] = []
    widest = max(w.shape[1] for w in net.weights)
    src = "z"
    for i, (w, b) in enumerate(zip(net.weights, net.biases)):
        n_in, n_out = w.shape
        decl.append(_array(f"{prefix}_w{i}", w.T.reshape(-1).tolist()))  # row per output unit
        decl.append(_array(f"{prefix}_b{i}", b.tolist()))
        dst = "h0" if i % 2 == 0 else "h1"
        if i == len(net.weights) - 1:
            body.append(f"    return oluc_dot({prefix}_w{i}, {prefix}_b{i}[0], {src}, {n_in});")
        else:
            act = net.activations[i]
            body.append(f"    oluc_dense({prefix}_w{i}, {prefix}_b{i}, {src}, {n_in}, {n_out}, {dst}, OLUC_ACT_{act.upper()});")
        src = dst
    bufs = f"h0[{widest}], h1[{widest}]" if len(net.weights) > 2 else f"h0[{widest}]"
    fn = f"static float {prefix}(const float *z)\n{{\n    float {bufs};\n" + "\n".join(body) + "\n}\n"
    if net.n_out != 1:
        raise InputError("export-c supports networks with one output")
    return "".join(decl), fn, widest


def _guard_c(guard: MixtureGuard | None) -> str:
    """C statements setting ``m``, the p the mixture is taken at (:mod:`models.guard`): p itself without a guard,
    else 1 - w(p) (1 - p) with w piecewise linear between the guard's knots."""
    if guard is None:
        return "    m = p;\n"
    k = len(guard.knots_p)
    knots = ", ".join(_f(v) for v in guard.knots_p)
    weights = ", ".join(_f(v) for v in guard.weights)
    return (f"    {{\n        static const float knots[{k}] = {{{knots}}};\n"
            f"        static const float w[{k}] = {{{weights}}};\n"
            "        int k = 0;\n"
            f"        while (k < {k - 2} && p > knots[k + 1]) ++k;\n"
            "        m = 1.0f - (w[k] + (w[k + 1] - w[k]) * (p - knots[k]) / (knots[k + 1] - knots[k])) * (1.0f - p);\n"
            "    }\n")


def generate_c(model: CascadeModel, name: str = "oluc_cascade") -> tuple[str, str]:
    """(header text, source text) for ``model``.

    Everything of the model that reaches the C text is checked here too, whoever built the model: the data hash is
    a SHA-256 hex digest, the feature names, activations and combine mode are the known ones, every number is a
    finite float32 (printed by :func:`_f`), and comment text holds nothing that could close the comment.
    """
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
        raise InputError(f"'{name}' is not a valid C identifier for the exported files")
    _check_exportable(model)
    guard = name.upper() + "_H"
    nf = len(model.features)
    feats = _comment(", ".join(model.features))
    data_hash = _comment(str(model.info.get("data_sha256") or "unknown"))
    header = f"""/* {name}.h: OLUC UWB ranging bias correction cascade (LaNANN -> LBCANN | NBCANN), generated by
 * `oluc export-c`. Dependency-free C99, float32. Features, in order: {feats}.
 * Model data hash: {data_hash}
 */
#ifndef {guard}
#define {guard}

#ifdef __cplusplus
extern "C" {{
#endif

#define {name.upper()}_N_FEATURES {nf}

typedef struct {{
    float p_los;         /* probability of line of sight */
    float range_m;       /* corrected range ({_comment(model.combine)}) */
    float sigma_m;       /* its standard deviation */
    float range_los_m;   /* LBCANN: bias-free range if LoS */
    float sigma_los_m;
    float range_nlos_m;  /* NBCANN: bias-free range if NLoS */
    float sigma_nlos_m;
}} {name}_result;

/* features: {feats} (raw units: m, dBm, dB). */
void {name}(const float features[{name.upper()}_N_FEATURES], {name}_result *out);

/* From the radio's range and powers; pm_db = rss_dbm - fppl_dbm. Unused powers may be passed as 0. */
void {name}_measurement(float range_m, float rss_dbm, float fppl_dbm, {name}_result *out);

#ifdef __cplusplus
}}
#endif

#endif /* {guard} */
"""
    parts: list[str] = []
    fns: list[str] = []
    parts.append(_array("oluc_mean", model.standardizer.mean.tolist()))
    parts.append(_array("oluc_std", model.standardizer.std.tolist()))
    calls: dict[str, list[str]] = {}
    groups = [("lanann", list(model.lanann))]
    for c in CLASSES:
        groups.append((f"{c}_mean", list(model.regressors[c].nets)))
        groups.append((f"{c}_sigma", [model.regressors[c].sigma_net]))
    for gname, nets in groups:
        calls[gname] = []
        for m, net in enumerate(nets):
            prefix = f"oluc_{gname}_{m}"
            d, fn, _ = _net_code(prefix, net)
            parts.append(d)
            fns.append(fn)
            calls[gname].append(prefix)

    def mean_expr(gname: str) -> str:
        terms = " + ".join(f"{p}(z)" for p in calls[gname])
        n = len(calls[gname])
        return terms if n == 1 else f"({terms}) / {n}.0f"

    ri = model.features.index("range_m")
    los, nlos = model.regressors["los"], model.regressors["nlos"]

    def regress(var: str, r, gname: str) -> str:
        y = f"{mean_expr(gname + '_mean')} * {_f(r.out_std)} + {_f(r.out_mean)}"
        if r.target == "bias":
            return f"    {var} = features[{ri}] - ({y});"
        return f"    {var} = {y};"

    if model.combine == "routed":
        combine = (f"    if (p >= {_f(model.p_threshold)}) {{ out->range_m = r_l; out->sigma_m = s_l; }}\n"
                   f"    else {{ out->range_m = r_n; out->sigma_m = s_n; }}")
    else:
        combine = (_guard_c(model.guard) + "    q = 1.0f - m;\n"
                   "    out->range_m = m * r_l + q * r_n;\n"
                   "    out->sigma_m = sqrtf(m * s_l * s_l + q * s_n * s_n + m * q * (r_l - r_n) * (r_l - r_n));")
    sig_l = f"{mean_expr('los_sigma')} + {_f(los.log_sigma_offset)}"
    sig_n = f"{mean_expr('nlos_sigma')} + {_f(nlos.log_sigma_offset)}"
    picks = {"range_m": "range_m", "rss_dbm": "rss_dbm", "fppl_dbm": "fppl_dbm", "pm_db": "rss_dbm - fppl_dbm"}
    fill = "\n".join(f"    f[{i}] = {picks[f]};" for i, f in enumerate(model.features))
    source = f"""/* {name}.c: generated by `oluc export-c`; see {name}.h. */
#include <math.h>
#include "{name}.h"

#define OLUC_ACT_RELU 0
#define OLUC_ACT_SIGMOID 1
#define OLUC_ACT_TANH 2

{"".join(parts)}
static float oluc_dot(const float *w, float b, const float *x, int n)
{{
    int i;
    float s = b;
    for (i = 0; i < n; ++i) s += w[i] * x[i];
    return s;
}}

static float oluc_sigmoid(float z)
{{
    if (z >= 0.0f) return 1.0f / (1.0f + expf(-z));
    {{ float e = expf(z); return e / (1.0f + e); }}
}}

static void oluc_dense(const float *w, const float *b, const float *x, int n_in, int n_out, float *y, int act)
{{
    int j;
    for (j = 0; j < n_out; ++j) {{
        float s = oluc_dot(w + j * n_in, b[j], x, n_in);
        if (act == OLUC_ACT_RELU) s = s > 0.0f ? s : 0.0f;
        else if (act == OLUC_ACT_SIGMOID) s = oluc_sigmoid(s);
        else s = tanhf(s);
        y[j] = s;
    }}
}}

{"".join(fns)}
void {name}(const float features[{name.upper()}_N_FEATURES], {name}_result *out)
{{
    float z[{name.upper()}_N_FEATURES];
    float p, r_l, r_n, s_l, s_n;
    int i;
{"    float q, m;" if model.combine == "mixture" else ""}
    for (i = 0; i < {name.upper()}_N_FEATURES; ++i) z[i] = (features[i] - oluc_mean[i]) / oluc_std[i];
    p = oluc_sigmoid(-({mean_expr("lanann")}));
{regress("r_l", los, "los")}
{regress("r_n", nlos, "nlos")}
    s_l = expf({sig_l});
    s_n = expf({sig_n});
    out->p_los = p;
    out->range_los_m = r_l;
    out->sigma_los_m = s_l;
    out->range_nlos_m = r_n;
    out->sigma_nlos_m = s_n;
{combine}
}}

void {name}_measurement(float range_m, float rss_dbm, float fppl_dbm, {name}_result *out)
{{
    float f[{name.upper()}_N_FEATURES];
    (void)rss_dbm;
    (void)fppl_dbm;
{fill}
    {name}(f, out);
}}
"""
    return header, source


def _check_exportable(model: CascadeModel) -> None:
    check_info(dict(model.info))
    unknown = [f for f in model.features if f not in ALL_FEATURES]
    if unknown:
        raise ModelError(f"unknown feature(s) {unknown!r}: cannot export them to C")
    if model.combine not in ("routed", "mixture"):
        raise ModelError(f"unknown combine mode {model.combine!r}")
    nets = [*model.lanann, *(n for r in model.regressors.values() for n in (*r.nets, r.sigma_net))]
    if any(a not in ACTIVATIONS for n in nets for a in n.activations):
        raise ModelError("a network has an unknown activation: cannot export it to C")


def export_c(model: CascadeModel, out_dir: str | Path, *, name: str = "oluc_cascade") -> list[Path]:
    """Write ``<name>.h`` and ``<name>.c`` into ``out_dir``; returns their paths."""
    header, source = generate_c(model, name)
    with new_dirs(out_dir) as d:
        h, c = d / f"{name}.h", d / f"{name}.c"
        # Both written before either replaces its old version: a full disk leaves the old pair, not a mixed one.
        with contextlib.ExitStack() as stack:
            for path, text in ((h, header), (c, source)):
                stack.enter_context(atomic_file(path)).write(text)
    return [h, c]
