"""The ROS 2 bridge on Zenoh: one process that is both a node of ours and a ROS 2 node (rmw_zenoh).

In: NavSatFix, Imu, colour + depth images with CameraInfo and /tf_static, optional wheel odometry or
joint states -> `sensors/*`; /goal_pose (RViz's and Foxglove's "2D Goal Pose") -> the `goal`
queryable; a Bool estop topic -> `estop`; /clock -> `clock` when the robot runs on sim time.
Out: `cmd_vel` -> Twist (or TwistStamped) on /cmd_vel; `state` -> Odometry; `traversability` ->
Image (32FC1, image space) or OccupancyGrid (BEV); `plan` -> Path; `goal/status` -> DiagnosticStatus.

Every ROS sample refused (wrong type or hash, malformed CDR, bad values, stamps going back, a
missing CameraInfo or transform) is counted as `rejected/ros2<topic>/<kind>` in diagnostics and
logged the first time each topic and kind occurs; nothing refused is passed on.
"""
from __future__ import annotations

import queue
import threading
from typing import Any, Callable

from common import keys as K
from common.messages import (Clock, CmdVel, Estop, GnssFix, GoalReply, GoalRequest, GoalStatus, Imu, Plan,
                             RgbdFrame, State, TraversabilityMap, WheelSpeeds)
from common.node import Node, QueryError
from common.ros2 import convert
from common.ros2.rmw import DEFAULT_QOS, LATCHED_QOS, SENSOR_QOS, Qos, Received, RosNode
from common.ros2.types import ConvertError
from services.ros2.bridge import Inbound
from services.ros2.settings import Ros2Settings

GOAL_QUEUE = 4  # goal poses waiting for the queryable; an operator clicking faster loses the oldest


def stamped(publisher) -> Callable[[Any], None]:
    """Publish our message with the ROS message's own stamp: on hardware the header stamps are the clock."""
    return lambda msg: publisher.put(msg, stamp=msg.header.stamp)


