"""`wayfast audit-labels`: a dataset's ground labels sorted by the sim world's true class under them."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "learner"))
from training_synthetic import Scene, frame, state  # noqa: E402

from deploy.learn import audit_labels  # noqa: E402
from services.learner.labels import Track, label_frame  # noqa: E402
from services.learner.online import FrameBuffer, Labelled  # noqa: E402
from services.learner.settings import DatasetSettings  # noqa: E402
from services.sim.terrain import GROUND_CLASSES, Scenario  # noqa: E402


def test_ground_labels_are_counted_under_the_class_they_fall_on(tmp_path):
    scene = Scene(width=96, height=64)
    track = Track.from_states([state(t, 0.5 * t, 0.9 if 0.5 * t < 2.0 else 0.3) for t in np.arange(0, 12, 0.02)])
    buffer = FrameBuffer(tmp_path / "data", capacity=10)
    for t in (0.5, 1.0, 1.5):
        f = frame(scene, t, 0.5 * t)
        buffer.add(Labelled(f, label_frame(f, track, DatasetSettings().labels)))
    classes = np.zeros((40, 40), np.uint8)  # grass, and snow from x = 2 m on (1 m cells, the world from -20 m)
    classes[:, 22:] = GROUND_CLASSES.index("snow")
    audit = audit_labels(tmp_path / "data", Scenario("test", 0, 40.0, 1.0, classes))
    assert set(audit) == {"grass", "snow"}
    assert audit["grass"]["mean"] == pytest.approx(0.9, abs=0.05) and audit["snow"]["mean"] == pytest.approx(0.3, abs=0.05)
    labelled = sum(e["labeled_pixels"] for e in buffer.entries)
    assert 0.5 * labelled < sum(a["pixels"] for a in audit.values()) <= labelled
    assert all(sum(a["histogram"]) == a["pixels"] for a in audit.values())
