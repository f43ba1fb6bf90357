"""Many tags on few ports: the router (gateway T lines, anchor-side ports), a pipeline per tag made on its first
line, stale tags, the site's range offsets, the shared secondary worker, and `oluc track --anchor-port` through
ptys with its recordings replayed."""

from __future__ import annotations

import dataclasses
import json
import os
import queue
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from live_support import ANCHORS_3, make_site, open_raw_pty, synthetic_walk, write_all

from app.cli import main
from app.live.pipeline import PassThroughCorrector, TagUpdate
from app.live.replay import recording_anchor
from app.live.router import RoutedSecondary, route
from app.live.secondary import SecondaryBudget
from app.live.serial_reader import ReceivedLine
from app.live.session import PortSpec, build_routed_session
from app.live.wiring import banked_estimator_factory, estimator_factory, smoother_factory
from calib.io.protocol import parse_line, with_checksum
from calib.io.recording import iter_recording
from calib.io.site import Site, TagSpec
from calib.io.trajectory import read_trajectory
from fusion.streaming import StartFixes


class _NoSource:
    def __init__(self) -> None:
        from app.live.serial_reader import SourceCounters

        self._c = SourceCounters(lines=0, connects=1, connected=True)

    def start(self) -> None: ...

    def stop(self, *, timeout_s: float = 5.0) -> None: ...

    def counters(self):  # type: ignore[no-untyped-def]
        return self._c


def _site(offsets: dict[str, float] | None = None) -> Site:
    return Site({a: np.array(p) for a, p in ANCHORS_3.items()}, range_offsets_m=offsets or {})


def _session(site: Site, ports: list[PortSpec], sink, factory=estimator_factory, **kw):  # type: ignore[no-untyped-def]
    queues: list[queue.Queue] = []

    def make_source(spec: PortSpec, q: queue.Queue) -> _NoSource:
        queues.append(q)
        return _NoSource()

    s = build_routed_session(ports, site=site, corrector=PassThroughCorrector(), estimator_factory=factory(site),
                             make_source=make_source, sinks=[sink], **kw)
    return s, queues[0]


def _line(raw: bytes, t: float, port: str = "G", anchor: str = "") -> ReceivedLine:
    return ReceivedLine(port, t, time.perf_counter(), raw, anchor)


def test_route_names_the_tag_of_each_kind_of_line():
    t_line = parse_line(with_checksum("T,5,P7,A2,3.10,-80.00,-82.00").encode())
    assert route(_line(b"", 0.0), t_line)[0] == "P7"
    r_line = parse_line(b"R,5,A2,3.10,-80.00,-82.00")
    assert route(_line(b"", 0.0, port="T1"), r_line)[0] == "T1"  # a tag's own port
    # An anchor's port: the peer is the tag, the port's anchor the anchor.
    tag, reading = route(_line(b"", 0.0, anchor="A3"), parse_line(b"from: 1a2b\t Range: 3.45 m\t RX power: -80.10 dBm"))
    assert (tag, reading.anchor, reading.tag, reading.range_m) == ("1A2B", "A3", "1A2B", 3.45)
    tag, reading = route(_line(b"", 0.0, anchor="A3"), r_line)
    assert (tag, reading.anchor) == ("A2", "A3")


