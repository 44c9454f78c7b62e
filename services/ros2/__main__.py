from common.node import service_main
from services.ros2.node import build
from services.ros2.settings import Ros2Settings

if __name__ == "__main__":
    service_main("ros2", Ros2Settings, build)
