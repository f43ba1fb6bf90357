"""The four-anchor room and its true per-anchor range offsets that the self-calibration tests simulate walks in."""

from __future__ import annotations

import numpy as np

from fusion.types import Anchors

FOUR = Anchors(("A1", "A2", "A3", "A4"),
               np.array([[0.0, 0.0, 2.5], [12.0, 0.0, 2.2], [12.0, 9.0, 2.8], [0.0, 9.0, 2.4]]))
OFFSETS_M = np.array([0.25, 0.30, 0.22, 0.28])  # antenna delay + LoS bias per anchor, m
