"""The mixture guard: how much of the NLoS regressor's share the combined output takes, as a function of p(LoS).

The p-weighted mixture takes the NLoS regressor's range with weight 1 - p. Where LaNANN is unsure, or wrong about
whole links (held-out LoS links called NLoS), that share moves LoS ranges by the NLoS correction, decimetres the wrong
way. The guard scales the share by w(p) in [0, 1], piecewise linear between knots in p, fitted on the validation
part: the combined output is the mixture at p' = 1 - w(p) (1 - p). w = 1 everywhere is the plain mixture; w = 0 is
LBCANN alone, itself shrunk toward the LoS class offset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np
from numpy.typing import NDArray

KNOTS_P = (0.0, 0.25, 0.5, 0.75, 1.0)


@dataclass(frozen=True)
class MixtureGuard:
    knots_p: tuple[float, ...]
    weights: tuple[float, ...]   # w at each knot, in [0, 1]

    def __post_init__(self) -> None:
        k = np.asarray(self.knots_p, dtype=np.float64)
        if len(k) < 2 or len(self.weights) != len(k) or np.any(np.diff(k) <= 0) or k[0] != 0.0 or k[-1] != 1.0:
            raise ValueError("a guard needs increasing knots from 0 to 1 and one weight per knot")
        if not all(math.isfinite(w) and 0.0 <= w <= 1.0 for w in self.weights):
            raise ValueError(f"guard weights must lie in [0, 1], got {self.weights}")

    def share(self, p_los: NDArray[np.float64]) -> NDArray[np.float64]:
        """w(p) for each row (NaN stays NaN)."""
        return np.interp(p_los, self.knots_p, self.weights)

    def mixture_p(self, p_los: NDArray[np.float64]) -> NDArray[np.float64]:
        """The p the mixture is taken at: 1 - w(p) (1 - p)."""
        return 1.0 - self.share(p_los) * (1.0 - p_los)

    def mixture_p_one(self, p_los: float) -> float:
        """:meth:`mixture_p` of one row, in plain Python (numpy's call overhead is most of the one-row budget)."""
        k, w = self.knots_p, self.weights
        i = 0
        while i < len(k) - 2 and p_los > k[i + 1]:
            i += 1
        share = w[i] + (w[i + 1] - w[i]) * (p_los - k[i]) / (k[i + 1] - k[i])
        return 1.0 - share * (1.0 - p_los)

    def as_dict(self) -> dict:
        return {"knots_p": list(self.knots_p), "weights": list(self.weights)}

    @classmethod
    def from_dict(cls, d: Mapping) -> "MixtureGuard":
        return cls(tuple(float(k) for k in d["knots_p"]), tuple(float(w) for w in d["weights"]))
