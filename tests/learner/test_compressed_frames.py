"""Frames made small for the field link (common/compressed_frames.py): what the learner labels from them
agrees with what it labels from the full frames, and what cannot be decoded is refused with a reason."""
import numpy as np
import pytest

from common.codec import decode, encode
from common.compressed_frames import FrameDecodeError, compress, decompress
from common.messages import CompressedRgbd
from services.learner.labels import Track, label_frame
from services.learner.settings import DatasetSettings
from training_synthetic import Box, Scene, frame, state


def test_a_compressed_frame_keeps_its_depth_and_labels_the_same_ground():
    scene = Scene(width=424, height=240, boxes=[Box((3.0, -1.0, 0.0), (3.2, 1.0, 0.6))])
    full = frame(scene, 1.0, 0.5)
    small = decode(encode(compress(full, 212)), CompressedRgbd)  # across the wire
    assert len(small.rgb_jpeg) + len(small.depth_png) < 0.1 * (full.rgb.nbytes + full.depth.nbytes)
    back = decompress(small)
    assert back.rgb.shape == (120, 212, 3) and back.depth.shape == (120, 212) and back.stamp == full.stamp
    assert np.isin(back.depth, full.depth).all()  # nearest: every depth is one the camera returned
    assert np.abs(back.rgb.astype(int) - full.rgb[1::2, 1::2].astype(int)).mean() < 12
    assert back.camera.width == 212 and back.camera.fx == pytest.approx(full.camera.fx / 2)

    track = Track.from_states([state(t, 0.5 * t, 0.4 if t > 4 else 1.0) for t in np.arange(0, 12, 0.02)])
    labels = DatasetSettings().labels
    big, little = label_frame(full, track, labels), label_frame(back, track, labels)
    assert little.mask.sum() == pytest.approx(big.mask.sum() / 4, rel=0.05)  # the same ground, a quarter the pixels
    assert little.mu[little.mask].mean() == pytest.approx(big.mu[big.mask].mean(), abs=0.01)


def test_a_frame_that_cannot_be_decoded_or_does_not_fit_its_camera_is_refused():
    good = compress(frame(Scene(width=96, height=64), 1.0, 0.5), 48)
    with pytest.raises(FrameDecodeError, match="cannot be decoded"):
        decompress(good.model_copy(update={"rgb_jpeg": b"\xff\xd8 not a jpeg"}))
    with pytest.raises(FrameDecodeError, match="do not fit"):
        decompress(good.model_copy(update={"camera": good.camera.model_copy(update={"width": 50})}))
    with pytest.raises(FrameDecodeError, match="do not fit"):
        decompress(good.model_copy(update={"depth_png": good.rgb_jpeg}))  # an 8-bit image where depth goes
