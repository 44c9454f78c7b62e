"""`wayfast controller ...`, `wayfast bench mppi` and `wayfast bench traps`."""
from __future__ import annotations


def register(commands, benches) -> None:
    bench = benches.add_parser("mppi", help="ms per MPPI iteration (K = 1024/4096/16384) and pytorch_mppi on the same problem")
    bench.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    bench.add_argument("--iterations", type=int, default=20, help="timed iterations per configuration")
    bench.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    bench.add_argument("--png", metavar="PATH", help="also plot the plan and rollouts over the bench map")
    bench.set_defaults(func=_bench)

    traps = benches.add_parser("traps", help="closed-loop missions on grid worlds built round MPPI's local minima, "
                                              "against the controller without its escapes")
    traps.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    traps.add_argument("--worlds", type=int, default=4, help="seeded worlds per situation")
    traps.add_argument("--samples", type=int, default=2048, help="MPPI samples K")
    traps.add_argument("--threads", type=int, default=1, help="the optimizer's CPU threads")
    traps.add_argument("--png", metavar="PATH", help="also plot every world and both controllers' paths")
    traps.add_argument("--ablate", action="store_true", help="also run the controller less one escape at a time")
    traps.set_defaults(func=_bench_traps)

    run = commands.add_parser("controller", help="run the controller service (same as python -m services.controller)")
    run.add_argument("--profile", default=None)
    run.add_argument("overrides", nargs="*", help="setting overrides, field=value")
    run.set_defaults(func=_run)


def _bench(args) -> int:
    from services.controller.bench import run

    run(args.json, args.iterations, args.threads, args.png)
    return 0


def _bench_traps(args) -> int:
    from services.controller.traps import run

    run(args.json, args.worlds, args.samples, args.threads, args.png, args.ablate)
    return 0


def _run(args) -> int:
    from common.node import service_main
    from services.controller.node import build
    from services.controller.settings import ControllerSettings

    argv = (["--profile", args.profile] if args.profile else []) + list(args.overrides)
    service_main("controller", ControllerSettings, build, argv)
    return 0
