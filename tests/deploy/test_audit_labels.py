"""`wayfast audit-labels`: a dataset's ground labels sorted by the sim world's true class under them;
`wayfast audit-lag`: how far behind the robot the estimator's mu runs."""
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "learner"))
from training_synthetic import Scene, frame, state, straight_run  # noqa: E402

from deploy.cli import main as wayfast  # noqa: E402
from deploy.collect import recording_name, recording_world  # noqa: E402
from deploy.learn import audit_labels, audit_lag  # noqa: E402
from services.learner.labels import Track, label_frame  # noqa: E402
from services.learner.online import FrameBuffer, Labelled  # noqa: E402
from services.learner.recording import RecordingWriter  # noqa: E402
from services.learner.settings import LabelSettings  # noqa: E402
from services.sim.terrain import GROUND_CLASSES, NOMINAL_MU, RELIEF_STEP, Scenario  # noqa: E402


def grass_then_snow() -> Scenario:
    classes = np.zeros((40, 40), np.uint8)  # grass, and snow from x = 2 m on (1 m cells, the world from -20 m)
    classes[:, 22:] = GROUND_CLASSES.index("snow")
    return Scenario("test", 0, 40.0, 1.0, classes)


def test_ground_labels_are_counted_under_the_class_they_fall_on(tmp_path):
    scene = Scene(width=96, height=64)
    track = Track.from_states([state(t, 0.5 * t, 0.9 if 0.5 * t < 2.0 else 0.3) for t in np.arange(0, 12, 0.02)])
    buffer = FrameBuffer(tmp_path / "data", capacity=10)
    for t in (0.5, 1.0, 1.5):
        f = frame(scene, t, 0.5 * t)
        buffer.add(Labelled(f, label_frame(f, track, LabelSettings(mu_lag_s=0.0))))  # the track's mu has no lag
    audit = audit_labels(tmp_path / "data", grass_then_snow())
    assert set(audit) == {"grass", "snow"}
    assert audit["grass"]["mean"] == pytest.approx(0.9, abs=0.05) and audit["snow"]["mean"] == pytest.approx(0.3, abs=0.05)
    labelled = sum(e["labeled_pixels"] for e in buffer.entries)
    assert 0.5 * labelled < sum(a["pixels"] for a in audit.values()) <= labelled
    assert all(sum(a["histogram"]) == a["pixels"] for a in audit.values())


def test_on_relief_ground_is_the_worlds_height_and_frames_of_other_worlds_are_left_out(tmp_path):
    """The same run on a plateau 0.5 m up: its labels are ground there. Frames that collect recorded in
    another world are not sorted by this world's classes."""
    scene = Scene(width=96, height=64)
    up = 0.5
    track = Track.from_states([state(t, 0.5 * t, 0.9 if 0.5 * t < 2.0 else 0.3, z=up) for t in np.arange(0, 12, 0.02)])
    buffer = FrameBuffer(tmp_path / "data", capacity=10)
    for t in (0.5, 1.0, 1.5):
        f = frame(scene, t, 0.5 * t)
        buffer.add(Labelled(f, label_frame(f, track, LabelSettings(mu_lag_s=0.0))))
    world = grass_then_snow()
    plateau = replace(world, heights=np.full((int(world.size / RELIEF_STEP) + 1,) * 2, up))
    audit = audit_labels(tmp_path / "data", plateau)
    assert audit["grass"]["mean"] == pytest.approx(0.9, abs=0.05) and audit["snow"]["mean"] == pytest.approx(0.3, abs=0.05)
    assert audit_labels(tmp_path / "data", world) == {}  # on flat ground at 0 the same points stand 0.5 m up

    manifest = tmp_path / "data" / "manifest.json"
    entries = json.loads(manifest.read_text())
    entries["frames"][0]["recording"] = recording_name("mixed", 7, 0, "errand")
    entries["frames"][1]["recording"] = recording_name(world.name, world.seed, 3, "explore:snow")
    manifest.write_text(json.dumps(entries))
    kept = audit_labels(tmp_path / "data", plateau)
    assert 0 < sum(a["pixels"] for a in kept.values()) < sum(a["pixels"] for a in audit.values())
    assert recording_world(recording_name("uniform:snow", 12, 4, "errand")) == ("uniform:snow", 12)
    assert recording_world("online") is None


def test_the_lag_found_is_the_estimates_own(tmp_path):
    """A run from grass onto snow whose estimate tells each place's traction 0.75 s late."""
    def true_mu(x):
        return NOMINAL_MU["snow"] if x >= 2.0 else NOMINAL_MU["grass"]

    stamps, xs, mus = straight_run(true_mu, duration=14.0)
    estimate = np.interp(stamps - 0.75, stamps, mus)
    with RecordingWriter(tmp_path / "run.mcap") as writer:
        for t, x, mu in zip(stamps, xs, estimate):
            writer.add("state", state(t, x, float(mu)), int(t * 1e9))
    audit = audit_lag([tmp_path / "run.mcap"], grass_then_snow(), [0.0, 0.5, 0.75, 1.0, 1.5])
    assert min(audit, key=lambda lag: audit[lag]["mae"]) == 0.75
    assert audit[0.75]["mae"] < 0.01 < audit[0.0]["mae"]
    assert set(audit[0.75]["by_class"]) == {"grass", "snow"}


def test_audit_lag_says_so_when_it_has_nothing_to_audit(tmp_path, capsys):
    assert wayfast(["audit-lag", str(tmp_path), "--scenario", "drifts", "--seed", "1"]) == 2
    assert "no moving estimator states in 0 recording(s)" in capsys.readouterr().out
