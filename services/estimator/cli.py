"""`wayfast bench estimator [--json PATH]`: NMHE solve times at N = 10, 20, 40 and the accuracy run."""
from __future__ import annotations

import json
from pathlib import Path


def register(commands, benches) -> None:
    bench = benches.add_parser("estimator", help="NMHE solve times (ipopt vs Gauss-Newton) and traction accuracy")
    bench.add_argument("--json", type=Path, default=None, help="write the figures here")
    bench.add_argument("--nodes", type=int, nargs="+", default=[10, 20, 40], help="window sizes to time")
    bench.add_argument("--duration", type=float, default=20.0, help="synthetic drive per window size (s)")
    bench.add_argument("--accuracy", choices=["sim", "synthetic", "none"], default="sim",
                       help="sim: drive the MuJoCo sim (falls back to synthetic if it cannot start)")
    bench.add_argument("--sim-timeout", type=float, default=400.0, help="wall seconds allowed for the sim run")
    bench.add_argument("--noise-seeds", type=int, default=0, metavar="N",
                       help="also replay the sim lanes in one process over N sensor-noise draws (~10 s each)")
    bench.add_argument("--plot", type=Path, default=None, help="PNG of the sim accuracy run (default beside --json)")
    bench.add_argument("--max-slope", type=float, default=None, metavar="DEG",
                       help="the sim worlds' relief (steepest slope, degrees; 0: flat); default: the sim's")
    bench.add_argument("--profile", default=None, help="estimator settings profile")
    bench.add_argument("overrides", nargs="*", help="estimator setting overrides, field=value")
    bench.set_defaults(func=run_bench)


def run_bench(args) -> int:
    import numpy as np
    from tqdm import tqdm

    from services.estimator.bench import SETTLE_LIMIT_S, load_estimator_settings, solve_times, synthetic_accuracy

    settings = load_estimator_settings(args.profile, args.overrides)
    solves = int(args.duration * settings.nmhe.rate_hz) * len(args.nodes)
    results = {}
    with tqdm(total=solves, desc="NMHE windows (gn + ipopt)", unit="win") as bar:
        for n in args.nodes:
            results[n] = solve_times(n, args.duration, settings, progress=bar)
    print("\nNMHE solve time per window (ms), the same windows and warm starts for both solvers;"
          " wall time (CPU time of the solving thread in brackets)")
    print(f"{'N':>4} {'ipopt p50':>16} {'ipopt p99':>16} {'gn p50':>14} {'gn p99':>14} {'speedup p50':>12} {'max |dm|':>9}")
    for n, r in results.items():
        ip50, ip99 = np.percentile(r.ipopt_ms, [50, 99])
        gn50, gn99 = np.percentile(r.gn_ms, [50, 99])
        ic50, ic99 = np.percentile(r.ipopt_cpu_ms, [50, 99])
        gc50, gc99 = np.percentile(r.gn_cpu_ms, [50, 99])
        print(f"{n:>4} {ip50:7.2f} ({ic50:6.2f}) {ip99:7.2f} ({ic99:6.2f}) {gn50:6.2f} ({gc50:5.2f}) "
              f"{gn99:6.2f} ({gc99:5.2f}) {ip50 / gn50:11.1f}x {r.max_m_diff:9.1e}")
    figures = {
        "solve_ms": {str(n): {"p50": float(np.percentile(r.gn_ms, 50)), "p99": float(np.percentile(r.gn_ms, 99))}
                     for n, r in results.items()},
        "solve_ms_ipopt": {str(n): {"p50": float(np.percentile(r.ipopt_ms, 50)),
                                    "p99": float(np.percentile(r.ipopt_ms, 99))} for n, r in results.items()},
        "solve_cpu_ms": {str(n): {"p50": float(np.percentile(r.gn_cpu_ms, 50)),
                                  "p99": float(np.percentile(r.gn_cpu_ms, 99))} for n, r in results.items()},
        "solver": settings.nmhe.solver,
        "gn_vs_ipopt_max_param_diff": max(r.max_m_diff for r in results.values()),
        "gn_vs_ipopt_max_position_diff_m": max(r.max_state_diff for r in results.values()),
    }
    accuracy = None
    if args.accuracy == "sim":
        from services.estimator.sim_accuracy import SimUnavailable, sim_accuracy

        plot = args.plot or (args.json.with_suffix(".png") if args.json else None)
        try:
            accuracy = sim_accuracy(settings, timeout_s=args.sim_timeout, plot=plot, max_slope_deg=args.max_slope)
        except SimUnavailable as exc:
            print(f"\nsim accuracy run not possible ({exc}); using the synthetic model data instead")
    if args.accuracy == "synthetic" or (args.accuracy == "sim" and accuracy is None):
        accuracy = synthetic_accuracy(settings)
    if accuracy is not None:
        figures.update(accuracy)
        print(f"\naccuracy ({accuracy['source']}):")
        for key in ("mu_abs_err_p50", "mu_abs_err_p90", "settle_s", "settle_s_each", "settle_s_strict", "dtheta_abs_err",
                    "dtheta_abs_err_max", "pos_rmse_m", "gnss_sigma"):
            if key in accuracy:
                print(f"  {key:20s} {accuracy[key]}")
        print("  targets: mu_abs_err_p50 <= 0.1, settle_s <= 1.5, dtheta_abs_err <= 0.05, pos_rmse <= 1.5 gnss_sigma")
    if args.noise_seeds > 0:
        from deploy.estimator_replay import DEFAULT_LANES, replay_accuracy

        with tqdm(total=args.noise_seeds * len(DEFAULT_LANES), desc="sim replay lanes", unit="lane") as bar:
            replay = replay_accuracy(settings, range(args.noise_seeds), progress=lambda: bar.update(1),
                                     max_slope_deg=args.max_slope)
        figures["replay"] = replay
        print("\nsim replay, one process, per sensor-noise seed:")
        print(f"{'seed':>5} {'mu p50':>7} {'settle s':>9} {'strict s':>9} {'dtheta max':>11}  settle per patch")
        for f in replay["per_seed"]:
            print(f"{f['noise_seed']:>5} {f['mu_abs_err_p50']:7.3f} {f['settle_s']:9.2f} {f['settle_s_strict']:9.2f} "
                  f"{f['dtheta_abs_err_max']:11.3f}  {f['settle_s_each']}")
        print(f"  settle median {replay['settle_s_median']:.2f} s, max {replay['settle_s_max']:.2f} s; "
              f"{replay['seeds_settled_in_time']} of {args.noise_seeds} seeds within {SETTLE_LIMIT_S} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(figures, indent=2))
        print(f"wrote {args.json}")
    return 0
