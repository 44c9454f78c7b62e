"""Terrain classes and seeded scenario generation (plain numpy, no MuJoCo, no Zenoh).

A scenario is a square world centred on the origin: a grid of terrain classes (one class per
`cell` metres), the ground's height (relief: gentle hills and hollows sampled every RELIEF_STEP
metres), a list of solid obstacles, a start pose and a goal. The MuJoCo model is built from it in
services/sim/model.py; the same object answers `terrain_at(x, y)` and `height_at(x, y)` and renders
the true top-down traversability grid used by evaluations.

Relief: smoothed white noise (a Gaussian of `RELIEF_SCALE_M`), scaled so that the steepest slope
in the world is `max_slope_deg`. Generated from a random stream of its own, so a seed's classes,
obstacles, start and goal are the same with relief on or off. Uniform worlds are flat.
The true traversability of a ground cell on a slope is the class's steady speed ratio driving
straight up that slope (NOMINAL_SLOPE_MU, interpolated): the direction a robot may not be able to
climb, since a top-down map holds one value per cell.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import gaussian_filter

# Ground classes (index = value in the class grid), then solid obstacle classes.
GROUND_CLASSES = ("grass", "dirt", "snow", "mud", "sand", "tallgrass", "deepsnow", "crustedmud")
OBSTACLE_CLASSES = ("tree", "rock", "wall", "building")
CLASS_NAMES = GROUND_CLASSES + OBSTACLE_CLASSES + ("robot",)
CLASS_ID = {name: i for i, name in enumerate(CLASS_NAMES)}
NO_CLASS = 255  # sky / nothing in a per-pixel class render

SCENARIOS = ("forest", "snowfield", "urban", "tallgrass", "mixed", "drifts", "mudcrust")
UNIFORM_PREFIX = "uniform:"  # "uniform:snow": one ground class everywhere (calibration, tests)

# Expected traction (steady speed over commanded, 1 m/s straight) per class: the oracle's mu.
# Values follow from the physics parameters in settings.TerrainPhysics (see world.py) and are
# the ones `wayfast bench sim` measures; obstacles are 0, and so is deep snow, where the robot sinks
# to its belly and stays (world.py). Crusted mud is mud under a dry crust the wheels break through.
NOMINAL_MU = {"grass": 0.96, "dirt": 0.96, "snow": 0.28, "mud": 0.25, "sand": 0.63, "tallgrass": 0.83, "deepsnow": 0.0,
              "crustedmud": 0.25, "tree": 0.0, "rock": 0.0, "wall": 0.0, "building": 0.0}
# The same straight up a slope of SLOPE_DEG degrees (`wayfast bench sim`'s slope table).
SLOPE_DEG = (0.0, 5.0, 10.0, 15.0, 20.0)
NOMINAL_SLOPE_MU = {"grass": (0.96, 0.96, 0.95, 0.94, 0.93), "dirt": (0.96, 0.96, 0.95, 0.94, 0.93),
                    "snow": (0.28, 0.03, 0.01, 0.0, 0.0), "mud": (0.25, 0.02, 0.01, 0.0, 0.0),
                    "sand": (0.63, 0.40, 0.07, 0.02, 0.01), "tallgrass": (0.83, 0.75, 0.60, 0.13, 0.03),
                    "deepsnow": (0.0, 0.0, 0.0, 0.0, 0.0), "crustedmud": (0.25, 0.02, 0.01, 0.0, 0.0)}
RELIEF_STEP = 0.25  # m between height samples
RELIEF_SCALE_M = 4.0  # hills and hollows a few metres across
RELIEF_MAX_SLOPE_DEG = 8.0  # the steepest slope of a generated world: grass and dirt climb 20 degrees


@dataclass(frozen=True)
class Obstacle:
    """A solid obstacle: trees are vertical cylinders (radius), the rest are yawed boxes."""

    kind: str
    x: float
    y: float
    height: float
    radius: float = 0.0  # trees
    half_x: float = 0.0  # boxes
    half_y: float = 0.0
    yaw: float = 0.0

    def footprint_mask(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        dx, dy = xs - self.x, ys - self.y
        if self.kind == "tree":
            return dx * dx + dy * dy <= self.radius ** 2
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        return (np.abs(lx) <= self.half_x) & (np.abs(ly) <= self.half_y)

    def bounding_radius(self) -> float:
        return self.radius if self.kind == "tree" else math.hypot(self.half_x, self.half_y)


@dataclass
class Scenario:
    name: str
    seed: int
    size: float  # the world spans [-size/2, size/2] in x and y
    cell: float
    classes: np.ndarray  # uint8 [rows, cols] of GROUND_CLASSES indices; row along +y, col along +x
    obstacles: list[Obstacle] = field(default_factory=list)
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)  # x, y, yaw
    goal: tuple[float, float] = (0.0, 0.0)
    # Ground height (m) at the vertices of a RELIEF_STEP grid from (origin, origin), row along +y;
    # None: flat at z = 0.
    heights: np.ndarray | None = None

    @property
    def origin(self) -> float:
        return -self.size / 2.0

    def height_at(self, x, y):
        """Ground height under world points (bilinear between the samples; 0 in a flat world)."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        if self.heights is None:
            return np.zeros(np.broadcast(x, y).shape)
        last = self.heights.shape[0] - 1
        u = np.clip((x - self.origin) / RELIEF_STEP, 0.0, last)
        v = np.clip((y - self.origin) / RELIEF_STEP, 0.0, last)
        c, r = np.minimum(u.astype(int), last - 1), np.minimum(v.astype(int), last - 1)
        fu, fv = u - c, v - r
        h = self.heights
        return ((h[r, c] * (1 - fu) + h[r, c + 1] * fu) * (1 - fv)
                + (h[r + 1, c] * (1 - fu) + h[r + 1, c + 1] * fu) * fv)

    def slope_deg(self, x, y) -> np.ndarray:
        """Steepest slope of the ground at world points, in degrees (central differences of height_at)."""
        e = RELIEF_STEP / 2.0
        gx = (self.height_at(np.asarray(x) + e, y) - self.height_at(np.asarray(x) - e, y)) / (2 * e)
        gy = (self.height_at(x, np.asarray(y) + e) - self.height_at(x, np.asarray(y) - e)) / (2 * e)
        return np.degrees(np.arctan(np.hypot(gx, gy)))

    def terrain_index(self, x, y):
        """Class-grid index under world points (clipped to the world's edge)."""
        n = self.classes.shape[0]
        col = np.clip(np.floor((np.asarray(x) - self.origin) / self.cell).astype(int), 0, n - 1)
        row = np.clip(np.floor((np.asarray(y) - self.origin) / self.cell).astype(int), 0, n - 1)
        return self.classes[row, col]

    def terrain_at(self, x: float, y: float) -> str:
        """Ground class under (x, y); an obstacle's class where one stands."""
        for ob in self.obstacles:
            if ob.footprint_mask(np.float64(x), np.float64(y)):
                return ob.kind
        return GROUND_CLASSES[int(self.terrain_index(x, y))]

    def class_grid(self, resolution: float) -> np.ndarray:
        """uint8 [n, n] of CLASS_NAMES indices, cell (0, 0) centred at (origin + res/2, origin + res/2)."""
        n = int(round(self.size / resolution))
        centres = self.origin + (np.arange(n) + 0.5) * resolution
        xs, ys = np.meshgrid(centres, centres)
        grid = self.terrain_index(xs, ys).astype(np.uint8)
        for ob in self.obstacles:
            r = ob.bounding_radius()
            c0, c1 = np.searchsorted(centres, [ob.x - r, ob.x + r])
            r0, r1 = np.searchsorted(centres, [ob.y - r, ob.y + r])
            sub = ob.footprint_mask(xs[r0:r1, c0:c1], ys[r0:r1, c0:c1])
            grid[r0:r1, c0:c1][sub] = CLASS_ID[ob.kind]
        return grid

    def traversability_grid(self, resolution: float, mu_by_class: dict[str, float] | None = None) -> np.ndarray:
        """True mu [n, n] float32 (row along +y, col along +x): the oracle's top-down map.

        `mu_by_class` replaces the flat-ground values; on a slope each ground class keeps the share of
        its flat value that NOMINAL_SLOPE_MU gives straight up that slope."""
        table = np.zeros(len(CLASS_NAMES), np.float32)
        for name, mu in (mu_by_class or NOMINAL_MU).items():
            table[CLASS_ID[name]] = mu
        classes = self.class_grid(resolution)
        mu = table[classes]
        if self.heights is None:
            return mu
        n = classes.shape[0]
        centres = self.origin + (np.arange(n) + 0.5) * resolution
        slope = self.slope_deg(*np.meshgrid(centres, centres))
        for name, on_slope in NOMINAL_SLOPE_MU.items():
            cell = classes == CLASS_ID[name]
            if on_slope[0] > 0 and cell.any():
                mu[cell] *= np.interp(slope[cell], SLOPE_DEG, on_slope) / on_slope[0]
        return mu

    def ground_rectangles(self) -> list[tuple[int, float, float, float, float]]:
        """The class grid merged into rectangles (class, x0, y0, x1, y1), so the model stays small."""
        rows, cols = self.classes.shape
        open_rects: dict[tuple[int, int, int], int] = {}  # (c0, c1, cls) -> row where it started
        done = []
        for r in range(rows + 1):
            runs = set()
            if r < rows:
                line = self.classes[r]
                c0 = 0
                for c in range(1, cols + 1):
                    if c == cols or line[c] != line[c0]:
                        runs.add((c0, c, int(line[c0])))
                        c0 = c
            for key in list(open_rects):
                if key not in runs:
                    done.append((key, open_rects.pop(key), r))
            for key in runs:
                open_rects.setdefault(key, r)
        o, s = self.origin, self.cell
        return [(cls, o + c0 * s, o + r0 * s, o + c1 * s, o + r1 * s) for (c0, c1, cls), r0, r1 in done]


