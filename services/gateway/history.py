"""What the gateway keeps for every operator's page, bounded: the ground the robot has seen and the trail it drove.

A page that reloads, or a second operator who opens one, is sent all of it, so everyone sees the
same history, not what their browser happened to receive.
"""
from __future__ import annotations

import math
import threading
from collections import OrderedDict
from typing import Optional

import cv2
import numpy as np

from common.colours import mu_rgb
from common.messages import OperatorMap

TileId = tuple[int, int]  # (tile column, tile row) on the world grid of the mosaic's resolution
MAX_EXTENT_M = 1e6  # a map's origin farther than this from the world origin is not a field on Earth


class GroundMosaic:
    """Every OperatorMap so far, pasted on world-fixed square tiles of `tile` cells.

    Cell (col, row) of the world grid is centred at (col * resolution, row * resolution). A newer map
    overwrites the cells it has seen; cells it has not seen keep what an older map said, so the page
    shows all the ground the robot has been over, not only what the controller still remembers. At
    most `max_tiles` tiles are kept, the least recently updated dropped first; a map of another
    resolution starts the mosaic over."""

    def __init__(self, tile: int, max_tiles: int):
        self.tile, self.max_tiles = tile, max_tiles
        self.resolution: Optional[float] = None
        self.tiles: OrderedDict[TileId, np.ndarray] = OrderedDict()

    def clear(self) -> None:
        self.tiles.clear()
        self.resolution = None

    def add(self, levels: np.ndarray, origin_x: float, origin_y: float, resolution: float) -> set[TileId]:
        """Paste one map (uint8 levels, OperatorMap's encoding) in; returns the tiles it changed.
        ValueError for a map no field has (an origin beyond MAX_EXTENT_M), and the mosaic stays."""
        if not (abs(origin_x) <= MAX_EXTENT_M and abs(origin_y) <= MAX_EXTENT_M and resolution >= 1e-3):
            raise ValueError(f"a map at ({origin_x:g}, {origin_y:g}) m with {resolution:g} m cells is no field")
        if self.resolution is None or not math.isclose(resolution, self.resolution, rel_tol=1e-6):
            self.clear()
            self.resolution = resolution
        n = self.tile
        col0, row0 = round(origin_x / resolution), round(origin_y / resolution)
        rows, cols = levels.shape
        changed: set[TileId] = set()
        for ti in range(col0 // n, (col0 + cols - 1) // n + 1):
            for tj in range(row0 // n, (row0 + rows - 1) // n + 1):
                # the overlap in world cells, then in the map's and in the tile's own indices
                c_lo, c_hi = max(col0, ti * n), min(col0 + cols, (ti + 1) * n)
                r_lo, r_hi = max(row0, tj * n), min(row0 + rows, (tj + 1) * n)
                part = levels[r_lo - row0:r_hi - row0, c_lo - col0:c_hi - col0]
                seen = part != OperatorMap.UNSEEN
                if not seen.any():
                    continue
                tile = self.tiles.pop((ti, tj), None)
                if tile is None:
                    tile = np.full((n, n), OperatorMap.UNSEEN, np.uint8)
                window = tile[r_lo - tj * n:r_hi - tj * n, c_lo - ti * n:c_hi - ti * n]
                if np.array_equal(window[seen], part[seen]):
                    self.tiles[(ti, tj)] = tile  # nothing new there, but just seen: kept as recent
                    continue
                window[seen] = part[seen]
                self.tiles[(ti, tj)] = tile
                changed.add((ti, tj))
        while len(self.tiles) > self.max_tiles:
            dropped, _ = self.tiles.popitem(last=False)
            changed.discard(dropped)
        return changed

    def corner(self, key: TileId) -> tuple[float, float]:
        """World (x, y) of the centre of the tile's cell (0, 0)."""
        return key[0] * self.tile * self.resolution, key[1] * self.tile * self.resolution

    def rgba_png(self, key: TileId) -> bytes:
        """The tile in the operator's mu colours, unseen cells transparent; PNG row 0 is the tile's row 0."""
        levels = self.tiles[key]
        seen = levels != OperatorMap.UNSEEN
        rgba = np.zeros(levels.shape + (4,), np.uint8)
        rgba[..., :3] = mu_rgb(levels.astype(np.float32) / OperatorMap.MU_LEVELS)
        rgba[..., 3] = np.where(seen, 255, 0)
        ok, png = cv2.imencode(".png", cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
        if not ok:
            raise RuntimeError("PNG encoding failed")
        return png.tobytes()


class Trail:
    """The path driven as (x, y, mu) points at least `spacing` metres apart, in numbered chunks of
    `chunk` points (only the newest one grows, so a page is sent what changed); beyond `max_points`
    the oldest chunk goes. A chunk starts with the last point of the one before, so that drawn one
    after the other they join up, except after a jump of more than `break_m` between two states (a
    relocalization, a robot carried elsewhere): that chunk starts afresh and the line breaks there.
    Thread-safe: states arrive on Zenoh's threads, pages read on the loop's."""

    def __init__(self, spacing: float, chunk: int, max_points: int, break_m: float = 2.0):
        self.spacing, self.chunk, self.break_m = spacing, chunk, break_m
        self.max_chunks = max(1, math.ceil(max_points / chunk))
        self._chunks: OrderedDict[int, list[list[float]]] = OrderedDict()
        self._next = 0
        self._lock = threading.Lock()
        self._changed: set[int] = set()

    def clear(self) -> None:
        with self._lock:
            self._chunks.clear()
            self._changed.clear()

    def add(self, x: float, y: float, mu: float) -> bool:
        """True when the point was kept (far enough from the last one)."""
        with self._lock:
            last = next(reversed(self._chunks.values()))[-1] if self._chunks else None
            jump = math.inf if last is None else math.hypot(x - last[0], y - last[1])
            if jump < self.spacing:
                return False
            if jump > self.break_m or len(self._chunks[self._next - 1]) >= self.chunk:
                self._chunks[self._next] = [] if jump > self.break_m else [last]
                self._next += 1
                while len(self._chunks) > self.max_chunks:
                    self._chunks.popitem(last=False)
            self._chunks[self._next - 1].append([round(x, 2), round(y, 2), round(mu, 2)])
            self._changed.add(self._next - 1)
            return True

    @property
    def first(self) -> int:
        """The oldest chunk kept (a page drops those before it)."""
        with self._lock:
            return next(iter(self._chunks), self._next)

    def take_changed(self) -> dict[int, list[list[float]]]:
        """The chunks changed since the last call (copies), oldest first."""
        with self._lock:
            out = {k: list(self._chunks[k]) for k in sorted(self._changed) if k in self._chunks}
            self._changed.clear()
            return out

    def chunks(self) -> list[list[list[float]]]:
        """Every chunk kept (copies), oldest first."""
        with self._lock:
            return [list(c) for c in self._chunks.values()]