class Ros2Bridge:
    def __init__(self, node: Node):
        self.node = node
        s: Ros2Settings = node.settings  # type: ignore[assignment]
        self.settings, t = s, s.topics
        self._logged: set[tuple[str, str]] = set()
        self.inbound = Inbound(s, on_restart=lambda topic: node.stats.count(f"clock_restart/{topic}"))
        self.ros = RosNode(node.session, s.node_name, s.namespace, domain_id=s.domain_id, distro=s.distro,
                           attachment_format=s.attachment_format)
        self._goals: "queue.Queue[GoalRequest]" = queue.Queue(GOAL_QUEUE)
        # What the ROS 2 graph may send us (topic -> type), as node.inputs says it of our keys: bench fuzz's list.
        node.detail["ros2_inputs"], node.detail["ros2_domain_id"] = {}, s.domain_id

        self._gnss = node.publisher(K.GNSS, GnssFix)
        self._imu = node.publisher(K.IMU, Imu)
        self._rgbd = node.publisher(K.RGBD, RgbdFrame)
        self._estop = node.publisher(K.ESTOP, Estop)
        self._ros_in(t.gnss, "sensor_msgs/msg/NavSatFix", self.inbound.gnss, stamped(self._gnss), SENSOR_QOS)
        self._ros_in(t.imu, "sensor_msgs/msg/Imu", self.inbound.imu, stamped(self._imu), SENSOR_QOS)
        self._ros_in(t.color, t.color_type, self.inbound.color, stamped(self._rgbd), SENSOR_QOS)
        self._ros_in(t.depth, "sensor_msgs/msg/Image", self.inbound.depth, stamped(self._rgbd), SENSOR_QOS)
        self._ros_in(t.camera_info, "sensor_msgs/msg/CameraInfo", self.inbound.camera_info, stamped(self._rgbd), SENSOR_QOS)
        self._ros_in(t.tf_static, "tf2_msgs/msg/TFMessage", self.inbound.tf_static, stamped(self._rgbd), LATCHED_QOS)
        if t.wheels_odom or t.joint_states:
            self._wheels = node.publisher(K.WHEELS, WheelSpeeds)
            if t.wheels_odom:
                self._ros_in(t.wheels_odom, "nav_msgs/msg/Odometry", self.inbound.wheels_from_odometry, stamped(self._wheels))
            else:
                self._ros_in(t.joint_states, "sensor_msgs/msg/JointState", self.inbound.wheels_from_joint_state,
                             stamped(self._wheels))
        self._ros_in(t.goal_pose, "geometry_msgs/msg/PoseStamped", self.inbound.goal, self._goals.put_nowait)
        self._ros_in(t.estop, "std_msgs/msg/Bool", self.inbound.estop, self._estop.put)  # a Bool has no stamp
        if s.follow_clock:
            self._clock = node.publisher(K.CLOCK, Clock, express=True, drop_when_congested=True)
            self._ros_in(t.clock, "rosgraph_msgs/msg/Clock", self.inbound.clock, stamped(self._clock), Qos(reliable=False, depth=1))

        cmd_type = "geometry_msgs/msg/TwistStamped" if s.cmd_vel_stamped else "geometry_msgs/msg/Twist"
        self._cmd_pub = self._ros_out(K.CMD_VEL, CmdVel, t.cmd_vel, cmd_type, self._twist)
        self._last_cmd_at, self._stops_left = -float("inf"), 0
        node.every(0.1, self._stop_when_stale, name="cmd-watchdog")
        self._ros_out(K.STATE, State, t.odom_out, "nav_msgs/msg/Odometry",
                      lambda m: convert.odometry_from_state(m, frame_id=s.odom_frame, child_frame_id=s.base_frame))
        self._ros_out(K.PLAN, Plan, t.plan, "nav_msgs/msg/Path", lambda m: convert.path_from_plan(m, frame_id=s.odom_frame))
        self._ros_out(K.GOAL_STATUS, GoalStatus, t.goal_status, "diagnostic_msgs/msg/DiagnosticStatus",
                      convert.status_from_goal_status)
        image_pub = self.ros.publisher(t.traversability_image, "sensor_msgs/msg/Image", SENSOR_QOS)
        grid_pub = self.ros.publisher(t.traversability_grid, "nav_msgs/msg/OccupancyGrid", DEFAULT_QOS)

        def traversability(m: TraversabilityMap) -> None:
            try:
                if m.kind == "image":
                    image_pub.publish(convert.image_from_traversability(m))
                else:
                    grid_pub.publish(convert.occupancy_from_traversability(m, frame_id=s.odom_frame))
            except ConvertError as exc:  # ours, but not what a ROS message can carry (a stamp beyond int32)
                node.reject(K.TRAVERSABILITY, str(exc))
                return
            node.stats.event(f"ros2/out/{K.TRAVERSABILITY}")

        node.subscribe(K.TRAVERSABILITY, TraversabilityMap, traversability)
        node.thread(self._send_goals, name="goals")

    # ------------------------------------------------------------------ ROS 2 -> ours
    def _reject(self, topic: str, kind: str, reason: str) -> None:
        self.node.stats.count(f"rejected/ros2{topic}/{kind}")
        if (topic, kind) not in self._logged:  # once per topic and kind; the counter keeps the rest
            self._logged.add((topic, kind))
            self.node.log.warning("refused %s (%s): %s", topic, kind, reason)

    def _ros_in(self, topic: str, ros_type: str, convert_fn: Callable[[Any], Any], deliver: Callable[[Any], None],
                qos: Qos = DEFAULT_QOS) -> None:
        """Subscribe to a ROS topic; each message is converted and handed to `deliver`. A conversion may give
        a list (the RGB-D pairs a message completes)."""
        stats = self.node.stats
        self.node.detail["ros2_inputs"][self.ros.resolve(topic)] = ros_type

        def on_message(msg: Any, _: Received) -> None:
            if self.node.stopping.is_set():
                return
            try:
                out = convert_fn(msg)
                stats.event(f"ros2/in{topic}")
                for ours in out if isinstance(out, list) else [out]:
                    deliver(ours)
            except ConvertError as exc:
                self._reject(topic, exc.kind, str(exc))
            except queue.Full:
                self._reject(topic, "busy", "goal poses arrive faster than the goal queryable answers")
            except Exception:  # a conversion that missed a case: counted and logged, the bridge goes on
                stats.count(f"errors/ros2{topic}")
                self.node.log.exception("converting %s failed", topic)

        def on_reject(kind: str, reason: str) -> None:
            self._reject(topic, kind, reason)

        self.ros.subscription(topic, ros_type, on_message, on_reject, qos)

    def _send_goals(self) -> None:
        """Goal poses go through the same `goal` queryable, with its validation, as the operator's goals;
        the query runs here, never on a Zenoh callback thread."""
        while not self.node.stopping.is_set():
            try:
                request = self._goals.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                reply = self.node.query(K.GOAL, request, GoalReply, timeout=self.settings.goal_timeout_s)
            except QueryError as exc:
                self.node.stats.count("errors/goal_pose")
                self.node.log.warning("goal pose (%.2f, %.2f) not sent: %s", request.x, request.y, exc)
                continue
            if reply.accepted:
                self.node.log.info("goal pose (%.2f, %.2f) accepted", request.x, request.y)
            else:
                self.node.stats.count("rejected/goal_pose")
                self.node.log.warning("goal pose (%.2f, %.2f) refused: %s", request.x, request.y, reply.reason)

    # ------------------------------------------------------------------ ours -> ROS 2
    def _ros_out(self, relative: str, cls, topic: str, ros_type: str, to_ros: Callable[[Any], Any]):
        pub = self.ros.publisher(topic, ros_type)
        stats = self.node.stats

        def forward(msg) -> None:
            try:
                pub.publish(to_ros(msg))
            except ConvertError as exc:
                self.node.reject(relative, str(exc))
                return
            stats.event(f"ros2/out/{relative}")

        self.node.subscribe(relative, cls, forward)
        return pub

    def _twist(self, cmd: CmdVel):
        self._last_cmd_at, self._stops_left = self.node.clock.now(), self.settings.stop_repeats
        return convert.twist_from_cmd(cmd, self.settings.cmd_vel_stamped, frame_id=self.settings.base_frame)

    def _stop_when_stale(self) -> None:
        """Many base drivers keep the last Twist forever: when our cmd_vel stops (a controller that died,
        a link that dropped), the robot is sent zeros for a moment, then left to whoever commands it next."""
        if self._stops_left <= 0 or self.node.clock.now() - self._last_cmd_at <= self.settings.cmd_timeout_s:
            return
        self._stops_left -= 1
        self._cmd_pub.publish(convert.twist_from_cmd(CmdVel(v=0.0, omega=0.0, mode="stopped"),
                                                     self.settings.cmd_vel_stamped, frame_id=self.settings.base_frame))
        self.node.stats.count("stale_cmd_stops")

    def close(self) -> None:
        self.ros.close()


def build(node: Node) -> Ros2Bridge:
    return Ros2Bridge(node)
