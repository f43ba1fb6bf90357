"""GTSAM smoother cost (issue 6): batch smoothing of a walk, fixed-lag update latency, cost against walk length.

The walk: a seeded synthetic rectangle walk at 1 m/s, 3 anchors each ranged at 10 Hz (one round of 3 ranges per
100 ms), 0.1 m range noise, 2-D at the tag's known height (the paper's setting), constant-velocity motion prior,
Huber kernel. The smoother starts from an RLS run over the same ranges; that run is outside the timed part and
reported apart ("batch" is graph construction + the nonlinear solve; marginal covariances are timed apart too).

Targets: batch smoothing of a 5-minute walk within 1 s; fixed-lag update p99 <= 5 ms; cost near-linear in the
walk length (1, 5, 20, 60 minutes). Figures are medians over the repeats; each repeat's own figure is listed too.

Baselines measured in the same run, on the same walk, so that a loaded machine shows in both: the RLS pass over
the walk (the smoother's start; its time per epoch for the fixed-lag update).

The RLS pass itself (issue 19, "rls"): the scalar RLS against the filterpy implementation it replaced
(fusion.rls_filterpy), on the same walk, the two timed alternately in each repeat; targets <= 0.1 s for the
5-minute walk and >= 10 x faster than filterpy, with the largest difference of their estimates. The fixed-lag update is timed in
wall-clock and in CPU time of its thread: on a shared machine the wall-clock tail is mostly the scheduler running
other processes in the middle of an update (the load average is printed), the CPU-time tail is the update's own.

The class-aware smoother (issue 14, "nlos"): the batch EM (fusion.smoother_nlos.smooth_nlos: solves until the
link posterior settles, marginals off) and the fixed-lag update with the forward link filter, on a walk of the same
length whose links are blocked in spells (fusion.synthetic.blocked_walk), beside the plain smoother on the same
ranges (their ratio: the cost of the class awareness); targets as above (batch <= 1 s, fixed-lag p99 <= 5 ms), in
wall-clock and in CPU time (the batch: of the whole EM, the RLS start and the E-steps included).

    python bench/bench_smoother.py [--walk-min 5] [--lengths 1 5 20 60] [--repeats 3] [--lag-s 3]
                                   [--only {all,rls,nlos}] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import Callable, Sequence

import numpy as np

from fusion.nlos import NlosConfig
from fusion.rls import Rls, RlsConfig
from fusion.rls_filterpy import FilterpyRls
from fusion.smoother import SmootherConfig, smooth_batch, smooth_fixed_lag
from fusion.smoother_nlos import smooth_nlos, smooth_nlos_fixed_lag
from fusion.synthetic import DEFAULT_ANCHORS, blocked_walk, synthetic_walk
from fusion.types import group_epochs

HEIGHT_M = 1.2


def _walk(minutes: float, seed: int):
    return synthetic_walk(shape="rectangle", duration_s=minutes * 60.0, rate_hz=10.0, anchors=DEFAULT_ANCHORS,
                          noise_sigma_m=0.1, height_m=HEIGHT_M, seed=seed)


def _rmse(est, walk) -> float:
    truth = np.column_stack([np.interp(est.t_s, walk.t_truth_s, walk.p_truth_site[:, k]) for k in range(3)])
    return float(np.sqrt(np.mean(np.sum((est.p_site - truth) ** 2, axis=1))))


def _rls(walk, cfg: SmootherConfig):
    """The RLS pass over the walk, its seconds, and its estimate at the smoother's epochs."""
    t0 = time.perf_counter()
    est = Rls(walk.anchors, config=RlsConfig(height_m=HEIGHT_M, output_epoch_s=0.0)).run(walk.meas).estimate
    rls_s = time.perf_counter() - t0
    ep = group_epochs(walk.meas.t_s, walk.meas.anchor_idx, epoch_s=cfg.epoch_s)
    init = np.column_stack([np.interp(ep.t_s, est.t_s, est.p_site[:, k]) for k in range(3)])
    return init, rls_s, est


def _median(values) -> float:
    return float(np.median(np.asarray(values, dtype=np.float64)))


