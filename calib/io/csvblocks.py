"""Reading large headed CSV files block-wise as columns, and the rule for a last row cut short.

A file is read in blocks of whole lines. A block without quotes and without a lone CR holds one row per line and one
field per comma: its fields are located with numpy and parsed as columns (:mod:`calib.io.decimals`), with no Python
object per cell. A reader hands any block it is unsure of to its exact row-by-row parser (the csv module), which
gives the error, file, line and column; from a block with a quote on, the rest of the file is read that way, since a
quoted field may hold a line end.

A cut last row (BRIEF sec. 2: writers end every row with a line end; a writer stopped mid-row by a kill or a full
disk leaves none): the last row is *cut* when the file does not end in a line end and that row fails its checks,
has fewer fields than the header, or ends in a cell no complete row ends in: an empty cell, or a number that stops
in ``.``, ``e``, ``E``, ``+`` or ``-`` (``4.25`` cut to ``4.``). A cut row is dropped with a warning naming it; a
last row without a line end that passes all of these is kept (an editor that saves no final newline).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError
from calib.io.decimals import loadtxt_rows, parse_floats
from calib.io.inputfile import open_regular

log = logging.getLogger(__name__)

BLOCK_BYTES = 4 << 20
_NUMBER_PREFIX_ENDS = (".", "e", "E", "+", "-")


def cut_reason(cells: list[str], ncol: int, numeric_last: bool) -> str | None:
    """Why an unterminated last row looks cut short, or None when it looks complete (its checks aside)."""
    if len(cells) < ncol:
        return f"has {len(cells)} of {ncol} fields"
    last = cells[-1].strip() if cells else ""
    if last == "":
        return "ends in an empty cell"
    if numeric_last and last.endswith(_NUMBER_PREFIX_ENDS):
        return f"ends in '{last}', the start of a number"
    return None


def warn_cut(path: str, line: int, why: str) -> None:
    log.warning("%s:%d: last row has no line end and %s: dropped as cut short (the writer stopped mid-row)",
                path, line, why)


def open_bytes(path: str | Path) -> BinaryIO:
    try:
        return open_regular(path)
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror}", path=str(path)) from None


def check_text(path: str | Path, fh: BinaryIO | None, data: bytes | None = None) -> None:
    """The checks the exact readers make on the whole text first: UTF-8 throughout, then no NUL byte.
    Streams ``fh`` (rewound after) or checks ``data``. Lines are counted only to name a fault."""
    path_s = str(path)
    offset, nul_at, first = 0, None, True
    for block in _raw_blocks(fh, data):
        bom = 3 if first and block.startswith(b"\xef\xbb\xbf") else 0
        first = False
        if not block.isascii():
            try:
                block[bom:].decode("utf-8")
            except UnicodeDecodeError as exc:
                at = offset + bom + exc.start
                raise InputError("not UTF-8 text", path=path_s, line=_line_at(fh, data, at)) from None
        if nul_at is None and (k := block.find(b"\x00")) >= 0:
            nul_at = offset + k
        offset += len(block)
    if nul_at is not None:
        raise InputError("NUL byte in a CSV file", path=path_s, line=_line_at(fh, data, nul_at))
    if fh is not None:
        fh.seek(0)


def _line_at(fh: BinaryIO | None, data: bytes | None, offset: int) -> int:
    """The line number of byte ``offset`` of the file (read again from its start) or of ``data``."""
    if data is not None:
        return data.count(b"\n", 0, offset) + 1
    assert fh is not None
    fh.seek(0)
    line, pos = 1, 0
    while pos < offset and (chunk := fh.read(min(BLOCK_BYTES, offset - pos))):
        line += chunk.count(b"\n")
        pos += len(chunk)
    return line


def _raw_blocks(fh: BinaryIO | None, data: bytes | None) -> Iterator[bytes]:
    """Blocks cut after a line end, so no UTF-8 character and no line is split between two."""
    if data is not None:
        yield data
        return
    assert fh is not None
    carry = b""
    while chunk := fh.read(BLOCK_BYTES):
        buf = carry + chunk if carry else chunk
        cut = buf.rfind(b"\n") + 1
        if cut:
            yield buf[:cut]
        carry = buf[cut:]
    if carry:
        yield carry


@dataclass
class TextBlock:
    """Whole lines of the file from ``line``; ``plain``: no quote and no lone CR (one row per line, one field per
    comma); ``final``: the file's last block; ``terminated``: it ends in a line end."""

    data: bytes
    line: int
    plain: bool
    final: bool
    terminated: bool


def text_blocks(fh: BinaryIO | None, data: bytes | None = None) -> Iterator[TextBlock]:
    """The file (after its header line, which the caller reads first with :func:`header_line`) block by block."""
    blocks = _raw_blocks(fh, data)
    pending: bytes | None = None
    line = 1
    for block in blocks:
        if pending is not None:
            yield _text_block(pending, line, final=False)
            line += pending.count(b"\n")
        pending = block
    if pending is not None:
        yield _text_block(pending, line, final=True)


def _text_block(data: bytes, line: int, *, final: bool) -> TextBlock:
    terminated = data.endswith((b"\n", b"\r"))
    plain = b'"' not in data and data.count(b"\r") == data.count(b"\r\n")
    return TextBlock(data, line, plain, final, terminated)


