"""What the bridge decides about each ROS 2 message, apart from any transport.

A ROS message becomes one of ours (or nothing yet, for half an RGB-D pair) or is refused with a
`ConvertError` whose `kind` names the reason. Beyond what the conversions check, the bridge keeps
the per-topic order of stamps: a stamp earlier than the last one accepted is refused as
`stamp_backwards` (a reordered or replayed message must not reach the estimator), unless the clock
restarted. A restart is seen two ways, and counted as `clock_restart`:
- `/clock` stepped back, by any amount: as tf2_ros's Buffer takes a backward jump of ROS time as a
  restart and clears itself, every topic's order starts afresh. A sim that resets its episode a
  fraction of a second after it started (its world built slowly on a loaded computer) steps back
  by less than any threshold would tell from a late message.
- With no `/clock` to say so (a robot on the wall clock, a bag), a stamp more than `stamp_reset_s`
  back is a driver that restarted.
"""
from __future__ import annotations

import threading
from typing import Any, Callable, Optional

from common.messages import Clock, CmdVel, Estop, GnssFix, GoalRequest, Imu, RgbdFrame, WheelSpeeds
from common.ros2 import convert
from common.ros2.types import ConvertError
from services.ros2.settings import Ros2Settings


class StampOrder:
    """Per-topic stamp order: refuses what goes back a little, accepts a restart (a big step back)."""

    def __init__(self, reset_s: float, on_restart: Callable[[str], None]):
        self.reset_s, self.on_restart = reset_s, on_restart
        self._last: dict[str, float] = {}

    def check(self, topic: str, stamp: float) -> None:
        last = self._last.get(topic)
        if last is not None and stamp < last:
            if last - stamp <= self.reset_s:
                raise ConvertError("stamp_backwards", f"{topic}: stamp {stamp:.3f} is before the last {last:.3f}")
            self.on_restart(topic)
            del self._last[topic]

    def last(self, topic: str) -> Optional[float]:
        return self._last.get(topic)

    def accept(self, topic: str, stamp: float) -> None:
        """A message of this stamp was passed on (one refused for its content does not move the order)."""
        self._last[topic] = stamp

    def restart_all(self) -> None:
        for topic in list(self._last):
            self.on_restart(topic)
        self._last.clear()


class Inbound:
    """ROS 2 robot topics -> our sensor, goal and estop messages."""

    def __init__(self, settings: Ros2Settings, on_restart: Callable[[str], None] = lambda topic: None):
        self.settings = settings
        d = settings.datum
        self.datum: Optional[convert.EnuDatum] = None if d is None else convert.EnuDatum(d.lat, d.lon, d.alt)
        def restarted(topic: str) -> None:
            if topic in ("color", "depth"):
                self.rgbd.restart()
            on_restart(topic)

        self.order = StampOrder(settings.stamp_reset_s, restarted)
        self.rgbd = convert.RgbdAssembler(width=settings.image_width, height=settings.image_height,
                                          tolerance_s=settings.pair_tolerance_s, base_frame=settings.base_frame)
        # Zenoh runs each subscription's callback on its own thread: colour and depth of one pair can
        # arrive at once, and the assembler must see one after the other.
        self._camera = threading.Lock()

    def _ordered(self, topic: str, msg: Any, convert_fn: Callable[[], Any]):
        stamp = convert.stamp_s(msg.header.stamp)
        self.order.check(topic, stamp)
        out = convert_fn()
        self.order.accept(topic, stamp)
        return out

    def clock(self, msg: Any) -> Clock:
        t = convert.stamp_s(msg.clock)
        if t < 0:
            raise ConvertError("bad_clock", f"/clock reads {t}")
        last = self.order.last("clock")
        if last is not None and t < last:
            self.order.restart_all()
        self.order.accept("clock", t)
        clock = Clock(time=t)
        clock.header.stamp = t
        return clock

    def gnss(self, msg: Any) -> GnssFix:
        fix, self.datum = self._ordered("gnss", msg, lambda: convert.gnss_from_navsatfix(msg, self.datum))
        return fix

    def imu(self, msg: Any) -> Imu:
        return self._ordered("imu", msg, lambda: convert.imu_from_ros(msg))

    def color(self, msg: Any) -> list[RgbdFrame]:
        with self._camera:
            return self._ordered("color", msg, lambda: self.rgbd.add_color(msg, self.settings.topics.color_type))

    def depth(self, msg: Any) -> list[RgbdFrame]:
        with self._camera:
            return self._ordered("depth", msg, lambda: self.rgbd.add_depth(msg))

    def camera_info(self, msg: Any) -> list[RgbdFrame]:
        with self._camera:
            return self.rgbd.add_camera_info(msg)

    def tf_static(self, msg: Any) -> list[RgbdFrame]:
        with self._camera:
            return self.rgbd.add_tf_static(msg)

    def wheels_from_odometry(self, msg: Any) -> WheelSpeeds:
        s = self.settings
        return self._ordered("wheels", msg, lambda: convert.wheels_from_odometry(
            msg, wheel_radius=s.wheel_radius, track_width=s.track_width))

    def wheels_from_joint_state(self, msg: Any) -> WheelSpeeds:
        s = self.settings
        return self._ordered("wheels", msg, lambda: convert.wheels_from_joint_state(
            msg, s.wheel_joints, wheel_radius=s.wheel_radius))

    def goal(self, msg: Any) -> GoalRequest:
        return convert.goal_from_pose_stamped(msg, world_frames=tuple(self.settings.world_frames))

    def estop(self, msg: Any) -> Estop:
        return convert.estop_from_bool(msg, source=f"ros2:{self.settings.topics.estop}")

    @staticmethod
    def cmd(msg: Any) -> CmdVel:
        return convert.cmd_from_twist(msg)