def bench_batch(minutes: float, repeats: int, cfg: SmootherConfig, *, rls_repeats: int = 1) -> dict:
    walk = _walk(minutes, seed=0)
    init, rls_s, rls_est = _rls(walk, cfg)
    rls_runs = [rls_s] + [_rls(walk, cfg)[1] for _ in range(rls_repeats - 1)]
    runs = []
    for _ in range(repeats):
        r = smooth_batch(walk.meas, walk.anchors, config=cfg, initial_p_site=init)
        runs.append((r.build_s, r.solve_s, r.covariance_s, r.iterations))
    build, solve, cov, iters = (np.array(x) for x in zip(*runs))
    batch = build + solve
    rls_med = _median(rls_runs)
    return {
        "minutes": minutes, "epochs": len(init), "ranges": len(walk.meas),
        "batch_s": _median(batch), "batch_runs_s": batch.tolist(), "build_s": _median(build),
        "solve_s": _median(solve), "covariance_s": _median(cov) if cfg.covariance else None,
        "iterations": int(np.median(iters)), "rls_init_s": rls_med, "rls_runs_s": rls_runs,
        "batch_over_rls": _median(batch) / rls_med, "rmse_m": _rmse(r.estimate, walk),
        "rls_rmse_m": _rmse(rls_est, walk),
    }


def bench_rls(minutes: float, repeats: int) -> dict:
    """The RLS pass over the batch walk, scalar and filterpy, alternately; medians and each repeat."""
    walk = _walk(minutes, seed=0)
    cfg = RlsConfig(height_m=HEIGHT_M, output_epoch_s=0.0)
    fast_runs, ref_runs, fast_cpu, ref_cpu = [], [], [], []
    for _ in range(repeats):
        for impl, runs, cpu in ((Rls, fast_runs, fast_cpu), (FilterpyRls, ref_runs, ref_cpu)):
            t0, c0 = time.perf_counter(), time.process_time()
            res = impl(walk.anchors, config=cfg).run(walk.meas)
            runs.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)  # what the wall time would be on an idle core
            if impl is Rls:
                fast = res
            else:
                ref = res
    fast_s, ref_s = _median(fast_runs), _median(ref_runs)
    diff = float(np.max(np.abs(fast.estimate.p_site - ref.estimate.p_site)))
    return {"minutes": minutes, "ranges": len(walk.meas), "epochs": len(fast.estimate), "rls_s": fast_s,
            "rls_runs_s": fast_runs, "filterpy_s": ref_s, "filterpy_runs_s": ref_runs,
            "speedup_vs_filterpy": ref_s / fast_s, "rls_cpu_s": _median(fast_cpu), "filterpy_cpu_s": _median(ref_cpu),
            "speedup_vs_filterpy_cpu": _median(ref_cpu) / _median(fast_cpu), "us_per_range": fast_s * 1e6 / len(walk.meas),
            "max_abs_diff_m": diff, "same_rejections": bool(np.array_equal(fast.accepted, ref.accepted))}


def bench_fixed_lag(minutes: float, repeats: int, cfg: SmootherConfig) -> dict:
    walk = _walk(minutes, seed=1)
    _, rls_s, rls_est = _rls(walk, cfg)
    p50, p99, mx, c50, c99, mean, rmse = [], [], [], [], [], [], []
    for _ in range(repeats):
        r = smooth_fixed_lag(walk.meas, walk.anchors, config=cfg)
        ms = r.update_s * 1e3
        cpu_ms = r.update_cpu_s * 1e3
        p50.append(np.median(ms))
        p99.append(np.percentile(ms, 99))
        mx.append(ms.max())
        c50.append(np.median(cpu_ms))
        c99.append(np.percentile(cpu_ms, 99))
        mean.append(ms.mean())
        rmse.append(_rmse(r.estimate, walk))
    rls_per_epoch_ms = rls_s * 1e3 / len(r.update_s)
    return {"minutes": minutes, "lag_s": cfg.lag_s, "updates": len(r.update_s), "p50_ms": _median(p50),
            "p99_ms": _median(p99), "p99_runs_ms": [float(x) for x in p99], "max_ms": _median(mx),
            "mean_ms": _median(mean), "cpu_p50_ms": _median(c50), "cpu_p99_ms": _median(c99),
            "rls_per_epoch_ms": rls_per_epoch_ms, "mean_over_rls": _median(mean) / rls_per_epoch_ms,
            "rmse_m": _median(rmse), "rls_rmse_m": _rmse(rls_est, walk)}


def _cpu_timed(fn):  # type: ignore[no-untyped-def]
    """fn() and the CPU seconds of this process it took (every thread: what the wall time is on idle cores)."""
    c0 = time.process_time()
    out = fn()
    return out, time.process_time() - c0


