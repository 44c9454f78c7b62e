from common.node import service_main
from services.controller.node import build
from services.controller.settings import ControllerSettings

if __name__ == "__main__":
    service_main("controller", ControllerSettings, build)
