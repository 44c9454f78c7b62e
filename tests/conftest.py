import os
import random
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("WAYFAST_SHARED", ROOT.parent / "shared"))


@pytest.fixture(autouse=True)
def _seed_everything():
    random.seed(0)
    np.random.seed(0)
    try:
        import torch

        torch.manual_seed(0)
    except ImportError:
        pass


@pytest.fixture
def shared_dir() -> Path:
    assert SHARED.is_dir(), f"shared data not found at {SHARED} (set WAYFAST_SHARED)"
    return SHARED


@pytest.fixture
def python() -> str:
    return sys.executable
