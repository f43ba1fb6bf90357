"""Speed and peak memory of OLUC's readers on a 2-million-line recording and a 2-million-row UWB CSV, beside
numpy.loadtxt and the csv module on the same files in the same run (issue 12).

    python bench/bench_readers.py [--lines 2000000] [--repeats 3] [--dir DIR] [--json]

The files are generated (seeded) in a temporary folder, or in --dir (kept, and reused when present): a tag walking a
circle among 8 anchors, ``R`` lines with checksums and CR LF as the simulator writes them (about 47 bytes a line), and
the same rows as a UWB CSV (``t,tag,anchor,range_m,rss_dbm,fppl_dbm,t_dev_ms``). Each reader runs in a fresh child
process: the time is the read alone (wall and CPU, median over repeats), the peak memory is the child's peak
resident size (ru_maxrss) above what it held after its imports, as a multiple of the file's size. Readers:

- ``oluc scan_recording`` (calib.io.recording, columnar) and ``oluc read_uwb_csv`` (calib.io.uwbcsv, columnar);
- ``oluc row rules``: the same files through OLUC's exact row-by-row rules (iter_recording + parse_line; the CSV
  reader with its columnar path off), which is how they were read before;
- ``numpy.loadtxt`` of the CSV's numeric columns, and ``csv.reader`` (every row as a list of strings) of each file.

Targets: >= 500 k lines/s and peak <= 3x the file size. On a shared machine wall time counts other processes'
time too: CPU time is given beside it, and the load average at the start.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
ANCHORS = np.array([[0, 0, 2.1], [10, 0, 2.2], [10, 8, 2.0], [0, 8, 2.3], [5, -1, 2.5], [11, 4, 2.4], [5, 9, 2.6],
                    [-1, 4, 2.2]], dtype=np.float64)

_CHILD = r"""
import json, resource, sys, time
kind, path = sys.argv[1], sys.argv[2]
import numpy as np, csv
if kind.startswith("oluc"):
    from calib.io.recording import iter_recording, parse_recorded, scan_recording
    from calib.io.protocol import readings_to_columns
    import calib.io.uwbcsv as uwbcsv
def run():
    if kind == "oluc-recording":
        return len(scan_recording(path)[0])
    if kind == "oluc-recording-rows":
        times, readings, _ = parse_recorded(iter_recording(path))
        return len(readings_to_columns(readings)["range_m"])
    if kind == "oluc-csv":
        return len(uwbcsv.read_uwb_csv(path))
    if kind == "oluc-csv-rows":
        uwbcsv.split_fields = lambda *a: None
        return len(uwbcsv.read_uwb_csv(path))
    if kind == "loadtxt-csv":
        return len(np.loadtxt(path, delimiter=",", skiprows=1, usecols=(0, 3, 4, 5, 6)))
    if kind == "csv-module":
        with open(path, newline="", encoding="utf-8", errors="replace") as fh:
            return len(list(csv.reader(fh)))
    raise SystemExit(f"unknown reader {kind}")
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
w0, c0 = time.perf_counter(), time.process_time()
n = run()
wall, cpu = time.perf_counter() - w0, time.process_time() - c0
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"rows": n, "wall_s": wall, "cpu_s": cpu, "peak_kib": peak - base}))
"""


def _checksums(payloads: list[bytes]) -> np.ndarray:
    """XOR of each payload's bytes, in numpy."""
    joined = b"".join(payloads)
    a = np.frombuffer(joined, dtype=np.uint8)
    starts = np.cumsum([0] + [len(p) for p in payloads[:-1]])
    return np.bitwise_xor.reduceat(a, starts)


