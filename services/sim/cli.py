"""`wayfast sim [--snapshot DIR]` and `wayfast bench sim [--json PATH]`."""
from __future__ import annotations

import json
from pathlib import Path


def _settings(args, extra: dict | None = None):
    from common.config import load_settings
    from services.sim.settings import SimSettings

    overrides = list(args.overrides)
    for field, value in (extra or {}).items():
        if value is not None:
            overrides.append(f"{field}={value}")
    return load_settings(SimSettings, "sim", args.profile, overrides)


def cmd_sim(args) -> int:
    settings = _settings(args, {"scenario": args.scenario, "seed": args.seed})
    if args.snapshot is None:
        from common.node import run_service
        from services.sim.node import build

        run_service("sim", settings, build)
        return 0
    from services.sim.snapshot import write_snapshot
    from services.sim.world import SimWorld

    world = SimWorld(settings.scenario, settings.seed, settings.model_copy(update={"render": True}))
    try:
        for path in write_snapshot(world, Path(args.snapshot)):
            print(path)
    finally:
        world.close()
    return 0


def cmd_bench(args) -> int:
    from services.sim.bench import print_table, run_bench

    result = run_bench(_settings(args, {"scenario": args.scenario}), args.sim_seconds)
    print_table(result)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2))
        print(f"wrote {args.json}")
    return 0


def register(commands, benches) -> None:
    p = commands.add_parser("sim", help="run the simulated robot (sim service), or --snapshot a world to PNGs")
    p.add_argument("--scenario", default=None, help="forest, snowfield, urban, tallgrass, mixed, drifts or uniform:<ground>")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--snapshot", default=None, metavar="DIR", help="write top-down and camera PNGs to DIR and exit")
    p.add_argument("--profile", default=None, help="profile name in deploy/profiles or a YAML path")
    p.add_argument("overrides", nargs="*", help="setting overrides, field=value (e.g. fast=true realtime_factor=0.5)")
    p.set_defaults(func=cmd_sim)

    b = benches.add_parser("sim", help="speed ratio per terrain at 1 m/s and the sim's real-time factor")
    b.add_argument("--json", default=None, metavar="PATH", help="write the figures here")
    b.add_argument("--scenario", default="mixed", help="world of the real-time factor run")
    b.add_argument("--sim-seconds", type=float, default=10.0, help="sim seconds of each real-time factor run")
    b.add_argument("--profile", default=None)
    b.add_argument("overrides", nargs="*", help="setting overrides, field=value")
    b.set_defaults(func=cmd_bench)
