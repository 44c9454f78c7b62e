"""python -m services.perception [--profile P] [field=value ...]"""
import os

# OpenMP threads that spin while waiting steal the cores the other inference thread needs when
# the CPU is shared (estimator and controller on the same Jetson; other jobs here): measured 2.4 s
# vs 0.8 s per TravNet frame with 2 threads on a loaded 2-core machine. Set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from common.node import service_main  # noqa: E402
from services.perception.node import build  # noqa: E402
from services.perception.settings import PerceptionSettings  # noqa: E402

if __name__ == "__main__":
    service_main("perception", PerceptionSettings, build)