def test_gateway_lines_make_a_pipeline_per_tag_on_its_first_line_with_its_own_estimates():
    updates: list[TagUpdate] = []
    session, q = _session(_site(), [PortSpec("G")], updates.append)
    walks = {"P1": synthetic_walk(minutes=0.1, seed=1), "P2": synthetic_walk(minutes=0.1, seed=2)}
    lines = []
    for tag, w in walks.items():
        for raw, t in zip(w.lines, w.line_t_s):
            fields = raw.split(b"*")[0].decode().split(",")
            lines.append((t + (0.001 if tag == "P2" else 0.0), with_checksum(
                ",".join(["T", fields[1], tag] + fields[2:])).encode() + b"\r"))
    lines.sort()
    batch = [_line(raw, 100.0 + t) for t, raw in lines]
    batch.insert(7, _line(b"T,1,P1,A1,oops,-80,-82", 100.0))
    router = session.router
    router.process_batch(batch[:3])
    assert [p.tag for p in session.pipelines] == ["P1", "P2"]  # each there from its first line
    router.process_batch(batch[3:])
    stats = {s.tag: s for s in session.stats()}
    n = len(walks["P1"].lines)
    for tag in walks:
        assert stats[tag].good == n and stats[tag].lines == n and stats[tag].estimates == n - 5
    doc = session.summary_json(session.stats())
    assert doc["bad_lines"] == 1 and doc["dropped_lines"] == 0 and set(doc["tags"]) == {"P1", "P2"}
    assert set(doc["tags"]["P1"]) >= {"lines", "estimates", "latency_p50_ms", "latency_p99_ms"}
    # The two tags' estimators are apart: each tag's estimates follow its own walk.
    for tag, w in walks.items():
        est = np.array([u.estimate.p_tag_site for u in updates if u.tag == tag and u.estimate is not None])
        assert np.abs(est[-1, :2] - w.p_site[-1, :2]).max() < 0.3


def test_the_banked_rls_gives_every_tag_the_scalar_estimates_a_round_at_a_time():
    site = Site({a: np.array(p) for a, p in ANCHORS_3.items()}, tags={"P1": TagSpec(1.1), "P3": TagSpec(1.3)})
    walks = [synthetic_walk(minutes=0.1, seed=k) for k in range(4)]
    batch = []
    for j in range(len(walks[0].lines)):
        for k, w in enumerate(walks):
            fields = w.lines[j].split(b"*")[0].decode().split(",")
            batch.append(_line(with_checksum(",".join(["T", fields[1], f"P{k + 1}"] + fields[2:])).encode(),
                               100.0 + w.line_t_s[j] + 1e-4 * k))
    got = {}
    for factory in (estimator_factory, banked_estimator_factory):
        updates: list[TagUpdate] = []
        session, _ = _session(site, [PortSpec("G")], updates.append, factory=factory)
        for i in range(0, len(batch), 37):  # batches holding several rounds, cut anywhere
            session.router.process_batch(batch[i:i + 37])
        got[factory] = {(u.tag, u.reading.t_dev_ms): (u.estimate.t_host_s, *u.estimate.p_tag_site, *u.estimate.cov_site)
                        for u in updates if u.estimate is not None}
    assert len(got[estimator_factory]) == 4 * (len(walks[0].lines) - 5)
    assert got[banked_estimator_factory].keys() == got[estimator_factory].keys()
    for key, want in got[estimator_factory].items():
        np.testing.assert_allclose(got[banked_estimator_factory][key], want, rtol=0, atol=1e-12)


def test_the_banked_tags_start_together_on_the_router_thread_without_a_thread(monkeypatch):
    started: list[str] = []
    start = threading.Thread.start
    monkeypatch.setattr(threading.Thread, "start", lambda self: (started.append(self.name), start(self))[1])
    session, _ = _session(_site(), [PortSpec("G")], lambda u: None, factory=banked_estimator_factory)
    walk = synthetic_walk(minutes=0.02, seed=1)
    batch = [_line(with_checksum(",".join(["T", raw.split(b",")[1].decode(), f"P{k}"]
                                          + raw.split(b"*")[0].decode().split(",")[2:])).encode(), 5.0 + t + 1e-3 * k)
             for raw, t in zip(walk.lines, walk.line_t_s) for k in range(6)]
    session.router.process_batch(batch)
    assert sum(s.estimates > 0 for s in session.stats()) == 6  # every tag started
    assert not [n for n in started if n.startswith("live-start-fix")], started
    solves = []
    real_solve = StartFixes.solve
    monkeypatch.setattr(StartFixes, "solve", lambda self: (solves.append(len(self._pending)), real_solve(self))[1])
    session, _ = _session(_site(), [PortSpec("G")], lambda u: None, factory=banked_estimator_factory)
    session.router.process_batch(batch)
    # the six tags' start fixes asked for in one round are solved in one call (without a model or offsets the raw
    # ranges are the corrected ones: one estimator a tag)
    assert solves[0] == 6 and sum(solves) == 6, solves