# ---------------------------------------------------------------- generation
def _field(rng: np.random.Generator, n: int, blob_cells: float) -> np.ndarray:
    noise = gaussian_filter(rng.standard_normal((n, n)), sigma=blob_cells, mode="wrap")
    return (noise - noise.mean()) / (noise.std() + 1e-12)


def _paint(rng, classes: np.ndarray, name: str, fraction: float, blob_cells: float) -> None:
    """Cover about `fraction` of the world with blobs of class `name`."""
    if fraction <= 0:
        return
    f = _field(rng, classes.shape[0], blob_cells)
    classes[f > np.quantile(f, 1.0 - fraction)] = GROUND_CLASSES.index(name)


def _place(rng, obstacles: list[Obstacle], make, count: int, half: float, keep_clear: list[tuple[float, float]],
           clearance: float = 2.5) -> None:
    tries = 0
    placed = 0
    while placed < count and tries < 50 * count:
        tries += 1
        x, y = rng.uniform(-half, half, size=2)
        ob = make(float(x), float(y))
        r = ob.bounding_radius()
        if any(math.hypot(x - cx, y - cy) < clearance + r for cx, cy in keep_clear):
            continue
        if any(math.hypot(x - o.x, y - o.y) < r + o.bounding_radius() + 0.6 for o in obstacles):
            continue  # keep gaps between obstacles so the world has passages
        obstacles.append(ob)
        placed += 1