def bench_nlos(minutes: float, repeats: int, cfg: SmootherConfig) -> dict:
    """The class-aware batch (EM) and fixed-lag smoother on a blocked walk, beside the plain batch and fixed-lag
    smoother on the same ranges, alternately in each repeat (a loaded machine shows in both)."""
    walk = blocked_walk(duration_s=minutes * 60.0, height_m=HEIGHT_M, seed=0)
    plain, plain_cpu, em, em_total, em_cpu, fl, fl_cpu, fl_plain, fl_plain_cpu = ([] for _ in range(9))
    for _ in range(repeats):
        ref, c = _cpu_timed(lambda: smooth_batch(walk.meas, walk.anchors, config=cfg))
        plain.append(ref.build_s + ref.solve_s)
        plain_cpu.append(c)
        res, c = _cpu_timed(lambda: smooth_nlos(walk.meas, walk.anchors, config=cfg, nlos=NlosConfig()))
        em.append(res.smoother_s)
        em_total.append(res.solve_s)
        em_cpu.append(c)
        f = smooth_nlos_fixed_lag(walk.meas, walk.anchors, config=cfg, nlos=NlosConfig())
        fl.append(f.update_s * 1e3)
        fl_cpu.append(f.update_cpu_s * 1e3)
        g = smooth_fixed_lag(walk.meas, walk.anchors, config=cfg)
        fl_plain.append(g.update_s * 1e3)
        fl_plain_cpu.append(g.update_cpu_s * 1e3)
    post = res.p_los_posterior
    ok = np.isfinite(post)
    ms = np.concatenate(fl)
    p99 = lambda runs: _median([np.percentile(x, 99) for x in runs])  # noqa: E731
    return {"minutes": minutes, "ranges": len(walk.meas), "batch_s": _median(em), "batch_runs_s": em,
            "em_total_s": _median(em_total), "batch_cpu_s": _median(em_cpu), "batch_cpu_runs_s": em_cpu,
            "em_solves": res.iterations, "converged": res.converged, "plain_batch_s": _median(plain),
            "plain_batch_cpu_s": _median(plain_cpu),
            "batch_over_plain": _median(em) / _median(plain), "batch_cpu_over_plain": _median(em_cpu) / _median(plain_cpu),
            "rmse_m": _rmse(res.result.estimate, walk), "plain_rmse_m": _rmse(ref.estimate, walk),
            "posterior_accuracy": float(np.mean((post[ok] < 0.5) == walk.nlos[ok])),
            "cascade_accuracy": float(np.mean((walk.meas.p_los < 0.5) == walk.nlos)),
            "fixed_lag_p50_ms": float(np.median(ms)), "fixed_lag_p99_ms": p99(fl),
            "fixed_lag_cpu_p99_ms": p99(fl_cpu), "plain_fixed_lag_p99_ms": p99(fl_plain),
            "plain_fixed_lag_cpu_p99_ms": p99(fl_plain_cpu),
            "fixed_lag_cpu_p99_over_plain": p99(fl_cpu) / p99(fl_plain_cpu),
            "fixed_lag_rmse_m": _rmse(f.estimate, walk), "plain_fixed_lag_rmse_m": _rmse(g.estimate, walk)}


def _print_nlos(r: dict) -> None:
    runs = ", ".join(f"{x:.3f}" for x in r["batch_runs_s"])
    cpu = ", ".join(f"{x:.3f}" for x in r["batch_cpu_runs_s"])
    print(f"class-aware batch (EM, {r['em_solves']} solves, settled {r['converged']}) {r['minutes']:g} min, "
          f"{r['ranges']} ranges: build + solve {r['batch_s']:.3f} s (runs {runs}) [target <= 1 s], with the RLS "
          f"start and the E-steps {r['em_total_s']:.3f} s; CPU time of the whole EM {r['batch_cpu_s']:.3f} s "
          f"(runs {cpu})")
    print(f"  baseline plain batch (gtsam) on the same ranges: build + solve {r['plain_batch_s']:.3f} s, CPU "
          f"{r['plain_batch_cpu_s']:.3f} s; class-aware / plain = {r['batch_over_plain']:.2f} (CPU "
          f"{r['batch_cpu_over_plain']:.2f}); RMSE {r['rmse_m']:.4f} m (plain {r['plain_rmse_m']:.4f} m); "
          f"p(LoS) accuracy posterior {r['posterior_accuracy']:.3f}, cascade {r['cascade_accuracy']:.3f}")
    print(f"class-aware fixed-lag: update p50 {r['fixed_lag_p50_ms']:.2f} ms, p99 {r['fixed_lag_p99_ms']:.2f} ms "
          f"[target <= 5 ms], CPU p99 {r['fixed_lag_cpu_p99_ms']:.2f} ms; RMSE {r['fixed_lag_rmse_m']:.4f} m")
    print(f"  baseline plain fixed-lag on the same walk: p99 {r['plain_fixed_lag_p99_ms']:.2f} ms, CPU p99 "
          f"{r['plain_fixed_lag_cpu_p99_ms']:.2f} ms; class-aware / plain CPU p99 = "
          f"{r['fixed_lag_cpu_p99_over_plain']:.2f}; RMSE {r['plain_fixed_lag_rmse_m']:.4f} m")


