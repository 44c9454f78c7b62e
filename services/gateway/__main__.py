"""python -m services.gateway [--profile P] [field=value ...]: the operator web UI and recorder."""
from common.node import service_main
from services.gateway.node import build
from services.gateway.settings import GatewaySettings


def main(argv=None) -> None:
    service_main("gateway", GatewaySettings, build, argv)


if __name__ == "__main__":
    main()
