"""The tag's serial line protocol (BRIEF sec. 2): parse one line into a range reading.

Lines:
  ``R,<t_ms>,<anchor>,<range_m>,<rss_dbm>,<fppl_dbm>``                        processed powers
  ``D,<t_ms>,<anchor>,<range_m>,<fp_ampl1>,<fp_ampl2>,<fp_ampl3>,<cir_pwr>,<rxpacc>,<prf_mhz>``   registers
  ``T,<t_ms>,<tag>,<anchor>,<range_m>,<rss_dbm>,<fppl_dbm>``                  a gateway's line: R with the tag's id
  optional ``*HH`` suffix: XOR of every byte before ``*``;
  arduino-dw1000 ``DW1000Ranging``: ``from: <addr>\\t Range: <m> m\\t RX power: <dBm> dBm[\\t FP power: <dBm> dBm]``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Literal

import numpy as np

from calib import dw1000
from calib.errors import OlucError
from calib.features import MEASURED, feature

# The reasons a line is counted as bad: the four kinds below, and for a well-formed line whose values a DW1000 cannot
# report, the rule it broke (e.g. "range_m out of [-1, 1000] m"), so that the counts say what was wrong.
BadReason = str


def _limits_text(name: str, limits: tuple[float, float], unit: str) -> str:
    return f"{name} out of [{limits[0]:g}, {limits[1]:g}] {unit}"


RANGE_REASON = _limits_text("range_m", dw1000.LINE_RANGE_M_LIMITS, "m")
RSS_REASON = _limits_text("rss_dbm", dw1000.POWER_DBM_LIMITS, "dBm")
FPPL_REASON = _limits_text("fppl_dbm", dw1000.POWER_DBM_LIMITS, "dBm")
RXPACC_REASON = f"rxpacc below {dw1000.RXPACC_MIN:g}"
REGISTER_REASON = "register below 0"


class BadLine(OlucError):
    """A line that is not a reading. ``reason`` says which kind, for counting."""

    def __init__(self, reason: BadReason, detail: str) -> None:
        self.reason: BadReason = reason
        super().__init__(f"{reason}: {detail}")


BANNER_REASON = "banner"


class Banner(BadLine):
    """Not a reading, and not a fault either: a device's greeting or boot message (``OLUC DWM1000 tag fw 1.2
    ready``, ``### TAG ###``, ``device address: 7D:00:...``). Counted apart from the bad lines."""

    def __init__(self, text: str) -> None:
        super().__init__(BANNER_REASON, repr(text))
        self.text = text


# A banner is printable text of words (a space and a word of three letters) and none of a reading's structure: no comma (R and D lines have
# five and nine; a garbled byte leaves the others), no tab (DW1000Ranging's lines), no "from:" and no checksum.
_BANNER = re.compile(rb"^[#=*\[<>A-Za-z0-9][\x20-\x7e]{0,118}$")
_WORD = re.compile(rb"[A-Za-z]{3,}")


def is_banner(line: bytes) -> bool:
    """Whether ``line`` (without its line ending) is a device banner rather than a damaged or unknown reading."""
    return (_BANNER.match(line) is not None and b" " in line and b"," not in line and not line.startswith(b"from:")
            and _WORD.search(line) is not None and not _CHECKSUM_TAIL.search(line))


_CHECKSUM_TAIL = re.compile(rb"\*[0-9A-Fa-f]{2}$")


@dataclass(frozen=True, slots=True)
class Reading:
    """One range from a tag. Powers in dBm, NaN when the line did not carry them. tag: the id a gateway's T line
    names, "" for a line of the port's own tag."""

    t_dev_ms: float
    anchor: str
    range_m: float
    rss_dbm: float
    fppl_dbm: float
    kind: Literal["R", "D", "T", "arduino"]
    registers: tuple[float, float, float, float, float, float] | None = None  # fp_ampl1..3, cir_pwr, rxpacc, prf
    tag: str = ""

    def measured(self) -> dict[str, float]:
        """The measured quantities (:data:`calib.features.MEASURED`) by name."""
        return {m: getattr(self, m) for m in MEASURED}

    def feature(self, name: str) -> float:
        """A cascade feature of this reading (:data:`calib.features.FEATURES`)."""
        return feature(name).of(self.measured())

    @property
    def pm_db(self) -> float:
        return self.feature("pm_db")


def checksum(payload: bytes) -> int:
    c = 0
    for b in payload:
        c ^= b
    return c


def with_checksum(payload: str) -> str:
    """``payload*HH`` for a line the simulator or a test sends."""
    return f"{payload}*{checksum(payload.encode('ascii')):02X}"


_ARDUINO = re.compile(
    rb"^from:\s*([0-9A-Fa-f]+)\s*\t\s*Range:\s*(\S+)\s*m\s*\t\s*RX power:\s*(\S+)\s*dBm"
    rb"(?:\s*\t\s*FP power:\s*(\S+)\s*dBm)?\s*$"
)


def _num(field: bytes, what: str) -> float:
    try:
        v = float(field)
    except ValueError:
        raise BadLine("number", f"{what} {field[:20]!r} is not a number") from None
    if not math.isfinite(v):
        raise BadLine("number", f"{what} {field[:20]!r} is not finite")
    return v


