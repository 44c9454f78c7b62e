"""`python -m services.sim [--profile sim] [field=value ...]`: the simulated robot and its world."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

from common.memory import steady_heap  # noqa: E402

steady_heap()  # before any thread: one world after another, hundreds of camera frames a minute

from common.node import service_main  # noqa: E402
from services.sim.node import build  # noqa: E402
from services.sim.settings import SimSettings  # noqa: E402

if __name__ == "__main__":
    service_main("sim", SimSettings, build)
