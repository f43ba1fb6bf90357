"""The site's per-anchor range calibration (BRIEF sec. 6 ``[range_offsets_m]`` and ``[range_scale]``), applied in
one place.

Every estimator path (``oluc localize``, batch, live) takes ``(range - offset) / scale`` for the range the
estimators use, through :func:`apply_range_offsets`. For raw ranges that is the raw ``range_m`` (the BRIEF's
contract); where a cascade corrected the ranges first, it is the corrected range: ``oluc calib site --model M`` fits
the offsets (and the scale) on M's output, so a site file's calibration belongs with the range source it was fitted
on (a file fitted on raw ranges holds the antenna delay, which a lab-trained cascade has already removed once).

The scale is measured / true range (a clock or propagation-speed error, a few per cent at most): the sigma of a
range is left as it is, since a change of that size in sigma is below how well any sigma is known.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
from numpy.typing import NDArray

from calib.io.site import Site


def apply_range_offsets(
    anchor: NDArray, range_m: NDArray[np.float64], offsets_m: Mapping[str, float],
    scales: Mapping[str, float] | None = None,
) -> NDArray[np.float64]:
    """(N,) ``(range_m - offset) / scale`` with each row's anchor offset and scale (anchors without one: 0 and 1).
    anchor: (N,) ids."""
    r = np.asarray(range_m, dtype=np.float64)
    if offsets_m:
        r = r - np.array([offsets_m.get(str(a), 0.0) for a in anchor], dtype=np.float64)
    if scales:
        r = r / np.array([scales.get(str(a), 1.0) for a in anchor], dtype=np.float64)
    return r


def site_range_offsets(site: Site) -> dict[str, float]:
    """The site's offsets by anchor id (empty when the file has none)."""
    return {str(k): float(v) for k, v in site.range_offsets_m.items()}


def site_range_scales(site: Site) -> dict[str, float]:
    """The site's range scale of every anchor (its own or the site-wide ``default``); empty when the file gives
    none."""
    if not site.range_scale:
        return {}
    return {str(a): float(site.range_scale_of(a)) for a in site.anchor_ids()}
