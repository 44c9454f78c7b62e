"""python -m services.gateway [--profile P] [field=value ...]: the operator web UI and recorder."""
from common.memory import steady_heap

steady_heap()  # before any thread: camera frames in, JPEGs and recording chunks out, all day

from common.node import service_main  # noqa: E402
from services.gateway.node import build  # noqa: E402
from services.gateway.settings import GatewaySettings  # noqa: E402


def main(argv=None) -> None:
    service_main("gateway", GatewaySettings, build, argv)


if __name__ == "__main__":
    main()
