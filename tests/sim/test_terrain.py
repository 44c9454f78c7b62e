import numpy as np
import pytest

from services.sim.terrain import (CLASS_ID, CLASS_NAMES, GROUND_CLASSES, NOMINAL_MU, RELIEF_MAX_SLOPE_DEG, RELIEF_STEP,
                                  SCENARIOS, make_scenario)


@pytest.mark.parametrize("name", SCENARIOS)
def test_scenarios_are_seeded_and_large_enough(name):
    a, b, c = make_scenario(name, 3), make_scenario(name, 3), make_scenario(name, 4)
    assert a.size >= 40 and a.classes.shape == (40, 40)
    assert np.array_equal(a.classes, b.classes) and a.obstacles == b.obstacles
    assert not (np.array_equal(a.classes, c.classes) and a.obstacles == c.obstacles)
    # start and goal stand on firm, clear ground
    for x, y in (a.start[:2], a.goal):
        assert a.terrain_at(x, y) == "grass"
        assert all(np.hypot(o.x - x, o.y - y) > o.bounding_radius() + 1.0 for o in a.obstacles)


def test_scenarios_hold_their_terrain():
    assert (make_scenario("snowfield", 3).classes == GROUND_CLASSES.index("snow")).mean() > 0.3
    assert (make_scenario("tallgrass", 3).classes == GROUND_CLASSES.index("tallgrass")).mean() > 0.2
    assert any(o.kind == "building" for o in make_scenario("urban", 3).obstacles)
    assert sum(o.kind == "tree" for o in make_scenario("forest", 3).obstacles) > 30
    assert (make_scenario("drifts", 3).classes == GROUND_CLASSES.index("deepsnow")).mean() > 0.1
    crust = make_scenario("mudcrust", 3).classes
    assert (crust == GROUND_CLASSES.index("crustedmud")).mean() > 0.1 and (crust == GROUND_CLASSES.index("dirt")).mean() > 0.1
    mixed = make_scenario("mixed", 3)  # every class but deep snow and crusted mud, which only their worlds have
    unseen = {GROUND_CLASSES.index("deepsnow"), GROUND_CLASSES.index("crustedmud")}
    assert set(np.unique(mixed.classes)) == set(range(len(GROUND_CLASSES))) - unseen


def test_terrain_lookup_and_truth_grid_agree():
    sc = make_scenario("forest", 1)
    tree = next(o for o in sc.obstacles if o.kind == "tree")
    assert sc.terrain_at(tree.x, tree.y) == "tree"
    grid = sc.class_grid(0.1)
    mu = sc.traversability_grid(0.1)
    assert grid.shape == mu.shape == (400, 400) and mu.dtype == np.float32
    col = int((tree.x - sc.origin) / 0.1)
    row = int((tree.y - sc.origin) / 0.1)
    assert grid[row, col] == CLASS_ID["tree"] and mu[row, col] == 0.0
    rng = np.random.default_rng(0)
    for r, c in rng.integers(0, 400, size=(300, 2)):  # the grid samples cell centres
        x, y = sc.origin + (c + 0.5) * 0.1, sc.origin + (r + 0.5) * 0.1
        assert sc.terrain_at(x, y) == CLASS_NAMES[grid[r, c]]


def test_ground_rectangles_cover_the_grid_exactly():
    sc = make_scenario("mixed", 2)
    rects = sc.ground_rectangles()
    cover = np.full(sc.classes.shape, 255)
    for cls, x0, y0, x1, y1 in rects:
        c0, c1 = int(round(x0 - sc.origin)), int(round(x1 - sc.origin))
        r0, r1 = int(round(y0 - sc.origin)), int(round(y1 - sc.origin))
        assert (cover[r0:r1, c0:c1] == 255).all()
        cover[r0:r1, c0:c1] = cls
    assert np.array_equal(cover, sc.classes)
    assert len(rects) < sc.classes.size / 4


def test_unknown_scenario_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown scenario"):
        make_scenario("moon", 0)
    with pytest.raises(ValueError, match="ground class"):
        make_scenario("uniform:lava", 0)


def test_relief_is_seeded_gentle_and_leaves_the_layout_as_it_was():
    hilly, again, flat = make_scenario("forest", 5), make_scenario("forest", 5), make_scenario("forest", 5, max_slope_deg=0)
    assert np.array_equal(hilly.heights, again.heights) and flat.heights is None
    assert not np.array_equal(hilly.heights, make_scenario("forest", 6).heights)
    assert np.array_equal(hilly.classes, flat.classes) and hilly.obstacles == flat.obstacles
    assert (hilly.start, hilly.goal) == (flat.start, flat.goal)
    xs, ys = np.meshgrid(np.linspace(-19.5, 19.5, 157), np.linspace(-19.5, 19.5, 157))
    slope = hilly.slope_deg(xs, ys)
    assert slope.max() == pytest.approx(RELIEF_MAX_SLOPE_DEG, abs=0.3)
    assert 1.0 < np.median(slope) < RELIEF_MAX_SLOPE_DEG / 2  # hills and hollows, not a ramp
    assert make_scenario("uniform:snow", 5).heights is None
    with pytest.raises(ValueError, match="max_slope_deg"):
        make_scenario("forest", 5, max_slope_deg=45)


def test_height_lookup_interpolates_the_samples():
    sc = make_scenario("mixed", 2)
    step = RELIEF_STEP
    r, c = 37, 91
    x, y = sc.origin + c * step, sc.origin + r * step
    assert sc.height_at(x, y) == pytest.approx(sc.heights[r, c])
    midway = sc.height_at(x + step / 2, y)
    assert midway == pytest.approx((sc.heights[r, c] + sc.heights[r, c + 1]) / 2)
    assert np.asarray(make_scenario("uniform:grass", 0).height_at([1.0, 2.0], [0.0, 0.0])).tolist() == [0.0, 0.0]


def test_the_truth_grid_slows_soft_ground_on_slopes_and_not_firm_ground():
    res, on_steep_snow, on_level_snow, on_grass = 0.5, [], [], []
    for seed in range(4):
        hilly, flat = make_scenario("snowfield", seed), make_scenario("snowfield", seed, max_slope_deg=0)
        classes = hilly.class_grid(res)
        centres = hilly.origin + (np.arange(classes.shape[0]) + 0.5) * res
        slope = hilly.slope_deg(*np.meshgrid(centres, centres))
        mu = hilly.traversability_grid(res)
        snow, grass = classes == CLASS_ID["snow"], classes == CLASS_ID["grass"]
        assert flat.traversability_grid(res)[snow] == pytest.approx(NOMINAL_MU["snow"])
        on_steep_snow.append(mu[snow & (slope > 4.0)])
        on_level_snow.append(mu[snow & (slope < 1.0)])
        on_grass.append(mu[grass])
    steep, level, grass = (np.concatenate(v) for v in (on_steep_snow, on_level_snow, on_grass))
    assert steep.size > 100 and level.size > 100
    assert steep.max() < 0.1 < level.min()
    assert np.abs(grass - NOMINAL_MU["grass"]).max() < 0.02
