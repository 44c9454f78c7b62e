"""The simulated robot as a ROS 2 robot: its sensors and base speak only ROS 2 topics over rmw_zenoh.

With `ros2.enabled` (the sim-ros2 profile) the sim publishes what a ROS 2 robot's drivers would —
NavSatFix, Imu, a RealSense-like colour image, aligned 16UC1 depth and CameraInfo, /tf_static with
the camera's mounting, JointState of the wheels, /clock — and drives from Twist on /cmd_vel. None of
our sensor or command keys are used: the stack reaches this robot only through services/ros2, as
it would a real one. Truth and the episode queryable stay on our keys; they are for evaluation.

`stamp: wall` stamps headers with the wall clock, as drivers on hardware do (then run the sim at
real time and the stack on `clock: wall`); `stamp: sim` stamps them with sim time and publishes
/clock, as a Gazebo robot with use_sim_time does.
"""
from __future__ import annotations

import threading
import time
from typing import Callable, Literal

import numpy as np
from pydantic import BaseModel, Field

from common.messages import CmdVel, GnssFix, Imu, RgbdFrame, WheelSpeeds
from common.ros2 import convert
from common.ros2.rmw import AttachmentFormat, LATCHED_QOS, SENSOR_QOS, Qos, Received, RosNode
from common.ros2.topics import Ros2Topics
from common.ros2.types import TYPESTORE, ConvertError, Distro

# Where the sim's ENU origin lies on the globe (a field at the University of Illinois' South Farms).
SIM_DATUM = (40.0656, -88.2086, 220.0)
WHEEL_JOINTS = ("front_left_wheel", "front_right_wheel", "rear_left_wheel", "rear_right_wheel")


class SimRos2Settings(BaseModel):
    enabled: bool = False
    domain_id: int = Field(0, ge=0, le=232)
    node_name: str = "sim_robot"
    distro: Distro = "jazzy"
    attachment_format: AttachmentFormat = "rmw_zenoh"
    topics: Ros2Topics = Field(default_factory=Ros2Topics)
    stamp: Literal["sim", "wall"] = "sim"
    datum: tuple[float, float, float] = SIM_DATUM  # lat, lon, alt of the sim's ENU origin
    tf_static_period_s: float = Field(1.0, gt=0, description="/tf_static is latched and also repeated this often")


class RosPut:
    """A ROS 2 sender in the shape of the sim's publishers: put(message, stamp=...)."""

    def __init__(self, send: Callable[[object, float], None]):
        self._send = send

    def put(self, msg, stamp: float) -> None:
        self._send(msg, stamp)


class Ros2Robot:
    """The robot's ROS 2 drivers: a sender per sensor and the /cmd_vel subscription."""

    def __init__(self, session, settings: SimRos2Settings, on_cmd: Callable[[CmdVel], None],
                 on_bad_cmd: Callable[[str, str], None], wheel_names=WHEEL_JOINTS):
        self.settings, t = settings, settings.topics
        self.node = RosNode(session, settings.node_name, domain_id=settings.domain_id, distro=settings.distro,
                            attachment_format=settings.attachment_format)
        self.datum = convert.EnuDatum(*settings.datum)
        self.wheel_names = list(wheel_names)
        self._gnss = self.node.publisher(t.gnss, "sensor_msgs/msg/NavSatFix", SENSOR_QOS)
        self._imu = self.node.publisher(t.imu, "sensor_msgs/msg/Imu", SENSOR_QOS)
        self._color = self.node.publisher(t.color, "sensor_msgs/msg/Image", SENSOR_QOS)
        self._depth = self.node.publisher(t.depth, "sensor_msgs/msg/Image", SENSOR_QOS)
        self._info = self.node.publisher(t.camera_info, "sensor_msgs/msg/CameraInfo", SENSOR_QOS)
        self._tf_static = self.node.publisher(t.tf_static, "tf2_msgs/msg/TFMessage", LATCHED_QOS)
        self._joints = self.node.publisher(t.joint_states or "/joint_states", "sensor_msgs/msg/JointState", SENSOR_QOS)
        # Reliable, so that the step back of an episode reset is never the /clock message dropped: a
        # subscriber takes it as the restart, and the sensor stamps behind it as the new episode's.
        self._clock = self.node.publisher(t.clock, "rosgraph_msgs/msg/Clock", Qos(depth=1))
        self._tf_sent_at = -float("inf")
        self._lock = threading.Lock()
        self.gnss, self.imu = RosPut(self._put_gnss), RosPut(self._put_imu)
        self.rgbd, self.wheels = RosPut(self._put_rgbd), RosPut(self._put_wheels)

        def cmd(msg, _: Received) -> None:
            try:
                on_cmd(convert.cmd_from_twist(msg))
            except ConvertError as exc:
                on_bad_cmd(exc.kind, str(exc))

        self.node.subscription(t.cmd_vel, t.cmd_vel_type, cmd, on_bad_cmd)

    def _stamp(self, sim_time: float) -> float:
        return time.time() if self.settings.stamp == "wall" else sim_time

    def _put_gnss(self, fix: GnssFix, stamp: float) -> None:
        fix.header.stamp = self._stamp(stamp)
        self._gnss.publish(convert.navsatfix_from_gnss(fix, self.datum))

    def _put_imu(self, imu: Imu, stamp: float) -> None:
        imu.header.stamp = self._stamp(stamp)
        self._imu.publish(convert.ros_imu_from_imu(imu))

    def _put_rgbd(self, frame: RgbdFrame, stamp: float) -> None:
        frame.header.stamp = self._stamp(stamp)
        with self._lock:
            if time.monotonic() - self._tf_sent_at >= self.settings.tf_static_period_s:
                self._tf_static.publish(convert.tf_static_from_rgbd(frame))
                self._tf_sent_at = time.monotonic()
        color, depth, info = convert.ros_images_from_rgbd(frame)
        self._info.publish(info)
        self._depth.publish(depth)
        self._color.publish(color)

    def _put_wheels(self, wheels: WheelSpeeds, stamp: float) -> None:
        msg = TYPESTORE.types["sensor_msgs/msg/JointState"](
            header=convert.header(self._stamp(stamp), "base_link"), name=self.wheel_names,
            position=np.zeros(4), velocity=np.asarray(wheels.measured, dtype=np.float64), effort=np.zeros(4))
        self._joints.publish(msg)

    def put_clock(self, sim_time: float) -> None:
        if self.settings.stamp == "sim":
            self._clock.publish(convert.clock_from_time(sim_time))

    def close(self) -> None:
        self.node.close()
