"""The one colour scale for mu on every view an operator sees: the camera overlay, the top-down map,
the trail and the legend beside them.

OpenCV's plasma (matplotlib's): perceptually uniform, readable with the common colour-vision
deficiencies, and without green, so an overlay on grass reads as well as one on snow or mud. mu 0
(stuck) is deep blue, mu 1 (free) yellow.
"""
from __future__ import annotations

import cv2
import numpy as np


def mu_rgb(mu: np.ndarray) -> np.ndarray:
    """mu in [0, 1] (NaN as 0) of any shape -> uint8 RGB of that shape plus a last axis of 3."""
    m = np.asarray(mu, np.float32)
    levels = np.round(255 * np.clip(np.nan_to_num(m, nan=0.0), 0.0, 1.0)).astype(np.uint8)
    bgr = cv2.applyColorMap(levels.reshape(-1, 1), cv2.COLORMAP_PLASMA)
    return bgr[:, 0, ::-1].reshape(m.shape + (3,))


def mu_stops(n: int = 11) -> list[str]:
    """The scale at n evenly spaced mu as CSS colours, for the page's legend and trail."""
    return ["#%02x%02x%02x" % tuple(int(c) for c in rgb) for rgb in mu_rgb(np.linspace(0.0, 1.0, n))]
