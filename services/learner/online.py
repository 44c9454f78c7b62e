"""Learning while driving, the part that knows nothing of Zenoh: frames labelled as soon as the robot
has driven what they see, and a bounded buffer of them on disk.

A frame taken at t is labelled once the estimator's states reach t + horizon_s, or its track ends (a
reset, or the input ends), by labels.label_frame on the track so far: the same projection, footprint
and stop rules as `wayfast dataset build`, on the same frames (thinned to `fps` per track as
dataset.select_frames thins them, frames with too few labelled pixels left out), so a recording
labelled here and by `dataset build` gives the same labels. A frame belongs to the track of the
states it arrived among (`dataset build` takes the track nearest in log time: the two differ only
for a frame that arrives between a reset and the first state after it). The track kept is bounded: states older
than what a pending frame still needs are dropped as new ones come.
"""
from __future__ import annotations

import json
import math
import os
import threading
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional

from common.messages import RgbdFrame, State
from services.learner import dataset
from services.learner.labels import FrameLabel, Track, label_frame
from services.learner.settings import DatasetSettings

KEEP_BEFORE_S = 1.0  # states kept before the oldest frame still to label (its pose is interpolated there)


@dataclass
class Labelled:
    frame: RgbdFrame
    label: FrameLabel


class OnlineLabeler:
    """Feed it states and frames as they arrive; it returns the frames it could label."""

    def __init__(self, settings: DatasetSettings = DatasetSettings()):
        self.settings = settings
        self._states: deque[State] = deque()
        self._pending: deque[RgbdFrame] = deque()
        self._last_kept = -math.inf  # stamp of the last frame kept in this track (the fps thinning)
        self.skipped = {"no_pose_or_future": 0, "too_few_labels": 0, "outside_track": 0, "thinned": 0}

    def add_frame(self, frame: RgbdFrame) -> None:
        """Queue a frame. One within 1/fps after the last one taken is dropped now (it would be thinned
        out when labelled), so a 15 Hz camera does not fill memory for horizon_s."""
        last = self._pending[-1].stamp if self._pending else self._last_kept
        if last <= frame.stamp < last + 1.0 / self.settings.fps - 1e-6:
            self.skipped["thinned"] += 1
            return
        self._pending.append(frame)

    def add_state(self, state: State) -> list[Labelled]:
        """Take one estimator state; a clock that goes back or a pose jump ends the track (dataset.split_tracks)."""
        if state.status == "initializing":
            return []
        out: list[Labelled] = []
        if self._states:
            prev = self._states[-1]
            jump = math.hypot(state.pose.x - prev.pose.x, state.pose.y - prev.pose.y)
            if state.stamp <= prev.stamp - 1e-9 or jump > self.settings.labels.max_jump_m:
                out = self.flush()  # the frames that came before this state are the old track's
        self._states.append(state)
        labels = self.settings.labels
        out += self._label(ripe_before=state.stamp - labels.horizon_s - labels.mu_lag_s)
        self._trim()
        return out

    def flush(self) -> list[Labelled]:
        """The track ends: label every pending frame it spans, then start afresh."""
        out = self._label(ripe_before=math.inf)
        self._states.clear()
        self._pending.clear()
        self._last_kept = -math.inf
        return out

    def _label(self, ripe_before: float) -> list[Labelled]:
        out: list[Labelled] = []
        track: Optional[Track] = None
        period = 1.0 / self.settings.fps
        while self._pending and self._pending[0].stamp <= ripe_before:
            frame = self._pending.popleft()
            if not self._states or not (self._states[0].stamp <= frame.stamp <= self._states[-1].stamp):
                self.skipped["outside_track"] += 1
                continue
            if frame.stamp - self._last_kept < period - 1e-6:
                self.skipped["thinned"] += 1
                continue
            self._last_kept = frame.stamp
            track = track or Track.from_states(list(self._states))
            label = label_frame(frame, track, self.settings.labels)
            if label is None:
                self.skipped["no_pose_or_future"] += 1
            elif label.stats()["labeled_pixels"] < self.settings.min_labeled_pixels:
                self.skipped["too_few_labels"] += 1
            else:
                out.append(Labelled(frame, label))
        return out

    def _trim(self) -> None:
        needed = self._pending[0].stamp if self._pending else self._states[-1].stamp
        while len(self._states) > 2 and self._states[1].stamp < needed - KEEP_BEFORE_S:
            self._states.popleft()