def _nlos_targets(r: dict) -> dict:
    return {"nlos_batch_within_1s": r["batch_s"] <= 1.0, "nlos_batch_cpu_within_1s": r["batch_cpu_s"] <= 1.0,
            "nlos_fixed_lag_p99_le_5ms": r["fixed_lag_p99_ms"] <= 5.0,
            "nlos_fixed_lag_cpu_p99_le_5ms": r["fixed_lag_cpu_p99_ms"] <= 5.0}


def _started(setting: str) -> dict:
    """A report's head: its setting and the load average as the measuring starts."""
    return {"setting": setting, "load_avg_1min": {"start": os.getloadavg()[0]}}


def _report(out: dict, targets: Callable[[dict], dict], as_json: bool, show: Callable[[dict], None]) -> int:
    """Stamps the load average at the end and which targets ``out`` meets, then writes it: one JSON line, or its
    setting and load as a line of text followed by ``show(out)``."""
    out["load_avg_1min"]["end"] = os.getloadavg()[0]
    out["targets"] = targets(out)
    if as_json:
        sys.stdout.write(json.dumps(out) + "\n")
        return 0
    load = out["load_avg_1min"]
    print(f"{out['setting']}; load average {load['start']:.2f} -> {load['end']:.2f} on {os.cpu_count()} CPUs")
    show(out)
    return 0


def _report_nlos(args: argparse.Namespace) -> int:
    cfg = SmootherConfig(height_m=HEIGHT_M, motion=args.motion, lag_s=args.lag_s, covariance=False)
    out = _started(f"3 anchors x 10 Hz, 2-D, {args.motion}, Huber, blocked links, repeats {args.repeats}")
    out["nlos"] = bench_nlos(args.walk_min, args.repeats, cfg)
    return _report(out, lambda o: _nlos_targets(o["nlos"]), args.json, lambda o: _print_nlos(o["nlos"]))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--walk-min", type=float, default=5.0, help="walk length for the batch and fixed-lag targets")
    ap.add_argument("--lengths", type=float, nargs="+", default=[1.0, 5.0, 20.0, 60.0], help="minutes")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--lag-s", type=float, default=3.0)
    ap.add_argument("--motion", choices=("random_walk", "constant_velocity"), default="constant_velocity")
    ap.add_argument("--only", choices=("all", "rls", "nlos"), default="all",
                    help="rls: the RLS pass alone; nlos: the class-aware smoother alone (all: both, and the rest)")
    ap.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be at least 1")
    if args.only == "rls":
        return _report_rls(args)
    if args.only == "nlos":
        return _report_nlos(args)
    base = SmootherConfig(height_m=HEIGHT_M, motion=args.motion, lag_s=args.lag_s, covariance=False)
    with_cov = SmootherConfig(height_m=HEIGHT_M, motion=args.motion, lag_s=args.lag_s, covariance=True)
    out = _started(f"3 anchors x 10 Hz, 2-D, {args.motion}, Huber, repeats {args.repeats}")
    out["rls"] = bench_rls(args.walk_min, args.repeats)
    out["batch"] = bench_batch(args.walk_min, args.repeats, with_cov, rls_repeats=args.repeats)
    out["fixed_lag"] = bench_fixed_lag(args.walk_min, args.repeats, with_cov)
    scaling = [out["batch"] if (m == args.walk_min) else bench_batch(m, args.repeats, base) for m in args.lengths]
    out["scaling"] = scaling
    out["nlos"] = bench_nlos(args.walk_min, args.repeats, base)
    if len(scaling) >= 2:
        x = np.log([s["minutes"] for s in scaling])
        y = np.log([s["batch_s"] for s in scaling])
        out["scaling_exponent"] = float(np.polyfit(x, y, 1)[0])
    return _report(out, _all_targets, args.json, _print_all)