@dataclass
class Fields:
    """The fields of a plain block whose every line holds exactly ``ncol`` fields: (N, ncol) starts and ends."""

    a: NDArray[np.uint8]
    start: NDArray[np.intp]
    end: NDArray[np.intp]
    first_line: int
    data: bytes  # the block's text (CR LF as LF)

    def __len__(self) -> int:
        return len(self.start)

    def column_width(self, j: int) -> NDArray[np.intp]:
        return self.end[:, j] - self.start[:, j]


def split_fields(data: bytes, ncol: int, first_line: int) -> Fields | None:
    """Fields of a plain block of terminated lines, or None where a line has another number of fields (or is
    blank): the exact reader then says which."""
    if b"\r" in data:
        data = data.replace(b"\r\n", b"\n")
    a = np.frombuffer(data, dtype=np.uint8)
    ends = np.flatnonzero(a == 10)
    commas = np.flatnonzero(a == 44)
    n = len(ends)
    if len(commas) != n * (ncol - 1):
        return None
    per_line = np.diff(np.searchsorted(commas, ends), prepend=0)
    if np.any(per_line != ncol - 1):
        return None
    starts = np.empty(n, dtype=np.intp)
    starts[:1] = 0
    starts[1:] = ends[:-1] + 1
    c = commas.reshape(n, ncol - 1)
    return Fields(a, np.column_stack([starts, c + 1]), np.column_stack([c, ends]), first_line, data)


def column_cells(f: Fields, j: int) -> list[bytes]:
    """The cells of column j as bytes: the column's bytes and the separator after each, split at those."""
    s, e = f.start[:, j], f.end[:, j]
    marks = np.zeros(len(f.a) + 1, dtype=np.int8)
    marks[s] = 1  # starts are distinct, ends too; an empty cell has its start at its end: 1 - 1 = 0
    marks[e] -= 1
    keep = np.cumsum(marks[:-1], dtype=np.int8).view(np.bool_)
    keep[e] = True
    sep = b"\n" if j == f.start.shape[1] - 1 else b","
    return f.a[keep].tobytes().split(sep)[:-1]


def strings(f: Fields, j: int, ncol: int, *, strip: bool) -> tuple[NDArray, NDArray[np.int64], list[str]]:
    """Column j as str objects (one object per distinct value), each row's code, and the distinct values."""
    width = f.column_width(j)
    if len(width) and width.max() <= 8:
        return _short_strings(f, j, width, strip=strip)
    col = column_cells(f, j)
    names: list[str] = []
    code_of: dict[str, int] = {}
    code_for: dict[bytes, int] = {}
    for cell in set(col):
        name = cell.decode("utf-8")
        name = name.strip() if strip else name
        code_for[cell] = code_of.setdefault(name, len(names))
        if code_for[cell] == len(names):
            names.append(name)
    codes = np.fromiter(map(code_for.__getitem__, col), dtype=np.int64, count=len(col))
    return np.array(names + [""], dtype=object)[:-1][codes] if names else np.zeros(0, dtype=object), codes, names


def loadtxt_columns(data: bytes, usecols: list[int], n_rows: int) -> NDArray[np.float64] | None:
    """:func:`calib.io.decimals.loadtxt_rows` of an ASCII block of ``n_rows`` rows, or None (non-ASCII included)."""
    if not usecols or not data.isascii():
        return None
    return loadtxt_rows(data.decode("ascii"), usecols, n_rows)


def _short_strings(f: Fields, j: int, width: NDArray[np.intp], *, strip: bool):
    """:func:`strings` of a column whose cells are 8 bytes or less: each cell is keyed in numpy as its bytes
    zero-padded to a uint64 (the text holds no NUL, checked first, so equal keys are equal cells)."""
    s = f.start[:, j]
    grid = f.a[np.minimum(s[:, None] + np.arange(8), len(f.a) - 1)]
    grid[np.arange(8)[None, :] >= width[:, None]] = 0
    keys = np.ascontiguousarray(grid).view(np.uint64).ravel()
    uniq, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    raw = f.a.tobytes()
    names: list[str] = []
    code_of: dict[str, int] = {}
    code_for = np.empty(len(uniq), dtype=np.int64)
    for k, i in enumerate(first.tolist()):
        name = raw[s[i] : s[i] + width[i]].decode("utf-8")
        name = name.strip() if strip else name
        code_for[k] = code_of.setdefault(name, len(names))
        if code_for[k] == len(names):
            names.append(name)
    codes = code_for[inverse.ravel()]
    return np.array(names + [""], dtype=object)[:-1][codes], codes, names


def floats(f: Fields, j: int, ncol: int) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """``float()`` of column j, and where it is a finite number; NaN for an empty or unparsable cell."""
    try:
        values = np.fromiter(map(float, column_cells(f, j)), dtype=np.float64, count=len(f))
        return values, np.isfinite(values)
    except ValueError:  # empty or bad cells: parsed one by one in numpy, float() only for the odd ones
        return parse_floats(f.a, f.start[:, j], f.end[:, j])