def _tree(rng):
    return lambda x, y: Obstacle("tree", x, y, height=float(rng.uniform(3.0, 6.0)), radius=float(rng.uniform(0.12, 0.3)))


def _rock(rng):
    return lambda x, y: Obstacle("rock", x, y, height=float(rng.uniform(0.25, 0.6)), half_x=float(rng.uniform(0.2, 0.5)),
                                 half_y=float(rng.uniform(0.2, 0.45)), yaw=float(rng.uniform(-np.pi, np.pi)))


def _wall(rng):
    return lambda x, y: Obstacle("wall", x, y, height=1.0, half_x=float(rng.uniform(2.0, 5.0)), half_y=0.1,
                                 yaw=float(rng.choice([0.0, np.pi / 2])))


def _building(rng):
    return lambda x, y: Obstacle("building", x, y, height=float(rng.uniform(3.0, 8.0)), half_x=float(rng.uniform(2.0, 4.0)),
                                 half_y=float(rng.uniform(2.0, 4.0)), yaw=0.0)


def relief(seed: int, stream: int, size: float, max_slope_deg: float) -> np.ndarray | None:
    """Heights at the RELIEF_STEP vertices of a world (see the module docstring); None when flat."""
    if max_slope_deg <= 0:
        return None
    n = int(round(size / RELIEF_STEP)) + 1
    rng = np.random.default_rng([seed, stream, 97])
    h = gaussian_filter(rng.standard_normal((n, n)), sigma=RELIEF_SCALE_M / RELIEF_STEP, mode="wrap")
    gy, gx = np.gradient(h, RELIEF_STEP)
    h *= math.tan(math.radians(max_slope_deg)) / np.hypot(gx, gy).max()
    return h - h.mean()


