"""`wayfast dataset build`: recordings -> labeled frames on disk, with a manifest and a preview.

Layout of a dataset folder:
    manifest.json       settings, per-frame entries (recording, stamp, pose, camera, label stats), totals
    frames/<id>.png     RGB image
    frames/<id>.npz     depth (uint16, millimetres), mu and nu (float16), mask (bool)
    preview.png         labels over images for a person to check
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Optional

import cv2
import numpy as np
from tqdm import tqdm

from common.geometry import PinholeCamera, nearest_pixels
from common.messages import CameraInfo, RgbdFrame, State
from services.learner import recording
from services.learner.labels import FrameLabel, Track, camera_of, label_frame, split_tracks
from services.learner.settings import DatasetSettings

MANIFEST = "manifest.json"
FORMAT = "wayfast.dataset"
FORMAT_VERSION = 1


def track_for(frame_log_ns: int, stamp: float, tracks: list[Track]) -> Optional[Track]:
    """The track a frame belongs to: spans its stamp and is nearest in log time (stamps repeat across resets)."""
    spanning = [t for t in tracks if t.start <= stamp <= t.end]
    if not spanning:
        return None
    return min(spanning, key=lambda t: 0 if t.log_start_ns <= frame_log_ns <= t.log_end_ns
               else min(abs(frame_log_ns - t.log_start_ns), abs(frame_log_ns - t.log_end_ns)))


def select_frames(frames: list[tuple[int, RgbdFrame]], tracks: list[Track], fps: float):
    """Frames thinned to `fps` per track (by stamp), each with its track."""
    period = 1.0 / fps
    last: dict[int, float] = {}
    for log_ns, frame in frames:
        track = track_for(log_ns, frame.stamp, tracks)
        if track is None:
            continue
        key = id(track)
        if key in last and frame.stamp - last[key] < period - 1e-6:
            continue
        last[key] = frame.stamp
        yield frame, track


@dataclass
class Record:
    frame: RgbdFrame
    label: FrameLabel


def write_frame(folder: Path, frame_id: str, frame: RgbdFrame, label: FrameLabel) -> None:
    cv2.imwrite(str(folder / f"{frame_id}.png"), cv2.cvtColor(np.asarray(frame.rgb), cv2.COLOR_RGB2BGR))
    np.savez_compressed(folder / f"{frame_id}.npz", depth=np.asarray(frame.depth, np.uint16),
                        mu=label.mu.astype(np.float16), nu=label.nu.astype(np.float16), mask=label.mask,
                        depth_scale=np.float64(frame.depth_scale))


def frame_entry(frame_id: str, recording_name: str, frame: RgbdFrame, label: FrameLabel) -> dict:
    """A frame's line in the manifest: where it came from, its pose and camera, its label's statistics."""
    return {"id": frame_id, "recording": recording_name, "stamp": frame.stamp, "pose": label.pose,
            "camera": frame.camera.model_dump(), "T_base_camera": np.asarray(frame.T_base_camera).round(6).tolist(),
            **label.stats()}


def manifest_of(entries: list[dict], settings: DatasetSettings) -> dict:
    histogram = np.sum([e["mu_histogram"] for e in entries], axis=0).tolist() if entries else []
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "settings": settings.model_dump(),
            "recordings": sorted({e["recording"] for e in entries}), "frames": entries,
            "mu_histogram": histogram, "labeled_pixels": int(sum(e["labeled_pixels"] for e in entries))}


def read_frame(folder: str | os.PathLike, frame_id: str) -> dict[str, np.ndarray]:
    """rgb uint8 [H, W, 3], depth_m float32, mu, nu float32, mask bool."""
    folder = Path(folder)
    bgr = cv2.imread(str(folder / "frames" / f"{frame_id}.png"), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(folder / "frames" / f"{frame_id}.png")
    with np.load(folder / "frames" / f"{frame_id}.npz") as z:
        depth_m = z["depth"].astype(np.float32) * float(z["depth_scale"])
        return {"rgb": cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), "depth_m": depth_m, "mu": z["mu"].astype(np.float32),
                "nu": z["nu"].astype(np.float32), "mask": z["mask"].astype(bool)}


def frame_camera(entry: dict) -> tuple[PinholeCamera, np.ndarray]:
    """(camera, T_base_camera) of a manifest entry."""
    return camera_of(CameraInfo(**entry["camera"])), np.asarray(entry["T_base_camera"], np.float64)


def resize_sample(sample: dict, width: int, height: int) -> dict:
    h, w = sample["mask"].shape
    if (w, h) == (width, height):
        return sample
    pick = np.ix_(*nearest_pixels(h, w, height, width))
    interp = cv2.INTER_AREA if w > width else cv2.INTER_LINEAR
    return {"rgb": cv2.resize(sample["rgb"], (width, height), interpolation=interp),
            **{k: sample[k][pick] for k in ("depth_m", "mu", "nu", "mask")}}


def sample(source: str | os.PathLike, out: str | os.PathLike, frames: int, width: int, height: int) -> dict:
    """A small dataset from a large one: `frames` frames spread evenly over its entries (so over its
    recordings and their ground), stored at width x height (training's resize: area-averaged colour,
    nearest depth and labels). The online learner mixes such a sample of a model's training data into
    every batch, so that learning new ground does not unlearn the old (the shipped one is
    common/traversability/weights/travnet_default.replay)."""
    src, out = Path(source), Path(out)
    manifest = load_manifest(src)
    entries = manifest["frames"]
    if not entries:
        raise ValueError(f"{src}: no frames to sample")
    picked = [entries[int(i)] for i in np.unique(np.linspace(0, len(entries) - 1, min(frames, len(entries))).round())]
    (out / "frames").mkdir(parents=True, exist_ok=True)
    kept = []
    for e in picked:
        s = resize_sample(read_frame(src, e["id"]), width, height)
        cv2.imwrite(str(out / "frames" / f"{e['id']}.png"), cv2.cvtColor(s["rgb"], cv2.COLOR_RGB2BGR))
        np.savez_compressed(out / "frames" / f"{e['id']}.npz", depth=np.round(s["depth_m"] * 1000).astype(np.uint16),
                            mu=s["mu"].astype(np.float16), nu=s["nu"].astype(np.float16), mask=s["mask"],
                            depth_scale=np.float64(1e-3))
        values = s["mu"][s["mask"]]
        camera = CameraInfo(**e["camera"]).scaled(width, height).model_dump()
        kept.append({**e, "camera": camera, "labeled_pixels": int(values.size),
                     "mu_histogram": [int(v) for v in np.histogram(values, bins=5, range=(0.0, 1.0))[0]]})
    result = {**manifest, "frames": kept, "recordings": sorted({e["recording"] for e in kept}),
              "mu_histogram": np.sum([e["mu_histogram"] for e in kept], axis=0).tolist(),
              "labeled_pixels": int(sum(e["labeled_pixels"] for e in kept)),
              "sampled_from": {"dataset": str(src), "frames": len(entries), "size": [width, height]}}
    (out / MANIFEST).write_text(json.dumps(result))
    return result


def load_manifest(folder: str | os.PathLike) -> dict:
    path = Path(folder) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a dataset manifest ({exc})") from exc
    if manifest.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} manifest")
    return manifest


Loader = Callable[[Path], tuple[list[tuple[int, RgbdFrame]], list[tuple[int, State]]]]


def build(paths: Iterable[str | os.PathLike], out: str | os.PathLike,
          settings: DatasetSettings = DatasetSettings(), progress: bool = True, append: bool = False,
          load: Loader = recording.load) -> dict:
    """Label every recording into `out`; returns the manifest (also written as out/manifest.json).

    append: add to the dataset already in `out` (built with the same settings); recordings it holds
    are not labeled again. A recording that cannot be read is left out and named in `unreadable`.
    load: (frames, states) of one recording, as recording.load gives them (RecordingError when it cannot);
    other sources (ROS bags, deploy/bags.py) reach the same labeling through it."""
    out = Path(out)
    frames_dir = out / "frames"
    entries, skipped, unreadable, first_index = [], {"no_pose_or_future": 0, "too_few_labels": 0}, {}, 0
    paths = [Path(p) for p in paths]
    if append and (out / MANIFEST).exists():
        old = load_manifest(out)
        # read through the settings class: a dataset built before a setting existed had its default
        if DatasetSettings.model_validate(old["settings"]).model_dump() != settings.model_dump():
            raise ValueError(f"{out} was built with other settings ({old['settings']}); build a new dataset")
        entries, unreadable = old["frames"], old.get("unreadable", {})
        skipped = {k: skipped[k] + old["skipped"].get(k, 0) for k in skipped}
        first_index = 1 + max((int(e["id"].split("_")[0]) for e in entries), default=-1)
        paths = [p for p in paths if p.stem not in set(old["recordings"])]
    frames_dir.mkdir(parents=True, exist_ok=True)
    previews: list[tuple[str, RgbdFrame, FrameLabel]] = []
    for index, path in enumerate(tqdm(paths, desc="recordings", unit="file", disable=not progress), first_index):
        try:
            frames, states = load(path)
        except recording.RecordingError as exc:
            unreadable[path.stem] = str(exc)
            tqdm.write(f"left out: {exc}")
            continue
        tracks = split_tracks(states, settings.labels.max_jump_m)
        chosen = list(select_frames(frames, tracks, settings.fps))
        for n, (frame, track) in enumerate(tqdm(chosen, desc=path.name, unit="frame", leave=False,
                                                disable=not progress)):
            label = label_frame(frame, track, settings.labels)
            if label is None:
                skipped["no_pose_or_future"] += 1
                continue
            stats = label.stats()
            if stats["labeled_pixels"] < settings.min_labeled_pixels:
                skipped["too_few_labels"] += 1
                continue
            frame_id = f"{index:03d}_{n:05d}"
            write_frame(frames_dir, frame_id, frame, label)
            entries.append(frame_entry(frame_id, path.stem, frame, label))
            if len(previews) < settings.preview_frames and n % 3 == 0:
                previews.append((frame_id, frame, label))
    manifest = manifest_of(entries, settings) | {"skipped": skipped, "unreadable": unreadable}
    tmp = out / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, out / MANIFEST)
    if previews:
        write_preview(previews, out / "preview.png")
    return manifest


def overlay(rgb: np.ndarray, mu: np.ndarray, mask: np.ndarray, alpha: float = 0.6) -> np.ndarray:
    """RGB with labeled pixels tinted red (mu 0) .. green (mu 1)."""
    color = np.stack([255 * (1 - mu), 255 * mu, np.zeros_like(mu)], -1)
    out = rgb.astype(np.float32)
    out[mask] = (1 - alpha) * out[mask] + alpha * color[mask]
    return out.astype(np.uint8)


def write_preview(items: list[tuple[str, RgbdFrame, FrameLabel]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(3, len(items))
    rows = (len(items) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 2.6 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, (frame_id, frame, label) in zip(axes.flat, items):
        ax.imshow(overlay(np.asarray(frame.rgb), label.mu, label.mask))
        s = label.stats()
        ax.set_title(f"{frame_id}  {s['labeled_pixels']} px  mean mu {s['mu_mean']:.2f}", fontsize=8)
    fig.suptitle("labels (red mu=0 .. green mu=1) over camera frames", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
