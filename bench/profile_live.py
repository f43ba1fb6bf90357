"""Where a live line's time goes: cProfile over the router's work for many tags' gateway lines, in process.

The lines of ``--tags`` tags (``T`` lines, 8 anchors, 10 Hz each, as ``bench_live_latency.py --tags`` sends them)
go through :meth:`app.live.router.TagRouter.process_batch` in batches of ``--batch`` lines on this thread: parse,
route, correct (one call a batch), each tag's RLS on corrected and on raw ranges, and, unless ``--no-smoother``, each
tag's fixed-lag smoother on every range (as ``oluc replay`` runs it; live, the smoother runs on its own thread within
its budget). No serial port, recording or thread switch: this is the CPU per line of the processing itself.

    python bench/profile_live.py [--tags 50] [--seconds 5] [--batch 64] [--no-smoother] [--top 25]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import sys
import time

from bench_live_latency import bench_site, gateway_lines

from app.live.router import TagRouter
from app.live.serial_reader import ReceivedLine
from app.live.session import PortSpec, build_routed_session
from app.live.wiring import banked_estimator_factory, load_corrector, smoother_factory


class _Idle:
    def start(self) -> None: ...

    def stop(self, *, timeout_s: float = 5.0) -> None: ...

    def counters(self):  # type: ignore[no-untyped-def]
        from app.live.serial_reader import SourceCounters

        return SourceCounters()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tags", type=int, default=50)
    ap.add_argument("--anchors", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--model", default="raw")
    ap.add_argument("--no-smoother", action="store_true")
    ap.add_argument("--top", type=int, default=25)
    args = ap.parse_args(argv)
    site = bench_site(args.anchors, n_tags=args.tags)
    lines = gateway_lines(site, args.seconds, 10.0, seed=0, n_tags=args.tags)
    session = build_routed_session([PortSpec("G")], site=site, corrector=load_corrector(args.model),
                                   estimator_factory=banked_estimator_factory(site),
                                   smoother_factory=None if args.no_smoother else smoother_factory(site),
                                   make_source=lambda spec, q: _Idle())
    router: TagRouter = session.router  # type: ignore[assignment]
    received = [ReceivedLine("G", 1000.0 + due_s, 0.0, raw.rstrip(b"\r\n")) for due_s, _, _, raw in lines]
    prof = cProfile.Profile()
    t0, c0 = time.perf_counter(), time.process_time()
    prof.enable()
    for i in range(0, len(received), args.batch):
        router.process_batch(received[i:i + args.batch])
    prof.disable()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    s = io.StringIO()
    pstats.Stats(prof, stream=s).sort_stats("cumulative").print_stats(args.top)
    print(s.getvalue())
    n = len(received)
    print(f"{n} lines of {args.tags} tags ({args.seconds:g} s at {len(lines) / args.seconds:.0f} lines/s), smoother "
          f"{'off' if args.no_smoother else 'on, every range'}: {1e3 * cpu / n:.3f} ms CPU a line under cProfile "
          f"({cpu / args.seconds:.2f} cores at that rate; wall {wall:.1f} s); load {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} CPUs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