def test_host_times_of_one_tag_from_two_ports_are_made_non_decreasing():
    updates: list[TagUpdate] = []
    session, _ = _session(_site(), [PortSpec("anchor-A1", "A1"), PortSpec("anchor-A2", "A2")], updates.append)
    session.router.process_batch([
        _line(b"from: 7D\t Range: 3.00 m\t RX power: -80.00 dBm", 10.000, "anchor-A1", "A1"),
        _line(b"from: 7D\t Range: 4.00 m\t RX power: -80.00 dBm", 9.998, "anchor-A2", "A2"),  # read 2 ms earlier
    ])
    assert [(u.tag, u.reading.anchor, u.line.t_host_s) for u in updates] == [("7D", "A1", 10.0), ("7D", "A2", 10.0)]


def test_the_site_range_offsets_are_subtracted_from_the_corrected_range():
    updates: list[TagUpdate] = []
    session, _ = _session(_site({"A2": 0.25}), [PortSpec("T1")], updates.append)
    session.router.process_batch([_line(b"R,1,A1,3.00,-80.00,-82.00", 1.0, "T1"),
                                  _line(b"R,2,A2,4.00,-80.00,-82.00", 1.1, "T1")])
    assert [u.range_m for u in updates] == [3.0, pytest.approx(3.75)]
    assert [u.reading.range_m for u in updates] == [3.0, 4.0]  # the raw reading is kept as received


def test_the_site_range_scale_is_divided_out_after_its_offset_live():
    updates: list[TagUpdate] = []
    site = dataclasses.replace(_site({"A2": 0.25}), range_scale={"default": 1.25, "A1": 1.5})
    session, _ = _session(site, [PortSpec("T1")], updates.append)
    session.router.process_batch([_line(b"R,1,A1,3.00,-80.00,-82.00", 1.0, "T1"),
                                  _line(b"R,2,A2,4.00,-80.00,-82.00", 1.1, "T1")])
    assert [u.range_m for u in updates] == [pytest.approx(2.0), pytest.approx(3.0)]
    assert [u.reading.range_m for u in updates] == [3.0, 4.0]


def test_a_silent_tag_is_marked_stale_and_kept():
    session, _ = _session(_site(), [PortSpec("G")], lambda u: None, stale_after_s=0.05)
    session.router.process_batch([_line(with_checksum("T,1,P1,A1,3.00,-80.00,-82.00").encode(), 1.0)])
    assert [s.stale for s in session.stats()] == [False]
    time.sleep(0.1)
    (st,) = session.stats()
    assert st.tag == "P1" and st.stale and st.as_dict()["stale"] is True


def test_the_shared_secondary_worker_keys_each_tags_anchors_apart():
    # A raw-range estimator of its own (given), so that the pass-through corrector's lines have secondary work.
    session, _ = _session(_site(), [PortSpec("G")], lambda u: None, secondary_budget=SecondaryBudget(),
                          raw_estimator_factory=estimator_factory(_site()))
    items: list[RoutedSecondary] = []
    session._secondary.submit = lambda item, wake=True: items.append(item)  # handed over, without the thread
    session.router.process_batch([_line(with_checksum(f"T,1,{t},A1,3.00,-80.00,-82.00").encode(), 1.0)
                                  for t in ("P1", "P2")])
    assert [i.anchor for i in items] == ["P1\x1fA1", "P2\x1fA1"] and items[0].pipeline.tag == "P1"


def test_recording_anchor_reads_the_port_back_from_the_file_name():
    assert recording_anchor("x/walk.anchor-A1.uwb.log") == "A1"
    assert recording_anchor("x/walk.T1.uwb.log") == "" and recording_anchor("x/uwb.log") == ""


TRACK = [sys.executable, "-m", "app.cli", "-v", "track"]


