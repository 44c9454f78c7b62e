"""PNG views of traversability maps (matplotlib, Agg): camera image, mu, and the two blended."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def save_map_png(path: str | Path, mu: np.ndarray, rgb: Optional[np.ndarray] = None, title: str = "") -> Path:
    """mu [H, W] in [0, 1] (red 0 = not traversable, green 1), beside and over the RGB image when given."""
    panels = 1 if rgb is None else 3
    fig, axes = plt.subplots(1, panels, figsize=(4.0 * panels + 1.0, 2.8), squeeze=False, layout="constrained")
    axes = axes[0]
    if rgb is not None:
        rgb = cv2.resize(np.asarray(rgb, np.uint8), mu.shape[::-1], interpolation=cv2.INTER_AREA)
        axes[0].imshow(rgb)
        axes[0].set_title("camera")
        colors = plt.get_cmap("RdYlGn")(mu)[..., :3]
        axes[2].imshow((0.5 * rgb / 255.0 + 0.5 * colors).clip(0, 1))
        axes[2].set_title("overlay")
    image = axes[1 if rgb is not None else 0].imshow(mu, cmap="RdYlGn", vmin=0, vmax=1)
    axes[1 if rgb is not None else 0].set_title("mu")
    fig.colorbar(image, ax=axes.tolist(), shrink=0.8)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title)
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
