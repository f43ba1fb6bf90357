"""Columnar parsing of a block of recorded lines, for reading large recordings fast (BRIEF sec. 2).

A recording's lines are ``<t_host_s> <bytes as received>\\n``. :func:`scan_block` classifies every line of a block
with numpy and parses the plain ``R`` and ``D`` lines (one prefix space, the right number of commas, at most a
trailing CR and an ``*HH`` checksum) column-wise; every other line goes through :func:`calib.protocol.parse_line`,
the one definition of the rules. The fast path accepts a line only where ``parse_line`` would accept it with the same
values, and gives every line it is unsure of to ``parse_line``: the two never disagree (tests/test_linescan.py).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calib import dw1000
from calib.decimals import loadtxt_rows, parse_floats
from calib.protocol import BadLine, Banner, parse_line

REGISTERS = ("fp_ampl1", "fp_ampl2", "fp_ampl3", "cir_pwr", "rxpacc", "prf_mhz")
_NL, _CR, _SP, _COMMA, _STAR, _DOT = 10, 13, 32, 44, 42, 46
_HEX = np.full(256, 255, dtype=np.uint8)
for _i, _c in enumerate(b"0123456789ABCDEF"):
    _HEX[_c] = _i
    _HEX[bytes([_c]).lower()[0]] = _i


class PrefixProblem(Exception):
    """A line's time prefix is missing, not a finite number, or goes backwards: the caller's exact reader says how."""


@dataclass
class Block:
    """The readings of one block, in line order. ``registers`` is None when no line of the block carried them."""

    t_host_s: NDArray[np.float64]
    t_dev_ms: NDArray[np.float64]
    anchor: NDArray  # object, str
    range_m: NDArray[np.float64]
    rss_dbm: NDArray[np.float64]
    fppl_dbm: NDArray[np.float64]
    registers: NDArray[np.float64] | None  # (N, 6)
    bad: Counter
    last_t_s: float  # host time of the block's last line, good or bad
    banners: int = 0  # device greetings: neither readings nor bad lines
    tag: NDArray | None = None  # object, str: a gateway T line's tag, "" for other lines; None: no T line in the block
    first_bad: tuple[int, str] | None = None  # the first bad line: its index in the block, and why


class _Positions:
    """Sorted positions of the bytes the rules look at, and per-line counts of them."""

    def __init__(self, a: NDArray[np.uint8], buf: bytes) -> None:
        self.a = a
        self.text = buf.decode("ascii") if buf.isascii() else None
        self.at = {byte: np.flatnonzero(a == byte) for byte in (_SP, _COMMA, _CR, _STAR)}

    def per_line(self, byte: int, ends: NDArray[np.intp]) -> NDArray[np.intp]:
        """How many of ``byte`` each line holds (the lines end at ``ends`` and cover the block)."""
        return np.diff(np.searchsorted(self.at[byte], ends), prepend=0)


def _lines_text(a: NDArray[np.uint8], s: NDArray[np.intp], e: NDArray[np.intp]) -> str | None:
    """The bytes a[s[i]:e[i]] of each i as one line each (ASCII text), or None where they are not all ASCII."""
    marks = np.zeros(len(a) + 1, dtype=np.int8)
    marks[s] = 1  # starts are distinct, ends too, and s[i] < e[i]
    marks[e] -= 1
    keep = np.cumsum(marks[:-1], dtype=np.int8).view(np.bool_)
    keep[e] = True
    out = a[keep]
    out[np.cumsum(e - s + 1) - 1] = _NL
    raw = out.tobytes()
    return raw.decode("ascii") if raw.isascii() else None


def _loadtxt(a: NDArray[np.uint8], s, e, usecols: tuple[int, ...]) -> NDArray[np.float64] | None:
    """numpy.loadtxt (its C parser: float()'s strtod on the stripped field) of comma-separated fields a[s:e], or
    None where it refuses any: the callers' parsers then decide field by field."""
    text = _lines_text(a, s, e)
    return loadtxt_rows(text, usecols, len(s)) if text is not None else None


def _prefix_spaces(pp: _Positions, starts: NDArray[np.intp], ends: NDArray[np.intp]) -> NDArray[np.intp]:
    """Each line's first space, which ends its time prefix. PrefixProblem where a line has none or no time."""
    spaces = pp.at[_SP]
    k = np.searchsorted(spaces, starts)
    if np.any(k >= len(spaces)):
        raise PrefixProblem
    sp = spaces[k]
    if np.any(sp >= ends) or np.any(sp == starts):
        raise PrefixProblem
    return sp


def _check_times(t: NDArray[np.float64], prev_t_s: float) -> None:
    if not np.isfinite(t).all() or t[0] < prev_t_s or np.any(np.diff(t) < 0):
        raise PrefixProblem


def _prefix_times(pp: _Positions, starts: NDArray[np.intp], sp: NDArray[np.intp], prev_t_s: float):
    """The time of each line. PrefixProblem where any prefix is not a good time."""
    # A time with a comma would be split by loadtxt: those go to float() field by field.
    grid = _loadtxt(pp.a, starts, sp, (0,)) if not _has_comma_before(pp, starts, sp) else None
    t = np.ascontiguousarray(grid[:, 0]) if grid is not None else parse_floats(pp.a, starts, sp)[0]
    _check_times(t, prev_t_s)
    return t


def _whole_r_block(pp: _Positions, sp, pay_end, ends) -> NDArray[np.float64] | None:
    """Where every line of an ASCII block is a plain R line: (t, t_ms, range, rss, fppl) of each, read by one
    numpy.loadtxt over the block with the prefix space made a comma and the checksum and CR made spaces (which
    loadtxt, like float(), strips). None where loadtxt refuses a field."""
    m = pp.a.copy()
    m[sp] = _COMMA
    for k in range(4):  # at most "*HH" and a CR follow the payload
        pos = pay_end + k
        m[pos[pos < ends]] = _SP
    return loadtxt_rows(m.tobytes().decode("ascii"), (0, 2, 4, 5, 6), len(sp))


def _has_comma_before(pp: _Positions, starts: NDArray[np.intp], sp: NDArray[np.intp]) -> bool:
    commas = pp.at[_COMMA]
    return bool(np.any(np.searchsorted(commas, sp) != np.searchsorted(commas, starts)))


def _plain_lines(pp: _Positions, starts, ends, body) -> tuple[NDArray[np.bool_], NDArray[np.intp], NDArray[np.intp]]:
    """Lines the columnar path may take (one space, no CR but a trailing one, no ``*`` but a good checksum, no
    comma outside the payload), each line's payload end, and its number of commas in the payload."""
    a = pp.a
    last = len(a) - 1
    cr = a[ends - 1] == _CR
    pay_end = ends - cr
    star = (pay_end - body >= 4) & (a[np.maximum(pay_end - 3, 0)] == _STAR)
    pay_end = pay_end - 3 * star
    # Every comma is in the payload where the prefix holds none (the callers check, or its time would not parse)
    # and a good checksum none.
    n_sp, n_cr, n_comma, n_star = (pp.per_line(b, ends) for b in (_SP, _CR, _COMMA, _STAR))
    plain = (n_sp == 1) & (n_cr == cr) & (n_star == star)
    plain &= (pay_end > body + 1) & (a[np.minimum(body + 1, last)] == _COMMA)
    if np.any(star):
        hi, lo = _HEX[a[np.minimum(pay_end + 1, last)]], _HEX[a[np.minimum(pay_end + 2, last)]]
        xor = np.bitwise_xor.reduceat(a, np.column_stack([body, pay_end]).ravel())[::2]
        good_sum = (hi != 255) & (lo != 255) & (xor == hi.astype(np.uint16) * 16 + lo)
        plain &= ~star | good_sum
    return plain, pay_end, n_comma


def _fields(pp: _Positions, body, pay_end, n_fields: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """(start, end) of every field of lines whose payloads hold exactly n_fields - 1 commas: (N, n_fields) each."""
    commas = pp.at[_COMMA]
    c = commas[np.searchsorted(commas, body)[:, None] + np.arange(n_fields - 1)]
    return np.column_stack([body, c + 1]), np.column_stack([c, pay_end])


def scan_block(buf: bytes, prev_t_s: float = -math.inf) -> Block:
    """Parse ``buf``: whole recorded lines, each ending in ``\\n``. ``prev_t_s``: host time of the line before."""
    a = np.frombuffer(buf, dtype=np.uint8)
    ends = np.flatnonzero(a == _NL)
    n = len(ends)
    if n == 0:
        empty = np.zeros(0)
        return Block(empty, empty, np.zeros(0, dtype=object), empty, empty, empty, None, Counter(), prev_t_s)
    starts = np.empty(n, dtype=np.intp)
    starts[0] = 0
    starts[1:] = ends[:-1] + 1
    pp = _Positions(a, buf)
    sp = _prefix_spaces(pp, starts, ends)
    body = sp + 1
    plain, pay_end, n_comma = _plain_lines(pp, starts, ends, body)
    kind = a[body]
    out = _Columns(n)
    r_lines = plain & (kind == ord("R")) & (n_comma == 5)
    whole = None
    if pp.text is not None and r_lines.all() and not _has_comma_before(pp, starts, sp):
        whole = _whole_r_block(pp, sp, pay_end, ends)
    if whole is not None:
        t = np.ascontiguousarray(whole[:, 0])
        _check_times(t, prev_t_s)
        fs, fe = _fields(pp, body, pay_end, 6)
        _r_fields(pp, fs, fe, np.arange(n), out, numbers=whole[:, 1:])
    else:
        t = _prefix_times(pp, starts, sp, prev_t_s)
        for letter, n_fields, parse in ((b"R", 6, _r_fields), (b"D", 10, _d_fields), (b"T", 7, _t_fields)):
            idx = np.flatnonzero(plain & (kind == letter[0]) & (n_comma == n_fields - 1))
            if len(idx):
                fs, fe = _fields(pp, body[idx], pay_end[idx], n_fields)
                parse(pp, fs, fe, idx, out)
    bad: Counter = Counter()
    banners = 0
    first_bad = None
    for i in np.flatnonzero(~out.good).tolist():
        try:
            out.put(i, parse_line(buf[int(body[i]) : int(ends[i])]))
        except Banner:
            banners += 1
        except BadLine as exc:
            bad[exc.reason] += 1
            first_bad = first_bad or (i, str(exc))
    good = out.good
    regs = out.registers[good] if out.any_registers else None
    tags = out.tag[good] if out.any_tag else None
    return Block(t[good], out.t_dev_ms[good], out.anchor[good], out.range_m[good], out.rss_dbm[good],
                 out.fppl_dbm[good], regs, bad, float(t[-1]), banners=banners, tag=tags, first_bad=first_bad)


class _Columns:
    """Per-line result arrays of a block, filled by the fast path and by parse_line."""

    def __init__(self, n: int) -> None:
        self.t_dev_ms = np.full(n, np.nan)
        self.anchor = np.full(n, "", dtype=object)
        self.range_m = np.full(n, np.nan)
        self.rss_dbm = np.full(n, np.nan)
        self.fppl_dbm = np.full(n, np.nan)
        self.registers = np.full((n, 6), np.nan)
        self.tag = np.full(n, "", dtype=object)
        self.good = np.zeros(n, dtype=np.bool_)
        self.any_registers = False
        self.any_tag = False

    def put(self, i: int, r) -> None:
        self.t_dev_ms[i], self.anchor[i], self.range_m[i] = r.t_dev_ms, r.anchor, r.range_m
        self.rss_dbm[i], self.fppl_dbm[i] = r.rss_dbm, r.fppl_dbm
        if r.registers is not None:
            self.registers[i] = r.registers
            self.any_registers = True
        if r.tag:
            self.tag[i] = r.tag
            self.any_tag = True
        self.good[i] = True


def _anchors(a: NDArray[np.uint8], s: NDArray[np.intp], e: NDArray[np.intp]) -> tuple[NDArray, NDArray[np.bool_]]:
    """Anchor ids as str objects shared between equal ids, and where an id is one the fast path may take: what
    parse_line's _anchor gives (the ASCII id stripped, not empty). Ids of 1..7 bytes are keyed in numpy."""
    width = e - s
    short = (width >= 1) & (width <= 7)
    grid = a[np.minimum(s[:, None] + np.arange(8), len(a) - 1)].copy()
    grid[np.arange(8)[None, :] >= width[:, None]] = 0
    grid[:, 7] = np.minimum(width, 255)
    keys = grid.view(np.uint64).ravel()
    uniq, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    raw = a.tobytes()
    names_u = np.empty(len(uniq), dtype=object)
    for j, i in enumerate(first.tolist()):
        names_u[j] = _anchor_or_none(raw[s[i] : e[i]]) if short[i] else None
    names = names_u[inverse.ravel()]
    ok = names.astype(np.bool_)  # None where refused; every name taken is a non-empty str
    return names, ok


def _anchor_or_none(f: bytes) -> str | None:
    return (f.decode("ascii").strip() or None) if f.isascii() else None


def _check(range_m: NDArray, rss: NDArray, fppl: NDArray) -> NDArray[np.bool_]:
    lo, hi = dw1000.LINE_RANGE_M_LIMITS
    plo, phi = dw1000.POWER_DBM_LIMITS
    with np.errstate(invalid="ignore"):
        ok = (range_m >= lo) & (range_m <= hi) & (rss >= plo) & (rss <= phi)
        return ok & (fppl >= plo) & (fppl <= phi)


def _numbers(pp: _Positions, fs: NDArray[np.intp], fe: NDArray[np.intp], cols: tuple[int, ...]):
    vals, oks = zip(*(parse_floats(pp.a, fs[:, c], fe[:, c]) for c in cols))
    return np.column_stack(vals), np.logical_and.reduce(oks)


def _r_fields(pp: _Positions, fs, fe, idx: NDArray[np.intp], out: _Columns, *, numbers=None) -> None:
    """R lines: ``numbers`` (t_ms, range, rss, fppl) where the caller has them already."""
    grid = numbers if numbers is not None else _loadtxt(pp.a, fs[:, 0], fe[:, -1], (1, 3, 4, 5))
    if grid is not None:
        v, ok = grid, np.all(np.isfinite(grid), axis=1)
    else:
        v, ok = _numbers(pp, fs, fe, (1, 3, 4, 5))
    names, ok_a = _anchors(pp.a, fs[:, 2], fe[:, 2])
    t_ms, rng, rss, fppl = v.T
    ok &= ok_a & _check(rng, rss, fppl)
    j = idx[ok]
    out.t_dev_ms[j], out.anchor[j], out.range_m[j] = t_ms[ok], names[ok], rng[ok]
    out.rss_dbm[j], out.fppl_dbm[j], out.good[j] = rss[ok], fppl[ok], True


def _t_fields(pp: _Positions, fs, fe, idx: NDArray[np.intp], out: _Columns) -> None:
    """Gateway T lines: an R line with the tag's id in field 2."""
    grid = _loadtxt(pp.a, fs[:, 0], fe[:, -1], (1, 4, 5, 6))
    if grid is not None:
        v, ok = grid, np.all(np.isfinite(grid), axis=1)
    else:
        v, ok = _numbers(pp, fs, fe, (1, 4, 5, 6))
    tags, ok_t = _anchors(pp.a, fs[:, 2], fe[:, 2])
    names, ok_a = _anchors(pp.a, fs[:, 3], fe[:, 3])
    t_ms, rng, rss, fppl = v.T
    ok &= ok_t & ok_a & _check(rng, rss, fppl)
    j = idx[ok]
    out.t_dev_ms[j], out.anchor[j], out.range_m[j], out.tag[j] = t_ms[ok], names[ok], rng[ok], tags[ok]
    out.rss_dbm[j], out.fppl_dbm[j], out.good[j] = rss[ok], fppl[ok], True
    if len(j):
        out.any_tag = True


def _d_fields(pp: _Positions, fs, fe, idx: NDArray[np.intp], out: _Columns) -> None:
    cols = (1, 3, 4, 5, 6, 7, 8, 9)
    grid = _loadtxt(pp.a, fs[:, 0], fe[:, -1], cols)
    if grid is not None:
        v, ok = grid, np.all(np.isfinite(grid), axis=1)
    else:
        v, ok = _numbers(pp, fs, fe, cols)
    names, ok_a = _anchors(pp.a, fs[:, 2], fe[:, 2])
    ok &= ok_a
    t_ms, rng = v[:, 0], v[:, 1]
    regs = np.ascontiguousarray(v[:, 2:])
    f1, f2, f3, cir, rxpacc, prf = regs.T
    with np.errstate(invalid="ignore"):
        ok &= ((prf == 16) | (prf == 64)) & (np.minimum(np.minimum(f1, f2), np.minimum(f3, cir)) >= 0)
        ok &= rxpacc >= dw1000.RXPACC_MIN
    rss, fppl = np.full(len(idx), np.nan), np.full(len(idx), np.nan)
    rss[ok] = dw1000.rss_dbm(cir[ok], rxpacc[ok], prf[ok])
    fppl[ok] = dw1000.fppl_dbm(f1[ok], f2[ok], f3[ok], rxpacc[ok], prf[ok])
    # NaN powers (a zero register) are allowed: parse_line keeps them as "not measured".
    plo, phi = dw1000.POWER_DBM_LIMITS
    lo, hi = dw1000.LINE_RANGE_M_LIMITS
    with np.errstate(invalid="ignore"):
        ok &= (rng >= lo) & (rng <= hi)
        ok &= np.isnan(rss) | ((rss >= plo) & (rss <= phi))
        ok &= np.isnan(fppl) | ((fppl >= plo) & (fppl <= phi))
    j = idx[ok]
    out.t_dev_ms[j], out.anchor[j], out.range_m[j] = t_ms[ok], names[ok], rng[ok]
    out.rss_dbm[j], out.fppl_dbm[j], out.registers[j], out.good[j] = rss[ok], fppl[ok], regs[ok], True
    if len(j):
        out.any_registers = True