def _all_targets(out: dict) -> dict:
    return {
        "batch_within_1s": out["batch"]["batch_s"] <= 1.0,
        "fixed_lag_p99_le_5ms": out["fixed_lag"]["p99_ms"] <= 5.0,
        "fixed_lag_cpu_p99_le_5ms": out["fixed_lag"]["cpu_p99_ms"] <= 5.0,
        **_rls_targets(out["rls"]),
        **_nlos_targets(out["nlos"]),
    }


def _print_all(out: dict) -> None:
    b, f, scaling = out["batch"], out["fixed_lag"], out["scaling"]
    _print_rls(out["rls"])
    runs = ", ".join(f"{x:.3f}" for x in b["batch_runs_s"])
    print(f"batch {b['minutes']:g} min ({b['epochs']} epochs, {b['ranges']} ranges): {b['batch_s']:.3f} s "
          f"(build {b['build_s']:.3f} + solve {b['solve_s']:.3f}, {b['iterations']} iterations; runs {runs}) "
          f"[target <= 1 s]; marginals {b['covariance_s']:.3f} s; RMSE {b['rmse_m']:.4f} m")
    print(f"  baseline RLS pass on the same walk {b['rls_init_s']:.3f} s (RMSE {b['rls_rmse_m']:.4f} m): "
          f"batch / RLS = {b['batch_over_rls']:.2f}")
    runs = ", ".join(f"{x:.2f}" for x in f["p99_runs_ms"])
    print(f"fixed-lag {f['minutes']:g} min, lag {f['lag_s']:g} s, {f['updates']} updates: wall p50 {f['p50_ms']:.2f} "
          f"ms, p99 {f['p99_ms']:.2f} ms (runs {runs}) [target <= 5 ms], max {f['max_ms']:.2f} ms; "
          f"CPU p50 {f['cpu_p50_ms']:.2f} ms, p99 {f['cpu_p99_ms']:.2f} ms; RMSE {f['rmse_m']:.4f} m")
    print(f"  baseline RLS on the same walk {f['rls_per_epoch_ms']:.3f} ms per epoch (RMSE {f['rls_rmse_m']:.4f} m): "
          f"fixed-lag mean update / RLS = {f['mean_over_rls']:.2f}")
    print("walk min   epochs   batch s   s per min   per-min vs first   RLS s   batch / RLS")
    first = scaling[0]["batch_s"] / scaling[0]["minutes"]
    for s in scaling:
        per = s["batch_s"] / s["minutes"]
        print(f"{s['minutes']:8g} {s['epochs']:8d} {s['batch_s']:9.3f} {per:11.4f} {per / first:18.2f} "
              f"{s['rls_init_s']:7.3f} {s['batch_over_rls']:13.2f}")
    if "scaling_exponent" in out:
        e = out["scaling_exponent"]
        print(f"log-log slope {e:.3f} (1 = linear){'' if math.isfinite(e) else ' (n/a)'}")
    _print_nlos(out["nlos"])


def _rls_targets(r: dict) -> dict:
    return {"rls_le_0_1s": r["rls_s"] <= 0.1, "rls_ge_10x_filterpy": r["speedup_vs_filterpy"] >= 10.0}


def _print_rls(r: dict) -> None:
    runs = ", ".join(f"{x:.4f}" for x in r["rls_runs_s"])
    ref = ", ".join(f"{x:.3f}" for x in r["filterpy_runs_s"])
    print(f"RLS {r['minutes']:g} min ({r['ranges']} ranges): {r['rls_s']:.4f} s ({r['us_per_range']:.2f} us per "
          f"range; runs {runs}) [target <= 0.1 s]; filterpy {r['filterpy_s']:.3f} s (runs {ref}); "
          f"speed-up {r['speedup_vs_filterpy']:.1f} x [target >= 10 x]; max |diff| {r['max_abs_diff_m']:.1e} m, "
          f"same rejections: {r['same_rejections']}")
    print(f"  CPU time of this process: RLS {r['rls_cpu_s']:.4f} s, filterpy {r['filterpy_cpu_s']:.3f} s, "
          f"{r['speedup_vs_filterpy_cpu']:.1f} x")


def _report_rls(args: argparse.Namespace) -> int:
    out = _started(f"3 anchors x 10 Hz, 2-D, repeats {args.repeats}")
    out["rls"] = bench_rls(args.walk_min, args.repeats)
    return _report(out, lambda o: _rls_targets(o["rls"]), args.json, lambda o: _print_rls(o["rls"]))


if __name__ == "__main__":
    sys.exit(main())
