"""What the gateway keeps for every page: the ground mosaic and the trail (plain numpy, no Zenoh)."""
import cv2
import numpy as np

from common.colours import mu_rgb
from common.messages import OperatorMap
from services.gateway.history import GroundMosaic, Trail

UNSEEN, LEVELS = OperatorMap.UNSEEN, OperatorMap.MU_LEVELS


def world_cell(mosaic: GroundMosaic, col: int, row: int) -> int:
    n = mosaic.tile
    return int(mosaic.tiles[(col // n, row // n)][row % n, col % n])


def test_maps_paste_on_world_tiles_and_unseen_cells_keep_what_was_seen():
    mosaic = GroundMosaic(tile=8, max_tiles=100)
    first = np.full((10, 12), UNSEEN, np.uint8)
    first[2:5, 3:9] = 100
    # cell (0, 0) at (-1.0, 0.5) with 0.25 m cells: world columns from -4, rows from 2
    changed = mosaic.add(first, -1.0, 0.5, 0.25)
    assert changed == {(-1, 0), (0, 0)}  # world columns -4..7 span two tiles, rows 2..11 but only 4..6 seen
    assert world_cell(mosaic, -1, 4) == 100 and world_cell(mosaic, 4, 6) == 100
    assert world_cell(mosaic, 5, 6) == UNSEEN  # beyond what the map saw
    # The robot moved on: the next map, shifted by 2 cells, has forgotten the first block but saw a new one.
    second = np.full((10, 12), UNSEEN, np.uint8)
    second[0, 0] = 200
    changed = mosaic.add(second, -0.5, 0.5, 0.25)
    assert changed == {(-1, 0)} and world_cell(mosaic, -2, 2) == 200
    assert world_cell(mosaic, -1, 4) == 100  # kept: the mosaic remembers what the controller forgot
    # The same again changes nothing, so nothing is re-sent.
    assert mosaic.add(second, -0.5, 0.5, 0.25) == set()
    # A newer look overwrites.
    mosaic.add(np.full((1, 1), 5, np.uint8), -0.25, 1.0, 0.25)
    assert world_cell(mosaic, -1, 4) == 5


def test_tiles_are_bounded_and_another_resolution_starts_over():
    mosaic = GroundMosaic(tile=4, max_tiles=3)
    for i in range(5):
        mosaic.add(np.full((4, 4), 10 * i, np.uint8), 4.0 * i, 0.0, 1.0)
    assert list(mosaic.tiles) == [(2, 0), (3, 0), (4, 0)]  # the least recently updated went
    assert mosaic.add(np.full((2, 2), 7, np.uint8), 0.0, 0.0, 0.5) == {(0, 0)}
    assert list(mosaic.tiles) == [(0, 0)] and mosaic.resolution == 0.5


def test_a_tile_renders_in_the_mu_colours_with_unseen_transparent():
    mosaic = GroundMosaic(tile=4, max_tiles=10)
    levels = np.full((4, 4), UNSEEN, np.uint8)
    levels[0, 0], levels[3, 2] = 0, LEVELS // 2
    mosaic.add(levels, 0.0, 0.0, 0.5)
    assert mosaic.corner((0, 0)) == (0.0, 0.0)
    bgra = cv2.imdecode(np.frombuffer(mosaic.rgba_png((0, 0)), np.uint8), cv2.IMREAD_UNCHANGED)
    assert bgra.shape == (4, 4, 4)
    assert bgra[0, 0, 3] == 255 and list(bgra[0, 0, 2::-1]) == list(mu_rgb(0.0))
    assert list(bgra[3, 2, 2::-1]) == list(mu_rgb(0.5))
    assert bgra[1, 1, 3] == 0  # unseen: transparent, not mu 0


def test_trail_keeps_spaced_points_in_bounded_chunks_that_join_up():
    trail = Trail(spacing=0.1, chunk=4, max_points=10)
    kept = [trail.add(0.01 * i, 0.0, 0.5) for i in range(100)]  # 1 m in 1 cm steps
    assert sum(kept) == 10  # one every 0.1 m
    changed = trail.take_changed()
    assert list(changed) == [0, 1, 2] and trail.take_changed() == {}
    assert changed[1][0] == changed[0][-1]  # a chunk starts where the last one ended
    for i in range(100, 300):
        trail.add(0.01 * i, 0.0, 0.9)
    chunks = trail.chunks()
    assert len(chunks) == 3 and trail.first > 0  # bounded: the oldest chunks went
    assert 2.85 < chunks[-1][-1][0] <= 2.99 and chunks[-1][-1][2] == 0.9


def test_a_jump_breaks_the_trail_and_clear_forgets_it():
    trail = Trail(spacing=0.1, chunk=100, max_points=1000, break_m=2.0)
    for i in range(5):
        trail.add(0.2 * i, 0.0, 1.0)
    trail.add(10.0, 10.0, 1.0)  # relocalized
    chunks = trail.chunks()
    assert len(chunks) == 2 and chunks[1] == [[10.0, 10.0, 1.0]]
    trail.clear()
    assert trail.chunks() == [] and trail.take_changed() == {}
    first = trail.first
    trail.add(0.0, 0.0, 0.3)
    assert trail.first == first and list(trail.take_changed()) == [first]  # numbering goes on: pages drop the old


def test_a_map_no_field_has_is_refused_and_the_mosaic_stays():
    mosaic = GroundMosaic(tile=4, max_tiles=10)
    mosaic.add(np.full((2, 2), 9, np.uint8), 0.0, 0.0, 0.5)
    for origin, resolution in [((1e308, 0.0), 0.01), ((0.0, -2e6), 0.25), ((0.0, 0.0), 1e-9)]:
        try:
            mosaic.add(np.full((2, 2), 1, np.uint8), *origin, resolution)
        except ValueError as exc:
            assert "no field" in str(exc)
        else:
            raise AssertionError(f"accepted a map at {origin}, {resolution} m cells")
    assert list(mosaic.tiles) == [(0, 0)] and mosaic.resolution == 0.5