def generate(folder: Path, n: int, seed: int = 12) -> tuple[Path, Path]:
    """The recording and the CSV of ``n`` ranges (written once per folder and size)."""
    rec, csv_path = folder / f"walk{n}.uwb.log", folder / f"walk{n}.uwb.csv"
    if rec.exists() and csv_path.exists():
        return rec, csv_path
    rng = np.random.default_rng(seed)
    t = 1_734_430_000.0 + np.cumsum(rng.uniform(0.001, 0.009, n))
    phase = (t - t[0]) * 0.2
    tag = np.column_stack([5 + 3 * np.cos(phase), 4 + 3 * np.sin(phase), np.full(n, 1.1)])
    k = rng.integers(0, len(ANCHORS), n)
    true_m = np.linalg.norm(tag - ANCHORS[k], axis=1)
    range_m = np.round(true_m + 0.1 + rng.normal(0, 0.05, n), 3)
    rss = np.round(-78 - 20 * np.log10(np.maximum(true_m, 0.5)) + rng.normal(0, 1.5, n), 2)
    fppl = np.round(rss - np.abs(rng.normal(1.5, 1.5, n)), 2)
    t_ms = ((t - t[0]) * 1000).astype(np.int64) + 120_000
    names = [f"A{i + 1}" for i in range(len(ANCHORS))]
    with open(rec, "wb") as fh_rec, open(csv_path, "w", encoding="utf-8", newline="") as fh_csv:
        fh_csv.write("t,tag,anchor,range_m,rss_dbm,fppl_dbm,t_dev_ms\n")
        step = 200_000
        for lo in range(0, n, step):
            sl = slice(lo, min(n, lo + step))
            cols = (t[sl].tolist(), k[sl].tolist(), range_m[sl].tolist(), rss[sl].tolist(), fppl[sl].tolist(),
                    t_ms[sl].tolist())
            payloads = [f"R,{ms},{names[a]},{r:.3f},{p:.2f},{f:.2f}".encode()
                        for _, a, r, p, f, ms in zip(*cols)]
            sums = _checksums(payloads).tolist()
            fh_rec.write(b"".join(b"%.6f %s*%02X\r\n" % (ts, p, c) for ts, p, c in zip(cols[0], payloads, sums)))
            fh_csv.write("".join(f"{ts:.6f},T1,{names[a]},{r:.3f},{p:.2f},{f:.2f},{ms}\n"
                                 for ts, a, r, p, f, ms in zip(*cols)))
    return rec, csv_path


def measure(kind: str, path: Path, repeats: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    runs = []
    for _ in range(repeats):
        out = subprocess.run([sys.executable, "-c", _CHILD, kind, str(path)], capture_output=True, text=True,
                             env=env, check=True).stdout
        runs.append(json.loads(out.strip().splitlines()[-1]))
    size = path.stat().st_size
    rows = runs[0]["rows"]
    wall = statistics.median(r["wall_s"] for r in runs)
    cpu = statistics.median(r["cpu_s"] for r in runs)
    peak = statistics.median(r["peak_kib"] for r in runs) * 1024
    return {"reader": kind, "file": path.name, "file_mb": size / 1e6, "rows": rows, "wall_s": wall, "cpu_s": cpu,
            "lines_per_s_wall": rows / wall, "lines_per_s_cpu": rows / cpu, "peak_mb": peak / 1e6,
            "peak_x_file": peak / size, "repeats": repeats}


PLAN = (
    ("recording", ("oluc-recording", "oluc-recording-rows", "csv-module")),
    ("csv", ("oluc-csv", "oluc-csv-rows", "loadtxt-csv", "csv-module")),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lines", type=int, default=2_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dir", help="folder for the generated files (kept; default: a temporary one)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(args.dir) if args.dir else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        rec, csv_path = generate(folder, args.lines)
        load = os.getloadavg()[0]
        results = []
        for which, kinds in PLAN:
            path = rec if which == "recording" else csv_path
            for kind in kinds:
                results.append(measure(kind, path, args.repeats))
    for which, kinds in PLAN:
        ours = next(r for r in results if r["reader"] == kinds[0])
        for r in results:
            if r["reader"] in kinds and r["file"] == ours["file"]:
                r["speed_vs_oluc"] = r["cpu_s"] / ours["cpu_s"]
    if args.json:
        print(json.dumps({"load_average_1min": load, "results": results}))
        return
    print(f"load average at start: {load:.2f} (on {os.cpu_count()} CPUs); medians over {args.repeats} runs")
    print(f"{'file':22s}{'reader':22s}{'rows':>9s}{'wall s':>8s}{'cpu s':>8s}{'k lines/s wall':>16s}"
          f"{'k lines/s cpu':>15s}{'peak MB':>9s}{'x file':>8s}{'cpu time / oluc':>17s}")
    for r in results:
        print(f"{r['file']:22s}{r['reader']:22s}{r['rows']:9d}{r['wall_s']:8.2f}{r['cpu_s']:8.2f}"
              f"{r['lines_per_s_wall'] / 1e3:16.0f}{r['lines_per_s_cpu'] / 1e3:15.0f}{r['peak_mb']:9.0f}"
              f"{r['peak_x_file']:8.2f}{r['speed_vs_oluc']:17.2f}")
    print("targets: >= 500 k lines/s, peak <= 3.00 x file")


if __name__ == "__main__":
    main()
