"""`make demo`: the whole stack in simulation drives the robot to a goal, with the learned model.

Starts the sim profile's services (each its own process), prints the operator UI's address,
runs one mission on a `mixed` world, and writes the outcome, a trajectory plot and screenshots of the
operator page (desktop, tablet, phone) to out/demo/.
"""
from __future__ import annotations

import argparse
import json
import os
import secrets
import sys
import time
from pathlib import Path

from common.cli_options import client_settings
from common.keys import Keys
from common.session import open_session
from deploy.launcher import Launcher, interrupt_on_signals
from deploy.mission import plot_missions, run_mission, wait_for_services
from deploy.ui_shots import operator_screenshots


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.demo")
    parser.add_argument("--scenario", default="mixed")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--model", default="default", help="perception model: default (shipped TravNet), geometric, blind")
    parser.add_argument("--time-limit", type=float, default=240.0, help="sim seconds")
    parser.add_argument("--out", default="out/demo")
    parser.add_argument("--rtf", type=float, default=1.0,
                        help="sim real-time factor (real time: on 2 cores beside the sim, TravNet makes ~3 maps/s "
                             "and the robot slows where its map runs late; 0.5 gives it twice the CPU per sim second)")
    args = parser.parse_args(argv)
    interrupt_on_signals()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    token = os.environ.get("WAYFAST_GATEWAY_TOKEN") or secrets.token_urlsafe(16)
    log = open(out / "services.log", "w")
    launcher = Launcher("sim", overrides=[f"sim.realtime_factor={args.rtf}"], log_dir=out / "logs", console=log,
                        env={"WAYFAST_GATEWAY_TOKEN": token})
    launcher.start()
    settings = client_settings(argparse.Namespace(profile="sim", connect=None, robot=None))
    session = open_session(settings.zenoh)
    keys = Keys(settings.robot)
    try:
        print("starting services (logs in", out / "services.log", ") ...", flush=True)
        services = [c.name for c in launcher.children if c.name != "router"]
        deadline = time.monotonic() + 180
        missing = services
        while missing and time.monotonic() < deadline:
            launcher.poll()
            missing = wait_for_services(session, keys, services, timeout=2.0)
        if missing:
            print(f"services did not come up: {missing}; see {out / 'services.log'}", file=sys.stderr)
            return 1
        print(f"operator UI: http://127.0.0.1:8080/?token={token}", flush=True)
        result = run_mission(session, keys, args.scenario, args.seed, args.model, time_limit_s=args.time_limit)
        plot_missions([result], out / "trajectory.png",
                      f"{args.scenario} seed {args.seed}: {result.outcome} in {result.time_s:.0f} s")
        (out / "result.json").write_text(json.dumps(result.summary(), indent=2, default=float))
        print(f"\noutcome: {result.outcome}  ({'success' if result.success else 'no success'})")
        print(f"time {result.time_s:.1f} s, path {result.path_length_m:.1f} m for {result.straight_m:.1f} m "
              f"straight, final distance {result.final_distance_m:.2f} m, collisions {result.collisions}")
        print(f"trajectory plot: {out / 'trajectory.png'}; figures: {out / 'result.json'}")
        shots = operator_screenshots(f"http://127.0.0.1:8080/?token={token}", out)
        if shots:
            print("operator page:", ", ".join(str(p) for p in shots))
        return 0 if result.success else 2
    finally:
        session.close()
        launcher.stop()
        log.close()


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        sys.exit(130)  # the stack is already stopped (main's finally)
