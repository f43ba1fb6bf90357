"""Vectorised ``float()`` of many fields of a byte buffer, for the columnar readers.

A field in the plain form ``[-]digits[.digits]`` (what writers of ranges, powers and times print) whose digits make
an integer m < 2**53 is m / 10**k with k <= 22 digits after the point: both are exact doubles, so the one IEEE
division gives the correctly rounded value, which is what ``float()`` returns. Any other field (an exponent,
``inf``, spaces, ``+``, too many digits) goes to ``float()`` itself: the result is always ``float()``'s.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

MAX_WIDTH = 20  # wider fields go to float()
_EXACT = 2**53
_POW10 = 10.0 ** np.arange(23)


def loadtxt_rows(text: str, usecols: Sequence[int], n_rows: int) -> NDArray[np.float64] | None:
    """numpy.loadtxt (its C parser: float()'s strtod on the stripped field) of ``usecols`` of comma-separated
    ASCII text that must hold ``n_rows`` rows, (n_rows, len(usecols)); None where it refuses a field (underscores,
    empty cells, which float() or the readers' rules take) or sees another number of rows (it skips blank lines,
    and may end a line at a lone CR): the callers' parsers then decide field by field."""
    try:
        grid = np.loadtxt(io.StringIO(text, newline="\n"), delimiter=",", comments=None, usecols=list(usecols),
                          dtype=np.float64, ndmin=2, quotechar=None)
    except ValueError:
        return None
    return grid if len(grid) == n_rows else None


def _plain(a: NDArray[np.uint8], s: NDArray[np.intp], width: NDArray[np.intp]):
    """Values of the fields and where each is plain: ``[-]digits[.digits]``, 1..18 digits, m < 2**53.

    Horner's scheme over the character positions: a handful of vector operations per position."""
    n, last = len(s), len(a) - 1
    neg = (a[np.minimum(s, last)] == 45) & (width > 1)
    m = np.zeros(n, dtype=np.int64)
    n_digits = np.zeros(n, dtype=np.int64)
    after = np.zeros(n, dtype=np.int64)  # digits after the point
    seen_dot = np.zeros(n, dtype=np.bool_)
    ok = width <= MAX_WIDTH
    for j in range(int(min(width.max(), MAX_WIDTH))):
        c = a[np.minimum(s + j, last)]
        inside = width > j
        d = c - np.uint8(48)  # uint8 wraps: a non-digit becomes > 9
        digit = (d <= 9) & inside
        dot = (c == 46) & inside
        stray = inside & ~digit & ~dot
        if j == 0:
            stray &= ~neg
        ok &= ~stray & ~(dot & seen_dot)
        m = np.where(digit, m * 10 + d, m)
        n_digits += digit
        after += digit & seen_dot
        seen_dot |= dot
    ok &= (n_digits >= 1) & (n_digits <= 18) & (m < _EXACT)
    value = m / _POW10[np.minimum(after, 22)]
    return np.where(neg, -value, value), ok


def parse_floats(a: NDArray[np.uint8], s: NDArray[np.intp], e: NDArray[np.intp]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """``float(a[s[i]:e[i]])`` for each i, and whether that is a finite number (NaN where not a number)."""
    s = np.asarray(s, dtype=np.intp)
    width = np.asarray(e, dtype=np.intp) - s
    if len(s) == 0:
        return np.zeros(0), np.zeros(0, dtype=np.bool_)
    value, done = _plain(a, s, np.maximum(width, 0))
    value[~done] = math.nan
    rest = ~done & (width > 0)  # an empty field is no number: NaN, without asking float()
    if rest.any():
        raw = a.tobytes()
        for i in np.flatnonzero(rest).tolist():
            try:
                value[i] = float(raw[s[i] : s[i] + width[i]])
            except ValueError:
                value[i] = math.nan
    return value, np.isfinite(value)