def _arduino(tag: str, range_m: float, rss: float) -> bytes:
    return f"from: {tag}\t Range: {range_m:.2f} m\t RX power: {rss:.2f} dBm\t FP power: {rss - 2:.2f} dBm\r\n".encode()


def test_track_anchor_ports_tracks_every_tag_and_replay_reads_the_recordings_back(tmp_path, capsys):
    make_site(tmp_path / "site.toml")
    tags = {"1A": synthetic_walk(minutes=0.1, seed=3), "2B": synthetic_walk(minutes=0.1, seed=4)}
    anchors = list(ANCHORS_3)
    ptys = {a: open_raw_pty() for a in anchors}
    rec = tmp_path / "run.uwb.log"
    cmd = TRACK + [arg for a in anchors for arg in ("--anchor-port", f"{a}={ptys[a][2]}")]
    cmd += ["--site", str(tmp_path / "site.toml"), "--model", "raw", "--record", str(rec), "--no-viewer",
            "--no-smoother", "--json"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    err: list[bytes] = []
    pump = threading.Thread(target=lambda: err.extend(proc.stderr), daemon=True)
    pump.start()
    deadline = time.monotonic() + 30
    while sum(b"connected to" in ln for ln in err) < len(anchors) and time.monotonic() < deadline:
        time.sleep(0.05)
    sent = {a: 0 for a in anchors}
    for k in range(len(tags["1A"].lines)):  # lines of both tags, each on the port of the anchor it ranged
        for tag, w in tags.items():
            fields = w.lines[k].split(b"*")[0].decode().split(",")
            write_all(ptys[fields[2]][0], _arduino(tag, float(fields[3]), float(fields[4])))
            sent[fields[2]] += 1
        time.sleep(0.002)
    time.sleep(1.0)
    proc.send_signal(2)
    out, _ = proc.communicate(timeout=30)
    for master, slave, _ in ptys.values():
        os.close(master)
        os.close(slave)
    assert proc.returncode == 0, b"".join(err[-20:]).decode(errors="replace")
    doc = json.loads(out)
    n = len(tags["1A"].lines)
    assert doc["lines"] == 2 * n and doc["bad_lines"] == 0 and doc["dropped_lines"] == 0
    assert set(doc["tags"]) == {"1A", "2B"}
    for t in tags:
        # Each tag's first rounds start its RLS (a few ranges); the three ports' lines of one round can arrive in
        # any order, which may take a range more.
        assert doc["tags"][t]["lines"] == n and n - 8 <= doc["tags"][t]["estimates"] <= n - 5
        assert doc["tags"][t]["latency_p99_ms"] is not None
    recs = {a: tmp_path / f"run.anchor-{a}.uwb.log" for a in anchors}
    assert {a: len(iter_recording(p)) for a, p in recs.items()} == sent
    # Replayed together, each file as its anchor's port: the same tags, the same estimates.
    assert main(["replay", *map(str, recs.values()), "--site", str(tmp_path / "site.toml"), "--model", "raw",
                 "--speed", "inf", "--no-viewer", "--no-smoother", "--out", str(tmp_path / "r.csv"), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    # The start fix runs beside the lines (a pool): under load a range or two more waits for it.
    assert set(again["tags"]) == set(tags)
    assert all(n - 8 <= s["estimates"] <= n - 5 for s in again["tags"].values()), again["tags"]
    assert set(read_trajectory(tmp_path / "r.csv").tag) == {"1A", "2B"}


class _Viewer:
    """The viewer's place in a session, for its collector: shows nothing."""

    def show(self, snapshot, flush: bool = False) -> None: ...  # type: ignore[no-untyped-def]

    def close(self) -> None: ...


def test_a_routed_session_counts_bad_lines_against_their_anchor_in_the_viewer():
    session, q = _session(_site(), [PortSpec("G"), PortSpec("anchor-A3", "A3")], lambda u: None, viewer=_Viewer())
    broken = with_checksum("T,10,P1,A2,3.20,-80.10,-82.00")[:-2] + "00"  # a gateway line naming A2, checksum off
    session.router.process_batch([
        _line(broken.encode(), 100.0),
        _line(b"from: 1A2B\t Range: x m\t RX power: -80.10 dBm", 100.0, port="anchor-A3", anchor="A3"),
        _line(b"garbage", 100.0),
    ])
    anchors = {a.name: a.bad_lines for a in session.snapshot([]).anchors}
    assert anchors == {"A1": 0, "A2": 1, "A3": 1}  # the anchor port's line is its anchor's, whatever tag it names
    assert session.totals()["bad_lines"] == 3


def test_the_sites_tags_pipelines_are_made_before_the_lines_and_count_from_their_first_line():
    site = Site({a: np.array(p) for a, p in ANCHORS_3.items()}, tags={"P1": TagSpec(1.1), "P2": TagSpec(1.1)})
    made: list[str] = []
    updates: list[TagUpdate] = []

    def factory(s: Site):  # type: ignore[no-untyped-def]
        inner = estimator_factory(s)
        return lambda tag: (made.append(tag), inner(tag))[1]

    session, _ = _session(site, [PortSpec("G")], updates.append, factory=factory)
    assert sorted(made) == ["P1", "P2"]  # at build (no model, no offsets: the raw-range estimate is the estimate)
    assert session.stats() == []  # made, not seen
    session.router.process_batch([_line(with_checksum(f"T,1,{t},A1,3.00,-80.00,-82.00").encode(), 1.0)
                                  for t in ("P2", "P9")])
    assert len(made) == 3  # P9, not in the site, made on its first line
    assert sorted(s.tag for s in session.stats()) == ["P2", "P9"] and [u.tag for u in updates] == ["P2", "P9"]


def test_a_router_behind_sheds_the_raw_range_estimates_never_the_lines_own():
    updates: list[TagUpdate] = []
    site = _site({"A1": 0.1})  # an offset: the raw-range estimate is an estimator of its own
    session, _ = _session(site, [PortSpec("G")], updates.append, factory=banked_estimator_factory,
                          secondary_budget=SecondaryBudget(), smoother_factory=smoother_factory(site))
    submitted: list[RoutedSecondary] = []
    # what the pipelines hand over, without the thread
    session._secondary.submit = lambda item, wake=True: submitted.append(item)
    walk = synthetic_walk(minutes=0.02, seed=1)
    tagged = [with_checksum(",".join(["T", raw.split(b",")[1].decode(), "P1"]
                                     + raw.split(b"*")[0].decode().split(",")[2:])).encode() for raw in walk.lines]
    half = len(tagged) // 2
    now = time.perf_counter()
    fresh = [ReceivedLine("G", 5.0 + t, now, raw) for raw, t in zip(tagged[:half], walk.line_t_s)]
    late = [ReceivedLine("G", 5.0 + t, now - 0.5, raw) for raw, t in zip(tagged[half:], walk.line_t_s[half:])]
    session.router.process_batch(fresh)
    # made in the router's round, or handed over to be made in the follow-up
    n_raw = sum(u.raw_estimate is not None for u in updates) + sum(r.item.raw is not None for r in submitted)
    n_submitted = len(submitted)
    assert n_submitted == half
    session.router.process_batch(late)  # received half a second ago: the router is behind
    assert len(submitted) == n_submitted  # nothing handed to the smoother either
    late_updates = updates[half:]
    assert len(late_updates) == len(late) and all(u.estimate is not None for u in late_updates)
    assert all(u.raw_estimate is None for u in late_updates) and n_raw > 0
    assert session.router.shed == len(late) and session.secondary_shed() == len(late)
    assert sum(st.shed for st in session.stats()) == len(late)  # and each tag's stats say so
    # without a budget (replay) nothing is shed, however late the lines
    updates.clear()
    session, _ = _session(site, [PortSpec("G")], updates.append, factory=banked_estimator_factory)
    session.router.process_batch([ReceivedLine("G", 5.0 + t, 0.0, raw) for raw, t in zip(tagged, walk.line_t_s)])
    assert session.router.shed == 0 and sum(u.raw_estimate is not None for u in updates) > half
