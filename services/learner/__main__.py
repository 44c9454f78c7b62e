"""python -m services.learner [--profile P] [field=value ...]: the online learner service."""
import os

# Spinning OpenMP threads would take the cores the robot's own services need (services/perception/__main__.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from common.node import service_main  # noqa: E402
from services.learner.node import build  # noqa: E402
from services.learner.settings import LearnerSettings  # noqa: E402

if __name__ == "__main__":
    service_main("learner", LearnerSettings, build)
