"""Latency from a serial line to its position estimate, and CPU use, at 10 Hz x 8 anchors (issue 7).

A simulated tag writes ``R`` lines into a pty: each 100 ms it ranges the 8 anchors in turn, 12.5 ms apart, as a
DW1000 tag polling its anchors does. The path under test is ``oluc track``'s: the real serial reader (pyserial on the
pty's slave side) recording every line (its fsync on a thread of its own), the parser, the corrector (``--model``,
default ``raw``), the app's estimators (the RLS on corrected and on raw ranges, then the fixed-lag smoother unless
``--no-smoother``) and the trajectory file.

What is timed, per line, from the moment the tag was due to write it (its place in the tag's schedule: a real tag does
not wait for this process, so a writer thread held up by it must not shorten the figure). This counts the simulated
tag's own lateness too (its thread woken late on a loaded host), which a real tag does not have: it is reported
beside, and so is the estimate latency from the moment the line was actually written (the figure issue 7 quoted).
That one hides a stall that holds the GIL: the simulated tag cannot write during it either, so the lines it delays
are stamped late and look fast.

- **estimate** (the headline): the line's RLS estimate on corrected ranges, as the outputs receive it: the timing
  sink runs after the trajectory file (and the viewer, with ``--viewer``) got the update. Every line after the start
  has one; the lines of the start (the first round of anchors, until the RLS has a multilateration fix to start
  from) have none, and are counted as such, not timed.
- **smoothed**: for a line that closes a smoother epoch, the smoother's estimate of that epoch as the outputs receive
  it (the trajectory file holds these when the smoother runs). The pipeline hands out the line's RLS estimate first
  and runs the smoother after, so the smoother never delays an RLS estimate; a smoother update that outlasts the gap
  to the next line delays that line, and shows in the estimate figures.

Both are given over all lines (start-up included: the target applies to this one) and after ``--warmup-s`` seconds.

CPU (issue 16, the first line printed): the tracker's own threads (readers and their recording sync, pipeline,
secondary estimators), CPU seconds / wall seconds, the simulated tag's thread and the bench's main thread apart;
target ``--target-cpu-pct`` (3 % of a core at 80 lines/s, smoother on). One tag's ``R`` lines go through a pipeline
of their own; ``--gateway`` sends them as ``T`` lines through the routed session ``oluc track`` builds (its router
thread in place of the pipeline's).

Overload (issue 12): ``--lines-per-s 1000 --seconds 10`` runs 1,000 lines a second of one tag (``--rate-hz`` set to
lines / anchors), smoother on, the smoother on its own thread as ``oluc track`` runs it (shedding its work when
behind). Every run also checks what must never be lost: the recording holds every line written, byte for byte, and
every line is accounted for, with an RLS estimate at the outputs, in the RLS's start (before its first fix), dropped
by the reader or left unprocessed (the last two expected 0); ``unaccounted`` must be 0. The headline for it is the
estimate latency from the line's write (target ``--target-p99-ms``, 20 ms there).
Also reported: receipt -> RLS estimate, as the pipeline itself measures it. The host's load average is reported
beside: on a shared machine the p99 measures the neighbours as much as the code (a thread descheduled while it holds
the GIL stalls the others). CPU = CPU seconds / wall seconds, for the whole process (the simulated tag included) and
for the reader, recording-sync and pipeline threads alone. Each repeat is one run; the figures are medians over the
repeats.

    python bench/bench_live_latency.py [--seconds 15] [--repeats 3] [--anchors 8] [--rate-hz 10 | --lines-per-s N]
                                       [--no-smoother] [--viewer] [--warmup-s 2] [--target-p99-ms 10] [--json]
    python bench/bench_live_latency.py --lines-per-s 1000 --seconds 10 --repeats 3 --target-p99-ms 20
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import sys
import tempfile
import threading
import time
import tty
from collections import deque
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app.live.pipeline import TagUpdate
from app.live.secondary import SecondaryBudget
from app.live.serial_reader import ReceivedLine, SerialReader
from app.live.session import PortSpec, build_routed_session, build_session
from app.live.wiring import banked_estimator_factory, estimator_factory, load_corrector, smoother_factory
from calib.io.protocol import with_checksum
from calib.io.recording import RecordingWriter, iter_recording
from calib.io.site import Site, TagSpec

TAG = "T1"


def bench_site(n_anchors: int, n_tags: int = 1, *, multi: bool = False) -> Site:
    """Anchors on the walls of a 10 m x 8 m room, 2.0-2.6 m high; the tags at 1.1 m (T1, or P1..PN for many or
    ``multi``)."""
    phi = 2.0 * math.pi * np.arange(n_anchors) / n_anchors
    anchors = {f"A{i + 1}": np.array([5.0 + 5.0 * math.cos(p), 4.0 + 4.0 * math.sin(p), 2.0 + 0.2 * (i % 4)])
               for i, p in enumerate(phi)}
    tags = [TAG] if n_tags == 1 and not multi else multi_tag_ids(n_tags)
    return Site(anchors, tags={t: TagSpec(1.1) for t in tags})


def multi_tag_ids(n_tags: int) -> list[str]:
    """B000, B001, ...: hex short addresses, as arduino-dw1000 prints a peer's, apart from the anchors' ids."""
    return [f"{0xB000 + i:X}" for i in range(n_tags)]


def gateway_lines(site: Site, seconds: float, rate_hz: float, seed: int, n_tags: int, *,
                  arduino: bool = False) -> list[tuple[float, int, str, bytes]]:
    """(due time s, sequence number, tag, line with CRLF) of ``n_tags`` tags walking ellipses (each its own phase),
    every tag ranging every anchor once per epoch, the tags' slots interleaved. Gateway ``T`` lines (t_ms carries
    the sequence number), or with ``arduino`` the anchor device's ``from: <tag>`` lines (the sequence number in no
    field: a line is matched to its estimate by its bytes, in order)."""
    rng = np.random.default_rng(seed)
    ids = site.anchor_ids()
    pa = site.p_anchors_site(ids)
    tags = multi_tag_ids(n_tags)
    slot_s = 1.0 / (rate_hz * len(ids))
    out = []
    seq = 0
    for k in range(int(seconds * rate_hz)):
        for j, a in enumerate(ids):
            for i, tag in enumerate(tags):
                t = k / rate_hz + j * slot_s + i * slot_s / n_tags
                ph = 2.0 * math.pi * (t / 30.0 + i / n_tags)
                p = np.array([5.0 + 3.0 * math.cos(ph), 4.0 + 2.5 * math.sin(ph), 1.1])
                d = float(np.linalg.norm(pa[j] - p)) + rng.normal(0.0, 0.05)
                rss = -78.0 - 0.8 * d
                if arduino:
                    line = (f"from: {tag}\t Range: {d:.2f} m\t RX power: {rss:.2f} dBm\t FP power: {rss - 2.5:.2f} "
                            f"dBm").encode() + b"\r\n"
                else:
                    line = with_checksum(f"T,{seq},{tag},{a},{d:.2f},{rss:.2f},{rss - 2.5:.2f}").encode() + b"\r\n"
                out.append((t, seq, tag, line))
                seq += 1
    return out


def tag_lines(site: Site, seconds: float, rate_hz: float, seed: int) -> list[tuple[float, int, bytes]]:
    """(due time s, sequence number, line with CRLF): a walk on an ellipse, every anchor once per epoch."""
    rng = np.random.default_rng(seed)
    ids = site.anchor_ids()
    pa = site.p_anchors_site(ids)
    slot_s = 1.0 / (rate_hz * len(ids))
    out = []
    seq = 0
    for k in range(int(seconds * rate_hz)):
        for j, a in enumerate(ids):
            t = k / rate_hz + j * slot_s
            ph = 2.0 * math.pi * t / 30.0
            p = np.array([5.0 + 3.0 * math.cos(ph), 4.0 + 2.5 * math.sin(ph), 1.1])
            d = float(np.linalg.norm(pa[j] - p)) + rng.normal(0.0, 0.05)
            rss = -78.0 - 0.8 * d
            # t_ms carries the sequence number: it is how an estimate is matched to the line it came from.
            line = with_checksum(f"R,{seq},{a},{d:.2f},{rss:.2f},{rss - 2.5:.2f}").encode() + b"\r\n"
            out.append((t, seq, line))
            seq += 1
    return out


def _thread_cpu_s(names: set[str]) -> float:
    total = 0.0
    for th in threading.enumerate():
        if th.name in names and th.ident is not None:
            try:
                total += time.clock_gettime(time.pthread_getcpuclockid(th.ident))
            except OSError:
                pass  # the thread ended between enumerate and the query
    return total


def _pct(ms: NDArray[np.float64], q: float) -> float:
    return float(np.percentile(ms, q)) if len(ms) else math.nan


def _figures(prefix: str, ms: NDArray[np.float64]) -> dict[str, float]:
    return {f"{prefix}_p50_ms": _pct(ms, 50), f"{prefix}_p99_ms": _pct(ms, 99),
            f"{prefix}_max_ms": float(ms.max()) if len(ms) else math.nan}


def run_once(*, seconds: float, n_anchors: int, rate_hz: float, model: str, smoother: bool, viewer: bool,
             seed: int, warmup_s: float = 2.0) -> dict:
    site = bench_site(n_anchors)
    lines = tag_lines(site, seconds, rate_hz, seed)
    due_of = {seq: due_s for due_s, seq, _ in lines}
    corrector = load_corrector(model)
    factory = estimator_factory(site)
    master, slave = os.openpty()
    tty.setraw(slave)
    port = os.ttyname(slave)
    t_write: dict[int, float] = {}
    t_due: dict[int, float] = {}
    # (seq, due -> estimate at the outputs, written -> estimate at the outputs, receipt -> estimate made)
    est_s: list[tuple[int, float, float, float]] = []
    smooth_s: list[tuple[int, float]] = []  # (seq, due -> smoothed estimate at the outputs)

    def measure(u: TagUpdate) -> None:
        now = time.perf_counter()
        seq = int(u.reading.t_dev_ms)
        if u.estimate is not None:
            est_s.append((seq, now - t_due[seq], now - t_write[seq], u.latency_s))
        if u.smoothed is not None:
            smooth_s.append((seq, now - t_due[seq]))

    with tempfile.TemporaryDirectory() as tmp:
        rec = RecordingWriter(Path(tmp) / "bench.uwb.log")
        readers: list[SerialReader] = []

        def make_source(tag: str, q: queue.Queue) -> SerialReader:
            r = SerialReader(port, q, tag=tag, recorder=rec)
            readers.append(r)
            return r

        live_viewer = None
        if viewer:
            from app.live.viewer import LiveViewer

            live_viewer = LiveViewer(site, [TAG], port=0)
        session = build_session([TAG], site=site, corrector=corrector, estimator_factory=factory,
                                smoother_factory=smoother_factory(site) if smoother else None,
                                secondary_budget=SecondaryBudget(),
                                make_source=make_source, out=Path(tmp) / "bench.csv", viewer=live_viewer,
                                sinks=[measure], closers=[rec.close])
        session.start()
        (reader,) = readers
        if not reader.wait_connected(timeout_s=10.0):
            raise RuntimeError(f"reader did not open {port}")
        names = {f"serial-{TAG}", f"record-sync-{TAG}", f"pipeline-{TAG}"}
        parts_of = {"readers": {f"serial-{TAG}", f"record-sync-{TAG}"}, "pipeline": {f"pipeline-{TAG}"},
                    "secondary": {f"smoother-{TAG}"}}
        stop = threading.Event()

        def tag_writer() -> None:
            t0 = time.perf_counter()
            for due_s, seq, line in lines:
                t_due[seq] = t0 + due_s
                delay = t_due[seq] - time.perf_counter()
                if delay > 0:
                    stop.wait(delay)
                t_write[seq] = time.perf_counter()
                os.write(master, line)

        writer = threading.Thread(target=tag_writer, name="bench-tag")
        cpu0, th0, wall0 = time.process_time(), _thread_cpu_s(names), time.perf_counter()
        parts0 = {k: _thread_cpu_s(v) for k, v in parts_of.items()}
        writer.start()
        next_render = wall0
        while writer.is_alive():
            if live_viewer is not None and time.perf_counter() >= next_render:
                session.render()
                next_render += 0.1
            writer.join(0.02)
        deadline = time.monotonic() + 10.0
        while (reader.counters().lines < len(lines) or not session.idle()) and time.monotonic() < deadline:
            time.sleep(0.005)
        cpu1, th1, wall1 = time.process_time(), _thread_cpu_s(names), time.perf_counter()
        parts = {k: _thread_cpu_s(v) - parts0[k] for k, v in parts_of.items()}
        stats = session.close()[0]
        recorded = [e.raw for e in iter_recording(rec.path)]
    os.close(master)
    os.close(slave)
    seqs = np.array([e[0] for e in est_s], dtype=np.int64)
    steady = np.array([due_of[q] >= warmup_s for q in seqs], dtype=bool)
    lat_ms = np.array([e[1] for e in est_s]) * 1e3
    written_ms = np.array([e[2] for e in est_s]) * 1e3
    pipe_ms = np.array([e[3] for e in est_s]) * 1e3
    sm_seqs = np.array([e[0] for e in smooth_s], dtype=np.int64)
    sm_ms = np.array([e[1] for e in smooth_s]) * 1e3
    sm_steady = np.array([due_of[q] >= warmup_s for q in sm_seqs], dtype=bool)
    late_ms = np.array([t_write[q] - t_due[q] for q in t_write]) * 1e3
    first = int(seqs.min()) if len(seqs) else -1
    wall = wall1 - wall0
    # The RLS's start: the lines before its first estimate. Every line after it has one at the outputs, or was
    # dropped (reader) or left unprocessed (shutdown): anything else is a line lost without a count.
    n_start = first if first >= 0 else len(lines)
    unaccounted = len(lines) - len(lat_ms) - n_start - stats.drops - stats.unprocessed - stats.n_bad
    return {
        "lines": len(lines), "recorded_exact": recorded == [ln[:-1] for _, _, ln in lines],
        "unaccounted": unaccounted, "rls_start_lines": n_start, "unprocessed": stats.unprocessed,
        "shed": stats.shed,
        "estimates": stats.estimates, "timed": len(lat_ms), "timed_after_warmup": int(steady.sum()),
        "lines_without_estimate": len(lines) - len(lat_ms),
        "first_estimate_line": first, "first_estimate_due_s": due_of[first] if first >= 0 else math.nan,
        "smoothed": stats.smoothed, "drops": stats.drops, "bad": stats.n_bad, "errors": stats.errors,
        **_figures("all", lat_ms), **_figures("warm", lat_ms[steady]),
        **_figures("written_all", written_ms), **_figures("written_warm", written_ms[steady]),
        **_figures("smoothed_all", sm_ms), **_figures("smoothed_warm", sm_ms[sm_steady]),
        "pipeline_p50_ms": _pct(pipe_ms, 50), "pipeline_p99_ms": _pct(pipe_ms, 99),
        "writer_late_p99_ms": _pct(late_ms, 99), "writer_late_max_ms": float(late_ms.max()),
        "cpu_process_pct": 100.0 * (cpu1 - cpu0) / wall, "cpu_live_threads_pct": 100.0 * (th1 - th0) / wall,
        "cpu_process_per_line_ms": 1e3 * (cpu1 - cpu0) / len(lines),
        # the tracker's own threads (the simulated tag's apart): readers, pipeline, secondary estimators
        "cpu_tracker_pct": 100.0 * sum(parts.values()) / wall,
        **{f"cpu_{k}_pct": 100.0 * v / wall for k, v in parts.items()},
    }


def _open_pty() -> tuple[int, int, str]:
    master, slave = os.openpty()
    tty.setraw(slave)
    return master, slave, os.ttyname(slave)


def run_multi_once(*, seconds: float, n_tags: int, n_anchors: int, rate_hz: float, model: str, smoother: bool,
                   seed: int, anchor_ports: int = 0, warmup_s: float = 2.0) -> dict:
    """``n_tags`` tags through one gateway pty (T lines), or with ``anchor_ports`` through that many anchor-side
    ptys (arduino-dw1000 lines of anchors A1..An; the other anchors' lines are not sent), as ``oluc track`` runs
    them: the routed session, one shared secondary worker."""
    site = bench_site(n_anchors, n_tags, multi=True)
    lines = gateway_lines(site, seconds, rate_hz, seed, n_tags, arduino=anchor_ports > 0)
    ids = site.anchor_ids()
    per_line_anchor = [ids[(seq // n_tags) % len(ids)] for _, seq, _, _ in lines]
    if anchor_ports:
        keep = [k for k, a in enumerate(per_line_anchor) if a in ids[:anchor_ports]]
        lines = [lines[k] for k in keep]
        per_line_anchor = [per_line_anchor[k] for k in keep]
    labels = [f"anchor-{a}" for a in ids[:anchor_ports]] if anchor_ports else ["G"]
    ptys = {lab: _open_pty() for lab in labels}
    port_of_line = [f"anchor-{a}" if anchor_ports else "G" for a in per_line_anchor]
    # Each line is matched to its estimate by its port and bytes, in order (an arduino line carries no number).
    pending: dict[tuple[str, bytes], deque] = {}
    for k, (_, _, _, raw) in enumerate(lines):
        pending.setdefault((port_of_line[k], raw[:-2]), deque()).append(k)
    t_due = [0.0] * len(lines)
    est: list[tuple[int, float, float]] = []  # (line, due -> estimate at the outputs, receipt -> estimate)
    smooth: list[tuple[int, float]] = []
    processed: list[tuple[str, bool]] = []  # (tag, with an RLS estimate) of each line's own update, in order
    lock = threading.Lock()
    # id of a ReceivedLine -> (line number, the line): the line is kept, so that its id is not reused
    matched: dict[int, tuple[int, ReceivedLine]] = {}

    def measure(u: TagUpdate) -> None:
        now = time.perf_counter()
        with lock:
            hit = matched.get(id(u.line))
            if hit is not None and hit[1] is u.line:
                k = hit[0]
            else:
                k = pending[(u.line.tag, u.line.raw.rstrip(b"\r"))].popleft()
                matched[id(u.line)] = (k, u.line)
            if not u.follow_up:
                processed.append((u.tag, u.estimate is not None))
            if u.estimate is not None:
                est.append((k, now - t_due[k], u.latency_s))
            if u.smoothed is not None:
                smooth.append((k, now - t_due[k]))

    with tempfile.TemporaryDirectory() as tmp:
        recs = {lab: RecordingWriter(Path(tmp) / f"bench.{lab}.uwb.log") for lab in labels}
        readers: list[SerialReader] = []

        def make_source(spec: PortSpec, q: queue.Queue) -> SerialReader:
            r = SerialReader(ptys[spec.label][2], q, tag=spec.label, anchor=spec.anchor, recorder=recs[spec.label])
            readers.append(r)
            return r

        specs = [PortSpec(lab, lab.removeprefix("anchor-") if anchor_ports else "") for lab in labels]
        session = build_routed_session(specs, site=site, corrector=load_corrector(model),
                                       estimator_factory=banked_estimator_factory(site),
                                       smoother_factory=smoother_factory(site) if smoother else None,
                                       secondary_budget=SecondaryBudget(), make_source=make_source,
                                       out=Path(tmp) / "bench.csv", sinks=[measure],
                                       closers=[r.close for r in recs.values()])
        session.start()
        for r in readers:
            if not r.wait_connected(timeout_s=10.0):
                raise RuntimeError(f"reader did not open {r.port}")
        stop = threading.Event()

        def writer(lab: str) -> None:
            mine = [k for k in range(len(lines)) if port_of_line[k] == lab]
            t0 = time_zero[0]
            i = 0
            while i < len(mine):
                now = time.perf_counter() - t0
                j = i
                while j < len(mine) and lines[mine[j]][0] <= now:
                    j += 1
                if j == i:
                    stop.wait(min(0.001, lines[mine[i]][0] - now))
                    continue
                for k in mine[i:j]:
                    t_due[k] = t0 + lines[k][0]
                os.write(ptys[lab][0], b"".join(lines[k][3] for k in mine[i:j]))
                i = j

        time_zero = [time.perf_counter() + 0.05]
        threads = [threading.Thread(target=writer, args=(lab,), name=f"bench-{lab}") for lab in labels]
        names = {th for lab in labels for th in (f"serial-{lab}", f"record-sync-{lab}")} | {"tag-router",
                                                                                          "smoother-tags"}
        cpu0, th0, wall0 = time.process_time(), _thread_cpu_s(names), time.perf_counter()
        parts0 = {k: _thread_cpu_s(v) for k, v in _parts(labels).items()}
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        deadline = time.monotonic() + 20.0
        while (sum(r.counters().lines for r in readers) < len(lines) or not session.idle()) and \
                time.monotonic() < deadline:
            time.sleep(0.005)
        cpu1, th1, wall1 = time.process_time(), _thread_cpu_s(names), time.perf_counter()
        parts = {k: _thread_cpu_s(v) - parts0[k] for k, v in _parts(labels).items()}
        final = session.close()
        totals = session.totals()
        recorded = {lab: [e.raw for e in iter_recording(rec.path)] for lab, rec in recs.items()}
    for master, slave, _ in ptys.values():
        os.close(master)
        os.close(slave)
    exact = all(recorded[lab] == [lines[k][3][:-1] for k in range(len(lines)) if port_of_line[k] == lab]
                for lab in labels)
    with lock:  # a worker stuck past its stop timeout may still be emitting: take one consistent copy
        est, smooth, processed = list(est), list(smooth), list(processed)
    ks = np.array([e[0] for e in est], dtype=np.int64)
    lat_ms = np.array([e[1] for e in est]) * 1e3
    pipe_ms = np.array([e[2] for e in est]) * 1e3
    sm_ms = np.array([e[1] for e in smooth]) * 1e3
    steady = np.array([lines[k][0] >= warmup_s for k in ks], dtype=bool)
    acc = account_lines(processed)
    n_start = acc["rls_start_lines"]
    # every line was processed (with an estimate, or in its tag's RLS start), dropped, left unprocessed, or bad
    unaccounted = (len(lines) - acc["estimated"] - n_start - acc["late_without_estimate"] - totals["dropped_lines"]
                   - totals["bad_lines"])
    wall = wall1 - wall0
    return {
        "lines": len(lines), "tags": n_tags, "tags_tracked": sum(1 for s in final if s.estimates > 0),
        "recorded_exact": exact, "unaccounted": unaccounted, "rls_start_lines": n_start,
        "without_estimate_after_start": acc["late_without_estimate"],
        "drops": totals["dropped_lines"], "bad": totals["bad_lines"], "estimates": sum(s.estimates for s in final),
        "smoothed": sum(s.smoothed for s in final), "shed": session.secondary_shed(),
        "errors": sum(s.errors for s in final),
        **_figures("all", lat_ms), **_figures("warm", lat_ms[steady]), **_figures("smoothed_all", sm_ms),
        "pipeline_p50_ms": _pct(pipe_ms, 50), "pipeline_p99_ms": _pct(pipe_ms, 99),
        "cpu_process_pct": 100.0 * (cpu1 - cpu0) / wall, "cpu_live_threads_pct": 100.0 * (th1 - th0) / wall,
        # CPU per line: what the host's load inflates least (the wall-clock figures count the waits for a core)
        "cpu_process_per_line_ms": 1e3 * (cpu1 - cpu0) / len(lines),
        **{f"cpu_{k}_per_line_ms": 1e3 * v / len(lines) for k, v in parts.items()},
        "cpu_tracker_pct": 100.0 * sum(parts.values()) / wall,  # the tracker's threads, the simulated ports' apart
    }


def account_lines(processed: list[tuple[str, bool]]) -> dict[str, int]:
    """Where the processed lines went, from each line's own update in the order the tracker made them: (tag, with
    an RLS estimate). A tag's lines before its first estimate are its RLS start; a line without one after it is
    counted apart (expected 0). In processing order, not the lines' order: lines of one tag from several anchor
    ports reach the tracker in the order their ports deliver them, and counting the start as the lines written
    before the first estimated one counted a line written earlier but processed later twice (estimated, and in the
    start), and missed one written later but processed earlier: ``unaccounted`` came out -2 in a run."""
    started: set[str] = set()
    out = {"estimated": 0, "rls_start_lines": 0, "late_without_estimate": 0}
    for tag, estimated in processed:
        if estimated:
            started.add(tag)
            out["estimated"] += 1
        elif tag in started:
            out["late_without_estimate"] += 1
        else:
            out["rls_start_lines"] += 1
    return out


def _parts(labels: list[str]) -> dict[str, set[str]]:
    """The live threads by their part of the work: the readers (recording included), the router, the smoother."""
    return {"readers": {th for lab in labels for th in (f"serial-{lab}", f"record-sync-{lab}")},
            "router": {"tag-router"}, "secondary": {"smoother-tags"}}


def _nan_to_null(v: object) -> object:
    """A figure that cannot be computed (no smoother, no line after the warm-up) is null in JSON, not NaN."""
    if isinstance(v, dict):
        return {k: _nan_to_null(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_nan_to_null(x) for x in v]
    return None if isinstance(v, float) and math.isnan(v) else v


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=15.0, help="length of each run (default 15)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--anchors", type=int, default=8)
    rate = ap.add_mutually_exclusive_group()
    rate.add_argument("--rate-hz", type=float, default=10.0, help="epochs per second (each ranges every anchor)")
    rate.add_argument("--lines-per-s", type=float, metavar="N",
                      help="lines per second of the tag (sets --rate-hz to N / anchors), e.g. 1000 for overload")
    ap.add_argument("--model", default="raw", help="model file, or 'raw' (default)")
    ap.add_argument("--no-smoother", action="store_true", help="RLS only, as oluc track --no-smoother")
    ap.add_argument("--viewer", action="store_true", help="also run the viewer (redrawn at 10 Hz)")
    ap.add_argument("--warmup-s", type=float, default=2.0,
                    help="the 'after warm-up' figures leave out the lines of the first S seconds (default 2); the "
                         "headline figures count every line")
    ap.add_argument("--target-p99-ms", type=float, default=10.0)
    ap.add_argument("--target-cpu-pct", type=float, default=3.0,
                    help="the tracker's own CPU (its threads: readers, pipeline, secondary; the simulated tag's "
                         "apart), %% of a core (default 3, issue 16's one-tag target)")
    ap.add_argument("--tags", type=int, default=1,
                    help="tags at once through one gateway pty (T lines), e.g. 50 for 4,000 lines/s (default 1)")
    ap.add_argument("--gateway", action="store_true",
                    help="even for one tag, T lines through the routed session (oluc track's path) rather than one "
                         "tag's R lines through a pipeline of its own")
    ap.add_argument("--anchor-ports", type=int, default=0, metavar="K",
                    help="with --tags: K anchor-side ptys (arduino-dw1000 lines of anchors A1..AK) instead")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.lines_per_s is not None:
        args.rate_hz = args.lines_per_s / args.anchors
    if args.tags > 1 or args.anchor_ports or args.gateway:
        return _main_multi(args)
    runs = []
    load_before = os.getloadavg()[0]
    for i in range(args.repeats):
        r = run_once(seconds=args.seconds, n_anchors=args.anchors, rate_hz=args.rate_hz, model=args.model,
                     smoother=not args.no_smoother, viewer=args.viewer, seed=i, warmup_s=args.warmup_s)
        runs.append(r)
        if not args.json:
            print(f"run {i + 1}: {r['estimates']}/{r['lines']} lines gave an estimate (the first at line "
                  f"{r['first_estimate_line'] + 1}, due at {1e3 * r['first_estimate_due_s']:.1f} ms), "
                  f"{r['smoothed']} smoothed; estimate p50 {r['all_p50_ms']:.3f} p99 {r['all_p99_ms']:.3f} max "
                  f"{r['all_max_ms']:.2f} ms (after {args.warmup_s:g} s: p99 {r['warm_p99_ms']:.3f} max "
                  f"{r['warm_max_ms']:.2f} ms; from the write: p99 {r['written_all_p99_ms']:.3f} ms); smoothed p50 "
                  f"{r['smoothed_all_p50_ms']:.3f} p99 "
                  f"{r['smoothed_all_p99_ms']:.3f} max {r['smoothed_all_max_ms']:.2f} ms; writer late p99 "
                  f"{r['writer_late_p99_ms']:.3f} ms; CPU process {r['cpu_process_pct']:.1f} %, live threads "
                  f"{r['cpu_live_threads_pct']:.1f} %; drops {r['drops']}", file=sys.stderr)
            print(f"run {i + 1} accounting: {r['lines']} lines written, recording byte for byte: "
                  f"{'yes' if r['recorded_exact'] else 'NO'}; {r['timed']} with an RLS estimate at the outputs, "
                  f"{r['rls_start_lines']} in the RLS start, {r['drops']} dropped, {r['unprocessed']} unprocessed, "
                  f"{r['bad']} bad: {r['unaccounted']} unaccounted; secondary estimators shed {r['shed']} ranges",
                  file=sys.stderr)
    keys = [k for k, v in runs[0].items() if k.endswith(("_ms", "_pct"))]
    med = {k: float(np.median([r[k] for r in runs])) for k in keys}
    load_after = os.getloadavg()[0]
    result = {
        "rate_hz": args.rate_hz, "anchors": args.anchors, "lines_per_s": args.rate_hz * args.anchors,
        "model": args.model, "smoother": not args.no_smoother, "viewer": args.viewer, "repeats": args.repeats,
        "seconds": args.seconds, "warmup_s": args.warmup_s,
        "median": med, "runs": runs, "target_p99_ms": args.target_p99_ms,
        "load_avg_1min": [load_before, load_after], "cpu_count": os.cpu_count(),
        "meets_target": med["all_p99_ms"] <= args.target_p99_ms,
        "meets_target_from_write": med["written_all_p99_ms"] <= args.target_p99_ms,
        "target_cpu_pct": args.target_cpu_pct, "meets_cpu_target": med["cpu_tracker_pct"] <= args.target_cpu_pct,
        "all_recorded_exact": all(r["recorded_exact"] for r in runs),
        "unaccounted": sum(r["unaccounted"] for r in runs), "drops": sum(r["drops"] for r in runs),
    }
    if args.json:
        print(json.dumps(_nan_to_null(result)))
    else:
        print(f"tracker CPU at {args.rate_hz * args.anchors:g} lines/s (smoother {'off' if args.no_smoother else 'on'}"
              f", model {args.model}), median of {args.repeats} x {args.seconds:g} s: {med['cpu_tracker_pct']:.2f} % "
              f"of a core (target <= {args.target_cpu_pct:g} %: {'met' if result['meets_cpu_target'] else 'NOT met'})"
              f"; its threads: readers {med['cpu_readers_pct']:.2f}, pipeline {med['cpu_pipeline_pct']:.2f}, "
              f"secondary (raw-range RLS, smoother) {med['cpu_secondary_pct']:.2f}; the whole process "
              f"{med['cpu_process_pct']:.2f} % (the simulated tag and the bench's own thread included); host load "
              f"{load_before:.1f} -> {load_after:.1f} on {os.cpu_count()} CPUs")
        sm = "" if args.no_smoother else (
            f"; smoothed estimate p50 {med['smoothed_all_p50_ms']:.3f} ms, p99 {med['smoothed_all_p99_ms']:.3f} ms "
            f"(after warm-up p99 {med['smoothed_warm_p99_ms']:.3f} ms)")
        print(f"serial line -> estimate at {args.rate_hz:g} Hz x {args.anchors} anchors (model {args.model}, "
              f"smoother {'off' if args.no_smoother else 'on'}, viewer {'on' if args.viewer else 'off'}), median of "
              f"{args.repeats} x {args.seconds:g} s: all lines p50 {med['all_p50_ms']:.3f} ms, p99 "
              f"{med['all_p99_ms']:.3f} ms, max {med['all_max_ms']:.2f} ms (target p99 <= {args.target_p99_ms:g} "
              f"ms: {'met' if result['meets_target'] else 'NOT met'}); after {args.warmup_s:g} s warm-up p50 "
              f"{med['warm_p50_ms']:.3f} ms, p99 {med['warm_p99_ms']:.3f} ms; timed from the write instead of the "
              f"tag's schedule: all lines p50 {med['written_all_p50_ms']:.3f} ms, p99 {med['written_all_p99_ms']:.3f} "
              f"ms, after warm-up p99 {med['written_warm_p99_ms']:.3f} ms (writer late p99 "
              f"{med['writer_late_p99_ms']:.3f} ms){sm}; receipt -> RLS estimate p50 "
              f"{med['pipeline_p50_ms']:.3f} ms, p99 {med['pipeline_p99_ms']:.3f} ms; CPU "
              f"{med['cpu_process_pct']:.1f} % of a core (reader + sync + pipeline threads "
              f"{med['cpu_live_threads_pct']:.1f} %), {1e3 * med['cpu_process_per_line_ms']:.0f} us CPU a line; the "
              f"tracker's threads {med['cpu_tracker_pct']:.1f} % (readers {med['cpu_readers_pct']:.1f}, pipeline "
              f"{med['cpu_pipeline_pct']:.1f}, secondary {med['cpu_secondary_pct']:.1f}); host load {load_before:.1f} -> {load_after:.1f} on "
              f"{os.cpu_count()} CPUs")
        print(f"{args.rate_hz * args.anchors:g} lines/s: estimate latency from the write p50 "
              f"{med['written_all_p50_ms']:.3f} ms, p99 {med['written_all_p99_ms']:.3f} ms (target <= "
              f"{args.target_p99_ms:g} ms: {'met' if result['meets_target_from_write'] else 'NOT met'}); every "
              f"recording byte for byte: {'yes' if result['all_recorded_exact'] else 'NO'}; lines dropped "
              f"{result['drops']}, unaccounted {result['unaccounted']} over {args.repeats} runs")
    return 0


def _main_multi(args: argparse.Namespace) -> int:
    load_before = os.getloadavg()[0]
    runs = [run_multi_once(seconds=args.seconds, n_tags=args.tags, n_anchors=args.anchors, rate_hz=args.rate_hz,
                           model=args.model, smoother=not args.no_smoother, seed=i, anchor_ports=args.anchor_ports,
                           warmup_s=args.warmup_s) for i in range(args.repeats)]
    keys = [k for k, v in runs[0].items() if k.endswith(("_ms", "_pct"))]
    med = {k: float(np.median([r[k] for r in runs])) for k in keys}
    load_after = os.getloadavg()[0]
    result = {"tags": args.tags, "anchor_ports": args.anchor_ports, "anchors": args.anchors, "rate_hz": args.rate_hz,
              "lines_per_s": runs[0]["lines"] / args.seconds, "smoother": not args.no_smoother,
              "repeats": args.repeats, "seconds": args.seconds, "median": med, "runs": runs,
              "load_avg_1min": [load_before, load_after], "cpu_count": os.cpu_count(),
              "all_recorded_exact": all(r["recorded_exact"] for r in runs),
              "every_tag_tracked": all(r["tags_tracked"] == args.tags for r in runs),
              "unaccounted": sum(r["unaccounted"] for r in runs), "drops": sum(r["drops"] for r in runs)}
    if args.json:
        print(json.dumps(_nan_to_null(result)))
        return 0
    how = f"{args.anchor_ports} anchor ports (arduino lines)" if args.anchor_ports else "one gateway pty (T lines)"
    print(f"{args.tags} tags x {args.anchors} anchors x {args.rate_hz:g} Hz through {how}, "
          f"{result['lines_per_s']:.0f} lines/s, smoother {'off' if args.no_smoother else 'on'}, median of "
          f"{args.repeats} x {args.seconds:g} s: due -> RLS estimate p50 {med['all_p50_ms']:.2f} p99 "
          f"{med['all_p99_ms']:.2f} ms (after warm-up p99 {med['warm_p99_ms']:.2f}); receipt -> estimate p99 "
          f"{med['pipeline_p99_ms']:.2f} ms; smoothed p50 {med['smoothed_all_p50_ms']:.2f} p99 "
          f"{med['smoothed_all_p99_ms']:.2f} ms; tracker CPU {med['cpu_tracker_pct']:.1f} % of a core (its threads; "
          f"the process {med['cpu_process_pct']:.0f} %, live threads "
          f"{med['cpu_live_threads_pct']:.0f} %); CPU a line {1e3 * med['cpu_process_per_line_ms']:.0f} us (readers "
          f"{1e3 * med['cpu_readers_per_line_ms']:.0f}, router {1e3 * med['cpu_router_per_line_ms']:.0f}, secondary "
          f"{1e3 * med['cpu_secondary_per_line_ms']:.0f}); tags tracked {[r['tags_tracked'] for r in runs]}; smoothed "
          f"{[r['smoothed'] for r in runs]}, shed {[r['shed'] for r in runs]}; recording byte for byte: "
          f"{'yes' if result['all_recorded_exact'] else 'NO'}; dropped {result['drops']}, unaccounted "
          f"{result['unaccounted']}; host load {load_before:.1f} -> {load_after:.1f} on {os.cpu_count()} CPUs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
