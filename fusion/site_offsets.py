"""The site's per-anchor constant range offsets (BRIEF sec. 6 ``[range_offsets_m]``), applied in one place.

Every estimator path (``oluc localize``, batch, live) subtracts them from the range the estimators take through
:func:`apply_range_offsets`. For raw ranges that is the raw ``range_m`` (the BRIEF's contract); where a cascade
corrected the ranges first, it is the corrected range: ``oluc calib site --model M`` fits the offsets on M's
output, so a site file's offsets belong with the range source they were fitted on (a file fitted on raw ranges
holds the antenna delay, which a lab-trained cascade has already removed once).
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
from numpy.typing import NDArray

from calib.io.site import Site


def apply_range_offsets(
    anchor: NDArray, range_m: NDArray[np.float64], offsets_m: Mapping[str, float],
) -> NDArray[np.float64]:
    """(N,) range_m less each row's anchor offset (anchors without one: unchanged). anchor: (N,) ids."""
    r = np.asarray(range_m, dtype=np.float64)
    if not offsets_m:
        return r
    off = np.array([offsets_m.get(str(a), 0.0) for a in anchor], dtype=np.float64)
    return r - off


def site_range_offsets(site: Site) -> dict[str, float]:
    """The site's offsets by anchor id (empty when the file has none)."""
    return {str(k): float(v) for k, v in site.range_offsets_m.items()}