def _check_values(range_m: float, rss_dbm: float, fppl_dbm: float) -> None:
    """BadLine unless the range and the powers (NaN: not carried) are values a DW1000 can report."""
    lo, hi = dw1000.LINE_RANGE_M_LIMITS
    if not lo <= range_m <= hi:
        raise BadLine(RANGE_REASON, f"range {range_m:g} m")
    plo, phi = dw1000.POWER_DBM_LIMITS
    for reason, value in ((RSS_REASON, rss_dbm), (FPPL_REASON, fppl_dbm)):
        if not (math.isnan(value) or plo <= value <= phi):
            raise BadLine(reason, f"{value:g} dBm")


def _d_powers(regs: tuple[float, ...]) -> tuple[float, float]:
    """RSS and FPPL of a D line's registers (fp_ampl1..3, cir_pwr, rxpacc, prf_mhz)."""
    f1, f2, f3, cir, rxpacc, prf = regs
    if prf not in dw1000.A_DB:
        raise BadLine("number", f"PRF {prf:g} MHz is neither 16 nor 64")
    if min(f1, f2, f3, cir) < 0.0:
        raise BadLine(REGISTER_REASON, f"registers {f1:g}, {f2:g}, {f3:g}, {cir:g}")
    if rxpacc < dw1000.RXPACC_MIN:
        raise BadLine(RXPACC_REASON, f"rxpacc {rxpacc:g}: no preamble accumulated, the powers are undefined")
    return float(dw1000.rss_dbm(cir, rxpacc, prf)), float(dw1000.fppl_dbm(f1, f2, f3, rxpacc, prf))


def parse_line(raw: bytes) -> Reading:
    """Parse one received line (with or without its line ending). Raises BadLine."""
    line = raw.rstrip(b"\r\n")
    if not line.strip():
        raise BadLine("empty", "blank line")
    if is_banner(line):
        raise Banner(line.decode("ascii"))
    star = line.rfind(b"*")
    if star >= 0 and len(line) - star == 3 and not line.startswith(b"from:"):
        try:
            want = int(line[star + 1 :], 16)
        except ValueError:
            raise BadLine("checksum", f"bad checksum field {line[star:]!r}") from None
        payload = line[:star]
        if checksum(payload) != want:
            raise BadLine("checksum", f"checksum {want:02X} != {checksum(payload):02X}")
        line = payload
    if line.startswith(b"from:"):
        m = _ARDUINO.match(line)
        if m is None:
            raise BadLine("format", "DW1000Ranging line not understood")
        fp = _num(m.group(4), "FP power") if m.group(4) is not None else math.nan
        rng, rss = _num(m.group(2), "range"), _num(m.group(3), "RX power")
        _check_values(rng, rss, fp)
        return Reading(math.nan, m.group(1).decode("ascii").upper(), rng, rss, fp, "arduino")
    fields = line.split(b",")
    kind = fields[0]
    if kind == b"R" and len(fields) == 6:
        t_ms, rng, rss, fppl = (_num(fields[i], n) for i, n in ((1, "t_ms"), (3, "range"), (4, "rss"), (5, "fppl")))
        anchor = _anchor(fields[2])
        _check_values(rng, rss, fppl)
        return Reading(t_ms, anchor, rng, rss, fppl, "R")
    if kind == b"T" and len(fields) == 7:
        t_ms, rng, rss, fppl = (_num(fields[i], n) for i, n in ((1, "t_ms"), (4, "range"), (5, "rss"), (6, "fppl")))
        tag = _id(fields[2], "tag")
        anchor = _anchor(fields[3])
        _check_values(rng, rss, fppl)
        return Reading(t_ms, anchor, rng, rss, fppl, "T", tag=tag)
    if kind == b"D" and len(fields) == 10:
        t_ms = _num(fields[1], "t_ms")
        rng = _num(fields[3], "range")
        regs = tuple(_num(fields[i], f"register {i - 3}") for i in range(4, 10))
        rss, fppl = _d_powers(regs)
        anchor = _anchor(fields[2])
        _check_values(rng, rss, fppl)
        return Reading(t_ms, anchor, rng, rss, fppl, "D", regs)  # type: ignore[arg-type]
    raise BadLine("format", f"unknown line {line[:40]!r}")


def _anchor(field: bytes) -> str:
    return _id(field, "anchor")


def _id(field: bytes, what: str) -> str:
    try:
        s = field.decode("ascii").strip()
    except UnicodeDecodeError:
        raise BadLine("format", f"{what} id is not ASCII") from None
    if not s:
        raise BadLine("format", f"empty {what} id")
    return s


def readings_to_columns(readings: list[Reading]) -> dict[str, np.ndarray]:
    """Column arrays (UwbTable names) of a list of readings, registers included where any line had them."""
    cols: dict[str, np.ndarray] = {
        "t_dev_ms": np.array([r.t_dev_ms for r in readings], dtype=np.float64),
        "anchor": np.array([r.anchor for r in readings], dtype=object),
        **{m: np.array([getattr(r, m) for r in readings], dtype=np.float64) for m in MEASURED},
    }
    if any(r.tag for r in readings):
        cols["tag"] = np.array([r.tag for r in readings], dtype=object)
    if any(r.registers is not None for r in readings):
        regs = np.array([r.registers if r.registers is not None else (np.nan,) * 6 for r in readings])
        for i, name in enumerate(("fp_ampl1", "fp_ampl2", "fp_ampl3", "cir_pwr", "rxpacc", "prf_mhz")):
            cols[name] = regs[:, i]
    return cols
