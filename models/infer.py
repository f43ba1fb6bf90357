"""Numpy inference for the cascade's networks: no torch needed.

Three paths compute the same function:

- :class:`Mlp` runs one network layer by layer in float64: the reference, and what the C export mirrors.
- :class:`MemberStack` runs many rows where the C kernel (:mod:`models.native`) is not built: every network
  separately (its own weights only: no block-diagonal zeros), in float32 on chunks that stay in cache, with
  each layer's bias folded into its matrix through a constant unit, so a layer is one matrix product and one
  in-place activation. Block-diagonal fusion would waste most of its products on zeros here.
- :class:`FusedStack` runs one row, in float32. The networks share their input, so each depth of all of them
  becomes one block-diagonal matrix; the input scaling, the biases and the output scaling are folded in, and a sigmoid
  becomes a tanh whose affine part is folded into the next layer. Per-call overhead of numpy (about 1-2 us per
  operation) is what limits a single measurement, and the fused form needs about ten operations for the whole
  cascade instead of about fifty.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

ACTIVATIONS: tuple[str, ...] = ("sigmoid", "relu", "tanh")

# The float type a fast path computes in (float32 by default, float64 to compare with the reference).
FloatType = type[np.floating[Any]]


def sigmoid(z: NDArray[np.float64]) -> NDArray[np.float64]:
    """Logistic function, stable for large |z|."""
    out = np.empty_like(z)
    pos = z >= 0
    out[pos] = 1.0 / (1.0 + np.exp(-z[pos]))
    ez = np.exp(z[~pos])
    out[~pos] = ez / (1.0 + ez)
    return out


def _activate(name: str, z: NDArray[np.float64]) -> NDArray[np.float64]:
    if name == "relu":
        return np.maximum(z, 0.0)
    if name == "sigmoid":
        return sigmoid(z)
    if name == "tanh":
        return np.tanh(z)
    raise ValueError(f"unknown activation '{name}'")


@dataclass(frozen=True)
class Mlp:
    """A feed-forward network: hidden layers with ``activations``, then a linear output layer.

    weights: per layer an (n_in, n_out) float64 matrix (x @ W + b); biases: per layer (n_out,).
    len(activations) == len(weights) - 1.
    """

    weights: tuple[NDArray[np.float64], ...]
    biases: tuple[NDArray[np.float64], ...]
    activations: tuple[str, ...]

    def __post_init__(self) -> None:
        if len(self.weights) < 1 or len(self.weights) != len(self.biases):
            raise ValueError("an Mlp needs as many bias vectors as weight matrices, and at least one layer")
        if len(self.activations) != len(self.weights) - 1:
            raise ValueError(f"{len(self.weights) - 1} hidden layers need as many activations, got {len(self.activations)}")
        for a in self.activations:
            if a not in ACTIVATIONS:
                raise ValueError(f"unknown activation '{a}'")
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            if w.ndim != 2 or b.shape != (w.shape[1],):
                raise ValueError(f"layer {i}: weight shape {w.shape} does not fit bias shape {b.shape}")
            if i and w.shape[0] != self.weights[i - 1].shape[1]:
                raise ValueError(f"layer {i}: {w.shape[0]} inputs after a layer of {self.weights[i - 1].shape[1]}")
            if not (np.all(np.isfinite(w)) and np.all(np.isfinite(b))):
                raise ValueError(f"layer {i}: weights must be finite")

    @property
    def n_in(self) -> int:
        return int(self.weights[0].shape[0])

    @property
    def n_out(self) -> int:
        return int(self.weights[-1].shape[1])

    @property
    def hidden_units(self) -> tuple[int, ...]:
        return tuple(int(w.shape[1]) for w in self.weights[:-1])

    def forward(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N, n_in) standardised inputs -> (N, n_out) outputs."""
        h = np.asarray(z, dtype=np.float64)
        for w, b, a in zip(self.weights[:-1], self.biases[:-1], self.activations):
            h = _activate(a, h @ w + b)
        return h @ self.weights[-1] + self.biases[-1]

    def as_dict(self) -> dict:
        return {
            "activations": list(self.activations),
            "weights": [w.tolist() for w in self.weights],
            "biases": [b.tolist() for b in self.biases],
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Mlp":
        return cls(
            weights=tuple(np.asarray(w, dtype=np.float64).reshape(len(w), -1) for w in d["weights"]),
            biases=tuple(np.asarray(b, dtype=np.float64).reshape(-1) for b in d["biases"]),
            activations=tuple(str(a) for a in d["activations"]),
        )


@dataclass(frozen=True)
class Head:
    """One output group of a fused stack: the mean of ``nets`` (an ensemble of one or more networks with the same
    inputs and outputs), then the affine map y = mean_out * out_scale + out_offset."""

    nets: tuple[Mlp, ...]
    out_scale: NDArray[np.float64]
    out_offset: NDArray[np.float64]

    def __post_init__(self) -> None:
        if not self.nets:
            raise ValueError("a head needs at least one network")
        n_out = {n.n_out for n in self.nets}
        if len(n_out) != 1 or {n.n_in for n in self.nets} != {self.nets[0].n_in}:
            raise ValueError("the networks of one head must agree in inputs and outputs")
        if self.out_scale.shape != (self.nets[0].n_out,) or self.out_offset.shape != (self.nets[0].n_out,):
            raise ValueError("out_scale and out_offset need one value per output")

    @property
    def n_out(self) -> int:
        return self.nets[0].n_out


def _in_place(act: str, h: NDArray, zeros: NDArray | None = None) -> None:
    """Activation in place; ``zeros`` (same shape) makes the ReLU about three times faster than against the scalar
    0, which numpy does not vectorise."""
    if act == "relu":
        np.maximum(h, 0.0 if zeros is None else zeros, out=h)
    elif act == "tanh":
        np.tanh(h, out=h)
    else:  # sigmoid = 1 / (1 + exp(-z)); exp overflowing to inf gives the right limit 0
        np.negative(h, out=h)
        np.exp(h, out=h)
        h += 1.0
        np.reciprocal(h, out=h)


class MemberStack:
    """Every network of the heads, run separately on many rows (see the module docstring).

    ``forward(x)`` maps raw features (N, F) to the heads' outputs (N, sum of n_out) in head order, after each
    head's ensemble mean and affine output map. The standardisation is done in float64, the networks in ``dtype``.
    """

    def __init__(self, heads: Sequence[Head], mean: NDArray[np.float64], std: NDArray[np.float64], *,
                 dtype: FloatType = np.float32) -> None:
        if not heads:
            raise ValueError("a stack needs at least one head")
        self.mean = np.asarray(mean, np.float64)
        self.std = np.asarray(std, np.float64)
        self.n_features = int(self.mean.shape[0])
        self.dtype = dtype
        starts = np.concatenate([[0], np.cumsum([h.n_out for h in heads])]).astype(int)
        self.n_out = int(starts[-1])
        # per network: [(W with a bias row and a constant column, activation)], output (W, bias row), out columns
        self.nets: list[tuple[list[tuple[NDArray, str]], NDArray, slice]] = []
        for k, h in enumerate(heads):
            for net in h.nets:
                if net.n_in != self.n_features:
                    raise ValueError(f"a network takes {net.n_in} inputs, the stack has {self.n_features} features")
                self.nets.append(self._fold(net, h, len(h.nets), slice(int(starts[k]), int(starts[k + 1]))))

    def _fold(self, net: Mlp, head: Head, members: int, cols: slice):
        hidden: list[tuple[NDArray, str]] = []
        const = 1.0  # value of the previous layer's constant unit
        for w, b, act in zip(net.weights[:-1], net.biases[:-1], net.activations):
            n_in, n_out = w.shape
            wa = np.zeros((n_in + 1, n_out + 1))
            wa[:n_in, :n_out] = w
            wa[n_in, :n_out] = b / const
            wa[n_in, n_out] = 1.0 / const   # the next constant unit's input is 1
            hidden.append((wa.astype(self.dtype), act))
            const = float(_activate(act, np.ones(1))[0])
        w, b = net.weights[-1], net.biases[-1]
        scale = head.out_scale / members
        wa = np.vstack([w * scale[None, :], ((b * head.out_scale + head.out_offset) / members / const)[None, :]])
        return hidden, wa.astype(self.dtype), cols

    def forward(self, x: NDArray[np.float64], *, chunk_rows: int = 2048) -> NDArray[np.float64]:
        x = np.asarray(x)
        if x.ndim != 2 or x.shape[1] != self.n_features:
            raise ValueError(f"expected an (N, {self.n_features}) feature matrix, got shape {x.shape}")
        n = x.shape[0]
        out = np.zeros((n, self.n_out), dtype=np.float64, order="F")  # contiguous columns for the caller
        rows = min(chunk_rows, max(n, 1))
        za = np.empty((rows, self.n_features + 1), dtype=self.dtype)
        za[:, -1] = 1.0
        bufs = [[np.empty((rows, w.shape[1]), dtype=self.dtype) for w, _ in hidden] for hidden, _, _ in self.nets]
        zeros = np.zeros((rows, max(w.shape[1] for hidden, _, _ in self.nets for w, _ in hidden)), self.dtype)
        with np.errstate(over="ignore"):
            for s in range(0, n, chunk_rows):
                e = min(n, s + chunk_rows)
                m = e - s
                za[:m, :-1] = (x[s:e] - self.mean) / self.std
                for (hidden, w_out, cols), nb in zip(self.nets, bufs):
                    h = za[:m]
                    for (w, act), buf in zip(hidden, nb):
                        dst = buf[:m]
                        np.matmul(h, w, out=dst)
                        _in_place(act, dst, zeros[:m, : dst.shape[1]])
                        h = dst
                    out[s:e, cols] += h @ w_out
        return out


# How a column is stored in a fused layer. A sigmoid unit is kept as t = tanh(z / 2), and sigmoid = (1 + t) / 2 is
# folded into whatever consumes it; a finished network's last layer is passed on unchanged ("identity"), and
# through a ReLU where it is non-negative, which costs nothing extra.
_KIND_ORDER = {"tanh": 0, "identity": 1, "relu": 2}  # ReLU last: the constant unit joins its segment


@dataclass(frozen=True)
class _Layer:
    w: NDArray[np.float64]          # (n_in + 1 constant, n_out + 1 constant) except the output layer
    segments: tuple[tuple[str, int, int], ...]  # (kind, start, stop) of columns needing an activation


class FusedStack:
    """All heads of a cascade as one block-diagonal network, for one row at a time (see the module docstring).

    ``forward_one(values)`` maps F raw feature values to the heads' outputs (sum of n_out floats), in head order,
    after each head's affine output map. ``mean`` and ``std`` are the input standardisation shared by every head.
    """

    def __init__(
        self,
        heads: Sequence[Head],
        mean: NDArray[np.float64],
        std: NDArray[np.float64],
        *,
        dtype: FloatType = np.float32,
    ) -> None:
        if not heads:
            raise ValueError("a fused stack needs at least one head")
        n_feat = int(mean.shape[0])
        for h in heads:
            for net in h.nets:
                if not net.activations:
                    raise ValueError("a fused network needs at least one hidden layer")
                if net.n_in != n_feat:
                    raise ValueError(f"a network takes {net.n_in} inputs, the stack has {n_feat} features")
        self.n_features = n_feat
        self.n_out = int(sum(h.n_out for h in heads))
        # Centring happens on the Python floats before they enter the buffer, so only the scaling is folded into
        # the first layer: folding the mean too would cancel large terms (RSS near -90 dBm) in float32.
        self.layers = _fuse(heads, np.zeros(n_feat), np.asarray(std, np.float64), dtype)
        self._single = _SingleWorkspace(self.layers, tuple(float(m) for m in mean), dtype)

    def forward_one(self, values: Sequence[float]) -> list[float]:
        """One measurement: F raw feature values -> n_out outputs as floats. Not thread-safe (shared buffers)."""
        return self._single.run(values)


class _SingleWorkspace:
    """Preallocated buffers and views for one-row inference: no allocation per call.

    Micro-costs decide this path: np.maximum against a zero array takes about half the time of one against the
    scalar 0.0, and centring four values in an explicit tuple beats a comprehension.
    """

    def __init__(self, layers: Sequence[_Layer], means: tuple[float, ...], dtype: FloatType) -> None:
        n_feat = len(means)
        self.x = np.zeros(n_feat + 1, dtype=dtype)
        self.x[-1] = 1.0
        self.xv = self.x[:n_feat]
        self.center = _centerer(means)
        # per layer: input, matrix, output buffer, and per segment (its view, None for tanh or the ReLU's zeros)
        self.steps: list[tuple[NDArray, NDArray, NDArray, list[tuple[NDArray, NDArray | None]]]] = []
        src = self.x
        for layer in layers:
            buf = np.empty(layer.w.shape[1], dtype=dtype)
            views = [(buf[a:b], None if kind == "tanh" else np.zeros(b - a, dtype=dtype))
                     for kind, a, b in layer.segments]
            self.steps.append((src, layer.w, buf, views))
            src = buf
        self.out = src

    def run(self, values: Sequence[float]) -> list[float]:
        self.xv[:] = self.center(values)
        dot, tanh, maximum = np.dot, np.tanh, np.maximum
        for src, w, dst, views in self.steps:
            dot(src, w, out=dst)
            for v, zero in views:
                if zero is None:
                    tanh(v, out=v)
                else:
                    maximum(v, zero, out=v)
        return self.out.tolist()


def _centerer(means: tuple[float, ...]):
    """values -> values minus ``means``, specialised for the usual four features."""
    if len(means) == 4:
        m0, m1, m2, m3 = means
        return lambda v: (v[0] - m0, v[1] - m1, v[2] - m2, v[3] - m3)
    return lambda v: [a - m for a, m in zip(v, means)]


@dataclass(frozen=True)
class _Member:
    net: Mlp
    head: int
    weight: float    # 1 / ensemble size
    out_scale: NDArray[np.float64]
    out_offset: NDArray[np.float64]


def _fuse(heads_in: Sequence[Head], mean: NDArray, std: NDArray, dtype: FloatType) -> list[_Layer]:
    heads = [_Member(net, i, 1.0 / len(h.nets), h.out_scale, h.out_offset)
             for i, h in enumerate(heads_in) for net in h.nets]
    out_start = np.concatenate([[0], np.cumsum([h.n_out for h in heads_in])]).astype(int)
    depth = max(len(h.net.activations) for h in heads)
    n_feat = mean.shape[0]
    # Per head, the current layer's columns: (fused column index of each unit, kind of each unit).
    # The input layer: raw features, then the constant unit at the end.
    prev_cols: list[NDArray[np.intp]] = [np.arange(n_feat) for _ in heads]
    prev_kind: list[str] = ["input" for _ in heads]
    prev_width = n_feat  # columns excluding the constant
    prev_const = n_feat
    first = True
    layers: list[_Layer] = []

    def consumer(w: NDArray, b: NDArray, kind: str, is_first: bool) -> tuple[NDArray, NDArray]:
        """Fold the previous layer's stored form into the weights that read it."""
        if is_first:
            # z = (x - mean) / std  =>  z @ W + b = x @ (W / std) + (b - (mean / std) @ W)
            return w / std[:, None], b - (mean / std) @ w
        if kind == "sigmoid":
            # stored t = tanh(z/2), sigmoid = 0.5 + 0.5 t
            return 0.5 * w, b + 0.5 * w.sum(axis=0)
        return w, b

    for level in range(depth + 1):
        blocks: list[tuple[int, str, NDArray, NDArray]] = []  # (head, kind, W, b) in the head's own units
        for k, h in enumerate(heads):
            n_hidden = len(h.net.activations)
            if level < n_hidden:
                w, b = consumer(h.net.weights[level], h.net.biases[level], prev_kind[k], first)
                act = h.net.activations[level]
                if act == "sigmoid":
                    w, b = 0.5 * w, 0.5 * b  # tanh(z / 2)
                blocks.append((k, act, w, b))
            elif level < depth:
                # finished: pass the last hidden layer on unchanged
                units = len(prev_cols[k])
                blocks.append((k, "pass", np.eye(units), np.zeros(units)))
            else:
                w, b = consumer(h.net.weights[-1], h.net.biases[-1], prev_kind[k], False)
                # the ensemble mean, then the head's affine map (its offset once per head, not per member)
                w = h.weight * w * h.out_scale[None, :]
                b = h.weight * (b * h.out_scale + h.out_offset)
                blocks.append((k, "out", w, b))
        if level < depth:
            def store_kind(k: int, act: str) -> str:
                if act in ("sigmoid", "tanh"):
                    return "tanh"
                if act == "relu":
                    return "relu"
                # a pass-through block keeps what it passes; stored ReLU outputs are >= 0 so a ReLU is exact
                return "relu" if prev_kind[k] == "relu" else "identity"

            kinds = [store_kind(k, act) for k, act, _, _ in blocks]
            order = sorted(range(len(blocks)), key=lambda i: _KIND_ORDER[kinds[i]])
            width = sum(blocks[i][2].shape[1] for i in order)
            w_f = np.zeros((prev_width + 1, width + 1))
            cols_new: list[NDArray[np.intp]] = [np.empty(0, np.intp)] * len(heads)
            kind_new = list(prev_kind)
            segs: list[list] = []
            c = 0
            for i in order:
                k, act, w, b = blocks[i]
                n = w.shape[1]
                rows = prev_cols[k]
                w_f[np.ix_(rows, np.arange(c, c + n))] = w
                w_f[prev_const, c: c + n] = b
                cols_new[k] = np.arange(c, c + n)
                kind_new[k] = act if act != "pass" else prev_kind[k]
                if kinds[i] != "identity":
                    if segs and segs[-1][0] == kinds[i] and segs[-1][2] == c:
                        segs[-1][2] = c + n
                    else:
                        segs.append([kinds[i], c, c + n])
                c += n
            # the constant unit, kept at 1 by a ReLU
            w_f[prev_const, width] = 1.0
            if segs and segs[-1][0] == "relu" and segs[-1][2] == width:
                segs[-1][2] = width + 1
            else:
                segs.append(["relu", width, width + 1])
            layers.append(_Layer(w=w_f.astype(dtype), segments=tuple((s[0], s[1], s[2]) for s in segs)))
            prev_cols, prev_kind = cols_new, kind_new
            prev_width, prev_const = width, width
            first = False
        else:
            w_f = np.zeros((prev_width + 1, int(out_start[-1])))
            for k, _, w, b in blocks:  # members of one head add into its output columns
                c = int(out_start[heads[k].head])
                n = w.shape[1]
                w_f[np.ix_(prev_cols[k], np.arange(c, c + n))] += w
                w_f[prev_const, c: c + n] += b
            layers.append(_Layer(w=w_f.astype(dtype), segments=()))
    return layers
