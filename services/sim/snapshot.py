"""PNG pictures of a world: the top-down class map and truth traversability, and the robot's camera."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from services.sim.model import APPEARANCE
from services.sim.terrain import CLASS_NAMES, NO_CLASS, RELIEF_STEP
from services.sim.world import SimWorld

ROBOT_COLOUR = (0.85, 0.35, 0.1)


def class_colours() -> np.ndarray:
    """RGB float [len(CLASS_NAMES) + 1, 3]; the last row is NO_CLASS (sky)."""
    table = np.zeros((256, 3))
    for i, name in enumerate(CLASS_NAMES):
        table[i] = APPEARANCE[name][0] if name in APPEARANCE else ROBOT_COLOUR
    table[NO_CLASS] = (0.6, 0.75, 0.95)
    return table


def write_snapshot(world: SimWorld, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    out_dir.mkdir(parents=True, exist_ok=True)
    sc = world.scenario
    colours = class_colours()
    grid = sc.class_grid(0.1)
    extent = (sc.origin, -sc.origin, sc.origin, -sc.origin)
    pose = world.pose()
    written = []

    fig, axes = plt.subplots(1, 2, figsize=(15, 7.5))
    axes[0].imshow(colours[grid], origin="lower", extent=extent, interpolation="nearest")
    axes[0].set_title(f"{sc.name} seed {sc.seed}: terrain classes")
    present = sorted(set(np.unique(grid)))
    axes[0].legend(handles=[Patch(color=colours[i], label=CLASS_NAMES[i]) for i in present], loc="upper left",
                   fontsize=8, framealpha=0.8)
    mu = axes[1].imshow(world.truth_map().mu, origin="lower", extent=extent, vmin=0, vmax=1, cmap="RdYlGn",
                        interpolation="nearest")
    fig.colorbar(mu, ax=axes[1], fraction=0.046, label="true traversability mu")
    axes[1].set_title("truth traversability (oracle)")
    if sc.heights is not None:  # relief: contours every 0.1 m on both panels
        corners = sc.origin + np.arange(sc.heights.shape[0]) * RELIEF_STEP
        levels = np.arange(np.floor(sc.heights.min() * 10), np.ceil(sc.heights.max() * 10) + 1) / 10
        for ax in axes:
            ax.contour(corners, corners, sc.heights, levels=levels, colors="black", linewidths=0.4, alpha=0.45)
        axes[0].set_title(f"{sc.name} seed {sc.seed}: terrain classes, height contours every 0.1 m")
    for ax in axes:
        ax.plot(*sc.start[:2], "o", color="white", mec="black", ms=9, label="start")
        if world.episode.goal:
            ax.plot(*world.episode.goal, "*", color="yellow", mec="black", ms=16, label="goal")
        ax.arrow(pose.x, pose.y, 1.5 * math.cos(pose.yaw), 1.5 * math.sin(pose.yaw), width=0.25, color="black")
        ax.set_xlabel("x east (m)")
        ax.set_ylabel("y north (m)")
    fig.tight_layout()
    path = out_dir / "topdown.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    written.append(path)

    import cv2

    frame = world.rgbd()
    path = out_dir / "camera_rgb.png"
    cv2.imwrite(str(path), frame.rgb[:, :, ::-1])
    written.append(path)
    depth_m = frame.depth.astype(np.float32) * frame.depth_scale
    coloured = plt.get_cmap("turbo")(np.clip(depth_m / world.settings.camera.max_depth, 0, 1))[..., :3]
    coloured[frame.depth == 0] = 0.0  # no return
    path = out_dir / "camera_depth.png"
    plt.imsave(path, coloured)
    written.append(path)
    path = out_dir / "camera_depth_mm.png"  # 16-bit, millimetres, as on the wire
    cv2.imwrite(str(path), frame.depth)
    written.append(path)
    path = out_dir / "camera_classes.png"
    plt.imsave(path, colours[world.render_classes()])
    written.append(path)
    return written
