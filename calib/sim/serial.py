"""The simulated tag's (or gateway's) serial output, as a recording: ``R``/``D`` lines of one tag, ``T`` lines of a
gateway forwarding many (BRIEF sec. 2 and 6), each with its ``*HH`` checksum and CR LF, a rare line garbled on the
wire, stamped with the host's receive time."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from calib.atomic import output_errors
from calib.sim.radio import RadioOutput

GREETING = "OLUC DWM1000 tag fw 1.2 ready"


@dataclass(frozen=True, eq=False)
class SerialLines:
    """The serial output: ``entries`` the recording's bytes (empty where not asked for); per exchange whether its
    line was written intact, and the text of the range and powers of those lines in order (the labels carry exactly
    what a reader parses)."""

    entries: bytes
    written: NDArray[np.bool_]
    range_txt: list[str]
    rss_txt: list[str]
    fppl_txt: list[str]


@dataclass(frozen=True, eq=False)
class LineFields:
    """Who measured each exchange, (N,) each: indices into ``tag_ids`` and ``anchor_ids``; the host stamp (s) and
    the device's ``t_ms``. With more than one tag id the lines are T lines."""

    tag_ids: Sequence[str]
    anchor_ids: Sequence[str]
    tag_idx: NDArray[np.int64]
    anchor_idx: NDArray[np.int64]
    t_host_s: NDArray[np.float64]
    t_dev_ms: NDArray[np.float64]


def _texts(kind: str, radio: RadioOutput, rows: list[int]) -> tuple[list[str], list[str], list[str]]:
    """The range, RSS and FPPL as the lines print them (a D line prints registers, not powers)."""
    r_txt = [f"{radio.range_m[i]:.3f}" for i in rows]
    if kind == "D":
        return r_txt, [], []
    return r_txt, [f"{radio.rss_dbm[i]:.2f}" for i in rows], [f"{radio.fppl_dbm[i]:.2f}" for i in rows]


def _payloads(kind: str, f: LineFields, radio: RadioOutput, rows: list[int], texts: tuple[list[str], ...],
              prf_mhz: int) -> list[str]:
    """The payload of each received exchange ``rows``."""
    ti, ai = f.tag_idx.tolist(), f.anchor_idx.tolist()
    anchors, tags = f.anchor_ids, f.tag_ids
    r_txt, s_txt, f_txt = texts
    t_ms = [int(f.t_dev_ms[i]) for i in rows]
    if kind == "D":
        regs = np.column_stack([radio.fp_ampl1, radio.fp_ampl2, radio.fp_ampl3, radio.cir_pwr, radio.rxpacc])
        return [f"D,{t},{anchors[ai[i]]},{r}," + ",".join(str(int(v)) for v in regs[i]) + f",{prf_mhz}"
                for i, t, r in zip(rows, t_ms, r_txt)]
    if len(tags) > 1:
        return [f"T,{t},{tags[ti[i]]},{anchors[ai[i]]},{r},{s},{p}"
                for i, t, r, s, p in zip(rows, t_ms, r_txt, s_txt, f_txt)]
    return [f"R,{t},{anchors[ai[i]]},{r},{s},{p}" for i, t, r, s, p in zip(rows, t_ms, r_txt, s_txt, f_txt)]


def checksums(payloads: list[str]) -> list[str]:
    """``payload*HH`` of every payload (:func:`calib.protocol.with_checksum`), XORed column-wise."""
    if not payloads:
        return []
    buf = np.frombuffer("".join(payloads).encode("ascii"), dtype=np.uint8)
    starts = np.cumsum([0] + [len(p) for p in payloads[:-1]])
    xor = np.bitwise_xor.reduceat(buf, starts).tolist()
    return [f"{p}*{x:02X}" for p, x in zip(payloads, xor)]


def serial_lines(kind: str, fields: LineFields, radio: RadioOutput, *, corrupt_prob: float, prf_mhz: int,
                 rng: np.random.Generator, with_entries: bool = True) -> SerialLines:
    """The lines of every received exchange; without ``with_entries`` only the texts the labels need. ``kind``:
    "R" or "D" (the serial format of a tag; several tags always print T lines)."""
    n = len(fields.tag_idx)
    corrupt = rng.random(n) < corrupt_prob
    flip_at = rng.random(n)
    rec = radio.received
    rows = np.flatnonzero(rec).tolist()
    texts = _texts(kind, radio, rows)
    ok = [not corrupt[i] for i in rows]
    r_txt, s_txt, f_txt = ([s for s, g in zip(txt, ok) if g] for txt in texts)
    if not with_entries:
        return SerialLines(b"", rec & ~corrupt, r_txt, s_txt, f_txt)
    payloads = _payloads(kind, fields, radio, rows, texts, prf_mhz)
    lines = checksums(payloads)
    for k, i in enumerate(rows):
        if corrupt[i]:
            # One byte of the payload garbled on the wire; the checksum no longer matches.
            j = int(flip_at[i] * len(payloads[k]))
            lines[k] = lines[k][:j] + chr(ord(lines[k][j]) ^ 0x04) + lines[k][j + 1 :]
    # The firmware's greeting, as the port opens: not a reading, so every reader counts it as a bad line.
    t_boot = round(float(fields.t_host_s[0]) - 0.3, 6) if n else 0.0
    stamps = [f"{t_boot:.6f}"] + [f"{t:.6f}" for t in fields.t_host_s[rows].tolist()]
    # Serial.println ends the line in CR LF; the recorder keeps everything before the LF.
    entries = "".join(f"{t} {b}\r\n" for t, b in zip(stamps, [GREETING] + lines)).encode("ascii")
    return SerialLines(entries, rec & ~corrupt, r_txt, s_txt, f_txt)


def write_log(path: Path, entries: bytes) -> None:
    """The recording, what :class:`calib.recording.RecordingWriter` appends line by line, written at once."""
    with output_errors(path), open(path, "wb") as fh:
        fh.write(entries)
