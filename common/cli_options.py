"""Options every network-facing CLI command shares: which profile, robot and Zenoh endpoints."""
from __future__ import annotations

import argparse
import os

import zenoh

from common.config import ServiceSettings, load_settings
from common.keys import Keys
from common.session import open_session


def add_network_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profile", default=os.environ.get("WAYFAST_PROFILE", "sim"),
                        help="profile name in deploy/profiles or a YAML path (default: sim)")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help="Zenoh endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable)")
    parser.add_argument("--robot", help="robot name (default: the profile's)")


def client_settings(args: argparse.Namespace, service: str = "client") -> ServiceSettings:
    """Settings for a short-lived client: the profile's robot and endpoints, never a listener."""
    settings = load_settings(ServiceSettings, service, args.profile)
    z = settings.zenoh.model_copy(update={"listen": [], "mode": "peer" if settings.zenoh.mode == "router" else settings.zenoh.mode})
    if args.connect:
        z.connect = list(args.connect)
    update = {"zenoh": z}
    if args.robot:
        update["robot"] = args.robot
    return settings.model_copy(update=update)


def open_client(args: argparse.Namespace) -> tuple[zenoh.Session, Keys, ServiceSettings]:
    settings = client_settings(args)
    return open_session(settings.zenoh), Keys(settings.robot), settings
