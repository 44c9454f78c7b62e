"""A Zenoh router process: the rendezvous that a profile's services connect to (no multicast)."""
from __future__ import annotations

import logging

from common.config import ServiceSettings
from common.node import service_main


class Router:
    def __init__(self, node):
        node.log.info("zenoh %s listening on %s", node.settings.zenoh.mode, node.settings.zenoh.listen)


def main(argv=None) -> None:
    service_main("router", ServiceSettings, Router, argv)


if __name__ == "__main__":
    logging.getLogger("zenoh").setLevel(logging.WARNING)
    main()