def make_scenario(name: str, seed: int, size: float = 40.0, cell: float = 1.0,
                  max_slope_deg: float = RELIEF_MAX_SLOPE_DEG) -> Scenario:
    """A world from a scenario name (SCENARIOS, or "uniform:<ground class>", flat) and a seed;
    max_slope_deg 0 makes it flat."""
    if size < 10 or cell <= 0 or size / cell > 400:
        raise ValueError(f"world size {size} m with {cell} m cells is out of range")
    if not 0 <= max_slope_deg <= 30:
        raise ValueError(f"max_slope_deg {max_slope_deg} is out of range [0, 30]")
    n = int(round(size / cell))
    half = size / 2.0
    if name.startswith(UNIFORM_PREFIX):
        ground = name[len(UNIFORM_PREFIX):]
        if ground not in GROUND_CLASSES:
            raise ValueError(f"unknown ground class {ground!r}; one of {GROUND_CLASSES}")
        classes = np.full((n, n), GROUND_CLASSES.index(ground), np.uint8)
        return Scenario(name, seed, size, cell, classes, [], start=(-half + 3.0, 0.0, 0.0), goal=(half - 3.0, 0.0))
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; one of {SCENARIOS} or {UNIFORM_PREFIX}<class>")
    rng = np.random.default_rng([seed, SCENARIOS.index(name)])
    classes = np.zeros((n, n), np.uint8)
    blob = 3.0 / cell  # blobs of a few metres
    # As in the paper's trials: the goal 15-30 m away (in a 40 m world) and the robot facing away from it.
    goal = (half - 3.0, float(rng.uniform(-half / 2, half / 2)))
    distance = rng.uniform(0.375, 0.75) * size
    start_y = float(np.clip(goal[1] + distance * math.sin(rng.uniform(-0.5, 0.5)), 3.0 - half, half - 3.0))
    start_x = goal[0] - math.sqrt(distance**2 - (start_y - goal[1]) ** 2)
    away = math.atan2(start_y - goal[1], start_x - goal[0])
    start = (start_x, start_y, away)
    keep_clear = [start[:2], goal]
    obstacles: list[Obstacle] = []
    area = size * size / 1600.0  # counts below are for a 40 m x 40 m world
    inner = half - 1.0
    if name == "forest":
        _paint(rng, classes, "dirt", 0.25, blob)
        _paint(rng, classes, "mud", 0.10, blob)
        _place(rng, obstacles, _tree(rng), int(70 * area), inner, keep_clear)
        _place(rng, obstacles, _rock(rng), int(10 * area), inner, keep_clear)
    elif name == "snowfield":
        _paint(rng, classes, "dirt", 0.10, blob)
        _paint(rng, classes, "snow", 0.45, 1.5 * blob)
        _place(rng, obstacles, _tree(rng), int(10 * area), inner, keep_clear)
        _place(rng, obstacles, _rock(rng), int(8 * area), inner, keep_clear)
    elif name == "drifts":  # the paper's snow trial: packed snow with drifts of fresh deep snow in it
        _paint(rng, classes, "dirt", 0.10, blob)
        _paint(rng, classes, "snow", 0.45, 1.5 * blob)
        _paint(rng, classes, "deepsnow", 0.15, blob)
        _place(rng, obstacles, _tree(rng), int(10 * area), inner, keep_clear)
        _place(rng, obstacles, _rock(rng), int(8 * area), inner, keep_clear)
    elif name == "mudcrust":  # a farm track after rain: dirt tracks, and mud under a dry crust that looks like them
        _paint(rng, classes, "dirt", 0.25, blob)
        _paint(rng, classes, "crustedmud", 0.15, blob)
        _paint(rng, classes, "mud", 0.05, blob)
        _place(rng, obstacles, _tree(rng), int(15 * area), inner, keep_clear)
        _place(rng, obstacles, _rock(rng), int(5 * area), inner, keep_clear)
    elif name == "urban":
        _paint(rng, classes, "sand", 0.08, blob)
        _paint(rng, classes, "mud", 0.05, blob)
        road = np.zeros(n, bool)
        for c0 in range(int(rng.integers(0, 12)), n, int(round(12 / cell))):
            road[c0:c0 + max(1, int(round(3 / cell)))] = True
        classes[:, road] = GROUND_CLASSES.index("dirt")
        classes[road, :] = GROUND_CLASSES.index("dirt")
        _place(rng, obstacles, _building(rng), int(8 * area), inner - 4, keep_clear, clearance=4.0)
        _place(rng, obstacles, _wall(rng), int(8 * area), inner - 2, keep_clear)
        _place(rng, obstacles, _tree(rng), int(10 * area), inner, keep_clear)
    elif name == "tallgrass":
        _paint(rng, classes, "dirt", 0.10, blob)
        _paint(rng, classes, "mud", 0.05, blob)
        _paint(rng, classes, "tallgrass", 0.35, 1.5 * blob)
        _place(rng, obstacles, _tree(rng), int(15 * area), inner, keep_clear)
        _place(rng, obstacles, _rock(rng), int(5 * area), inner, keep_clear)
    else:  # mixed
        for cls, frac in (("dirt", 0.15), ("sand", 0.10), ("snow", 0.12), ("mud", 0.08), ("tallgrass", 0.15)):
            _paint(rng, classes, cls, frac, blob)
        _place(rng, obstacles, _tree(rng), int(30 * area), inner, keep_clear)
        _place(rng, obstacles, _rock(rng), int(10 * area), inner, keep_clear)
    # Firm grass where the robot starts and where the goal is.
    centres = -half + (np.arange(n) + 0.5) * cell
    xs, ys = np.meshgrid(centres, centres)
    for cx, cy in keep_clear:
        classes[(xs - cx) ** 2 + (ys - cy) ** 2 < 2.0 ** 2] = GROUND_CLASSES.index("grass")
    return Scenario(name, seed, size, cell, classes, obstacles, start=start, goal=goal,
                    heights=relief(seed, SCENARIOS.index(name), size, max_slope_deg))
