"""The navigation benchmark's `oracle` method: the sim's true traction map as the controller's map.

An upper bound for the learned and baseline maps. The truth is read here, by the benchmark (an
evaluator), never by a stack service: while an oracle episode runs, the benchmark stops perception
and OracleMap republishes `truth/map` on `traversability`, so the controller plans on the truth
through the same BEV lookup and staleness check as any other map.

The sim sends its truth map at every episode reset and then only every `truth_map_period`
(10 s), far beyond the controller's `stale_after_s`, so the latest one is sent again every
PERIOD_S of sim time with a fresh stamp. Each copy is cut to WINDOW_M around the robot's true
position: MPPI's rollouts reach v_max * horizon * dt = 3 m, and a whole 40 m world at 0.1 m
would cost the controller about 65 ms per map to prepare on a 2-core machine.
"""
from __future__ import annotations

from typing import Optional

import zenoh

from common import keys as K
from common.config import ServiceSettings
from common.messages import TraversabilityMap, TruthPose
from common.node import Node

MODEL_ID = "oracle"
PERIOD_S = 0.1  # sim s between maps: the controller's control period, well inside its stale_after_s (0.5 s)
WINDOW_M = 12.0  # the controller's map memory grid: as much ground as the other methods can remember


def window(truth: TraversabilityMap, robot: TruthPose, size_m: float) -> Optional[TraversabilityMap]:
    """The cells of the BEV map `truth` within size_m / 2 of the robot in x and y (fewer at the edge of
    the world), as the oracle's map of the ground around the robot at the robot's stamp; None when the
    robot is so far off the grid that fewer than 2x2 cells remain."""
    r, pose = truth.resolution, robot.pose
    h, w = truth.mu.shape
    half = round(size_m / (2 * r))
    col, row = round((pose.x - truth.origin_x) / r), round((pose.y - truth.origin_y) / r)
    c0, c1 = max(col - half, 0), min(col + half + 1, w)
    r0, r1 = max(row - half, 0), min(row + half + 1, h)
    if c1 - c0 < 2 or r1 - r0 < 2:  # the controller's lookup needs 2x2 cells
        return None
    return TraversabilityMap(kind="bev", mu=truth.mu[r0:r1, c0:c1].copy(), origin_x=truth.origin_x + c0 * r,
                             origin_y=truth.origin_y + r0 * r, resolution=r, source_stamp=robot.header.stamp,
                             pose=pose, max_range=size_m / 2, model_id=MODEL_ID)


class OracleMap:
    """While open, the latest truth map around the robot on `traversability` every `period_s` of sim time.

    A node named `oracle` on the given session (its health token shows who publishes the map); its
    clock is the profile's, so stamps and the period follow the sim."""

    def __init__(self, session: zenoh.Session, settings: ServiceSettings, period_s: float = PERIOD_S,
                 window_m: float = WINDOW_M):
        self.window_m = window_m
        self.node = Node(MODEL_ID, settings, session=session)
        self._truth = self.node.latest(K.TRUTH_MAP, TraversabilityMap)
        self._pose = self.node.latest(K.TRUTH_POSE, TruthPose)
        self._maps = self.node.publisher(K.TRAVERSABILITY, TraversabilityMap, drop_when_congested=True)
        self.node.every(period_s, self._publish, name="relay")

    def _publish(self) -> None:
        truth, robot = self._truth.get(), self._pose.get()
        msg = None if truth is None or robot is None else window(truth, robot, self.window_m)
        if msg is not None:
            self._maps.put(msg)  # stamped now: the truth does not age

    def close(self) -> None:
        self.node.close()

    def __enter__(self) -> "OracleMap":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
