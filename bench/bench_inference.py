"""Inference speed of the cascade on one core: batched throughput and single-measurement latency, each beside
torch eager measured in the same run.

    python bench/bench_inference.py [--model MODEL] [--rows 1000000] [--repeats 5] [--json]

The default path (``CascadeModel.predict`` / ``predict_one``) is the C kernel of models.native where it builds, else
numpy; its figures are the ``batched_numpy_*`` and ``single_numpy_*`` keys (kept from before the kernel existed),
``default_path`` says which ran, and the numpy stacks are timed on their own beside it (``*_numpy_only_*``).
Targets (issue 19): batched >= 3 M measurements/s of CPU time and >= 3.5 x torch eager float32, one measurement
<= 3 us of CPU time.

Without --model the cascade has the default architecture (Table I, regressors as 3-member ensembles, sigma heads)
and random weights: speed does not depend on the weight values. Times are medians over repeats; single-measurement
figures are given as wall time and as this process's CPU time, which is what the wall time would be on an idle core
(the machine may be shared).
"""

from __future__ import annotations

import os

# One core: numpy's BLAS and torch must not spread over more (set before numpy is imported).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from typing import Callable  # noqa: E402

import numpy as np  # noqa: E402


def _median_time(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Median (wall, CPU) seconds of one call."""
    wall, cpu = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def _per_call(fn: Callable[[], object], calls: int, repeats: int) -> tuple[float, float]:
    """Median (wall, CPU) seconds per call."""
    wall, cpu = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        for _ in range(calls):
            fn()
        wall.append((time.perf_counter() - w0) / calls)
        cpu.append((time.process_time() - c0) / calls)
    return statistics.median(wall), statistics.median(cpu)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", help="model file (default: the default architecture with random weights)")
    ap.add_argument("--rows", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--calls", type=int, default=20_000, help="single-measurement calls per repeat")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    import torch

    from models.artifact import load_model
    from models.networks import TorchCascade
    from models.synthetic import random_cascade

    torch.set_num_threads(1)
    model = load_model(args.model) if args.model else random_cascade(seed=0)
    rng = np.random.default_rng(0)
    n = args.rows
    raw = np.column_stack([rng.uniform(0.5, 25, n), rng.uniform(-105, -75, n), rng.uniform(-115, -78, n)])
    allf = np.column_stack([raw, raw[:, 1] - raw[:, 2]])
    cols = [("range_m", "rss_dbm", "fppl_dbm", "pm_db").index(f) for f in model.features]
    x = np.ascontiguousarray(allf[:, cols])

    model.predict(x[:1000])  # build the C kernel or the numpy stacks
    model._predict_numpy(x[:1000], exact=False)
    load0 = os.getloadavg()[0]
    t_np = _median_time(lambda: model.predict(x), args.repeats)
    t_np_only = _median_time(lambda: model._predict_numpy(x, exact=False), args.repeats)
    t_fused = _median_time(lambda: model.batched[np.float32].forward(x), args.repeats)
    t_exact = _median_time(lambda: model.predict(x, exact=True), max(1, args.repeats // 2))
    # the torch reference computes the same five outputs (no routing or mixture)
    tc64 = TorchCascade(model, dtype=torch.float64)
    tc32 = TorchCascade(model, dtype=torch.float32)
    xt64 = torch.from_numpy(x)
    xt32 = xt64.to(torch.float32)
    t_t64 = _median_time(lambda: tc64(xt64), args.repeats)
    t_t32 = _median_time(lambda: tc32(xt32), args.repeats)

    r0, s0, f0 = (float(v) for v in raw[0])
    one_np = _per_call(lambda: model.predict_one(r0, s0, f0), args.calls, args.repeats)
    one_np_only = _per_call(lambda: model._predict_one_numpy(r0, s0, f0), args.calls, args.repeats)
    x1 = xt32[:1]
    torch_calls = max(1, args.calls // 10)
    one_t = _per_call(lambda: tc32(x1), torch_calls, args.repeats)
    lan = tc32.lanann
    z1 = torch.zeros((1, len(model.features)))
    one_lan = _per_call(lambda: lan(z1), torch_calls, args.repeats)

    res = {
        "rows": n,
        "repeats": args.repeats,
        "load_average": load0,
        "load_average_end": os.getloadavg()[0],
        "default_path": "c-kernel" if model.native is not None else "numpy",
        "fused_width": [int(layer.w.shape[1]) for layer in model.fused.layers],
        # batched: measurements per second, wall clock and CPU time of this process
        "batched_numpy_per_s": n / t_np[0],
        "batched_numpy_cpu_per_s": n / t_np[1],
        "batched_numpy_only_cpu_per_s": n / t_np_only[1],
        "batched_numpy_networks_only_cpu_per_s": n / t_fused[1],
        "batched_numpy_exact_f64_cpu_per_s": n / t_exact[1],
        "batched_torch_eager_f32_per_s": n / t_t32[0],
        "batched_torch_eager_f32_cpu_per_s": n / t_t32[1],
        "batched_torch_eager_f64_cpu_per_s": n / t_t64[1],
        "batched_ratio_numpy_to_torch_f32_cpu": t_t32[1] / t_np[1],
        # one measurement: microseconds per call
        "single_numpy_wall_us": one_np[0] * 1e6,
        "single_numpy_cpu_us": one_np[1] * 1e6,
        "single_numpy_only_cpu_us": one_np_only[1] * 1e6,
        "single_torch_eager_wall_us": one_t[0] * 1e6,
        "single_torch_eager_cpu_us": one_t[1] * 1e6,
        "single_torch_eager_lanann_only_cpu_us": one_lan[1] * 1e6,
        "single_ratio_torch_to_numpy_cpu": one_t[1] / one_np[1],
    }
    res["targets"] = {
        "batched_ge_3M_per_s": res["batched_numpy_cpu_per_s"] >= 3e6,
        "batched_ge_3_5x_torch": res["batched_ratio_numpy_to_torch_f32_cpu"] >= 3.5,
        "single_le_3us": res["single_numpy_cpu_us"] <= 3.0,
    }
    if args.json:
        print(json.dumps(res))
        return
    print(f"cascade: features {', '.join(model.features)}; fused layer widths {res['fused_width']}; "
          f"default path {res['default_path']}; load average {res['load_average']:.2f} -> "
          f"{res['load_average_end']:.2f} on {os.cpu_count()} CPUs")
    print(f"batched, {n} rows, median of {args.repeats}, M measurements/s (wall / CPU):")
    print(f"  default ({res['default_path']:8s})      {res['batched_numpy_per_s'] / 1e6:6.2f} / "
          f"{res['batched_numpy_cpu_per_s'] / 1e6:6.2f}  [target >= 3]")
    print(f"  numpy float32 alone      {'':6s}   {res['batched_numpy_only_cpu_per_s'] / 1e6:6.2f}")
    print(f"  numpy, networks only     {'':6s}   {res['batched_numpy_networks_only_cpu_per_s'] / 1e6:6.2f}")
    print(f"  numpy float64 (exact)    {'':6s}   {res['batched_numpy_exact_f64_cpu_per_s'] / 1e6:6.2f}")
    print(f"  torch eager float32      {res['batched_torch_eager_f32_per_s'] / 1e6:6.2f} / "
          f"{res['batched_torch_eager_f32_cpu_per_s'] / 1e6:6.2f}")
    print(f"  torch eager float64      {'':6s}   {res['batched_torch_eager_f64_cpu_per_s'] / 1e6:6.2f}")
    print(f"  default / torch f32 (CPU) {res['batched_ratio_numpy_to_torch_f32_cpu']:5.2f} x  [target >= 3.5]")
    print(f"single measurement, median of {args.repeats} x {args.calls} calls:")
    print(f"  predict_one (default)    {res['single_numpy_wall_us']:7.2f} us wall, {res['single_numpy_cpu_us']:7.2f} us CPU"
          "  [target <= 3 us CPU]")
    print(f"  numpy one-row path       {'':7s}         {res['single_numpy_only_cpu_us']:7.2f} us CPU")
    print(f"  torch eager cascade      {res['single_torch_eager_wall_us']:7.2f} us wall, "
          f"{res['single_torch_eager_cpu_us']:7.2f} us CPU (LaNANN alone {res['single_torch_eager_lanann_only_cpu_us']:.2f} us)")
    print(f"  torch / numpy            {res['single_ratio_torch_to_numpy_cpu']:7.2f} x")


if __name__ == "__main__":
    main()