class FrameBuffer:
    """Recent labelled frames on disk, in the dataset layout (frames/, manifest.json) so training reads
    it as any dataset. Every `val_every`-th frame is held back for validation. At most `capacity`
    frames in all: the oldest of its split goes when a frame comes over the bound. It reopens what an
    earlier run left (a manifest that cannot be read starts an empty buffer; its frames are removed).
    Thread-safe: a reader that holds `pinned()` keeps the files of frames evicted meanwhile until it lets go."""

    def __init__(self, folder: str | os.PathLike, capacity: int, val_every: int = 5,
                 settings: DatasetSettings = DatasetSettings()):
        if capacity < 2 or val_every < 2:
            raise ValueError("a buffer needs room for 2 frames and val_every >= 2")
        self.folder, self.capacity, self.val_every = Path(folder), capacity, val_every
        self.settings = settings
        self.frames_dir = self.folder / "frames"
        self.frames_dir.mkdir(parents=True, exist_ok=True)
        self.entries: list[dict] = []
        self.added = 0
        self._lock = threading.Lock()
        self._pins = 0
        self._evicted: list[str] = []
        try:
            manifest = dataset.load_manifest(self.folder)
            self.entries, self.added = manifest["frames"], int(manifest.get("added", len(manifest["frames"])))
        except (ValueError, KeyError):
            for stale in self.frames_dir.iterdir():
                stale.unlink()

    @property
    def val_capacity(self) -> int:
        return max(1, self.capacity // self.val_every)

    def split(self, name: str) -> list[dict]:
        with self._lock:
            return [e for e in self.entries if e["split"] == name]

    @contextmanager
    def pinned(self) -> Iterator[list[dict]]:
        """The entries as they are now; their files stay on disk until the block ends."""
        with self._lock:
            self._pins += 1
            entries = list(self.entries)
        try:
            yield entries
        finally:
            with self._lock:
                self._pins -= 1
                if not self._pins:
                    self._remove_evicted()

    def __len__(self) -> int:
        return len(self.entries)

    def add(self, item: Labelled) -> str:
        with self._lock:
            split = "val" if self.added % self.val_every == self.val_every - 1 else "train"
            frame_id = f"{self.added:07d}"
            self.added += 1
        dataset.write_frame(self.frames_dir, frame_id, item.frame, item.label)
        entry = {"split": split, **dataset.frame_entry(frame_id, "online", item.frame, item.label)}
        with self._lock:
            self.entries.append(entry)
            bound = self.val_capacity if split == "val" else self.capacity - self.val_capacity
            same = [e for e in self.entries if e["split"] == split]
            for old in same[:max(0, len(same) - bound)]:
                self.entries.remove(old)
                self._evicted.append(old["id"])
            if not self._pins:
                self._remove_evicted()
            self._write_manifest()
        return frame_id

    def _remove_evicted(self) -> None:
        for frame_id in self._evicted:
            for suffix in (".png", ".npz"):
                (self.frames_dir / f"{frame_id}{suffix}").unlink(missing_ok=True)
        self._evicted.clear()

    def _write_manifest(self) -> None:
        manifest = dataset.manifest_of(self.entries, self.settings) | {"added": self.added}
        tmp = self.folder / (dataset.MANIFEST + ".tmp")
        tmp.write_text(json.dumps(manifest))
        os.replace(tmp, self.folder / dataset.MANIFEST)
