"""`wayfast export rosbag2 run.mcap -o DIR`: one of our recordings as a rosbag2 that `ros2 bag play` and
Foxglove open (MCAP storage, CDR, standard types with their definitions and RIHS01 hashes).

Each key with a standard ROS type goes to the topic common.ros2.topics.Ros2Topics names for it:
sensors/gnss -> NavSatFix, sensors/imu -> Imu, sensors/rgbd -> color Image (rgb8), depth Image (16UC1)
and CameraInfo, with the camera extrinsic once on /tf_static (transient local, as a latched
robot_state_publisher offers it), cmd_vel -> Twist (or TwistStamped, as --topics says), state ->
Odometry, traversability -> Image (an image map) or OccupancyGrid (a BEV one), plan -> Path,
goal/status -> DiagnosticStatus, clock -> /clock. Other keys (truth, diagnostics, ...) stay out.

Our GNSS positions are local ENU; NavSatFix needs their datum: the recording's (metadata `gnss_datum`,
"lat,lon,alt") or else DEFAULT_DATUM, named in the bag's custom_data as `wayfast.gnss_datum`.
Bag time is the stamps' clock (sim time in a sim recording, which then plays against its own /clock),
as `ros2 bag record --use-sim-time` records; `wayfast dataset build` reads it back on that clock.
"""
from __future__ import annotations

import argparse
import os
from collections import Counter
from pathlib import Path
from typing import Iterator

from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, Writer
from tqdm import tqdm

from common import keys as K
from common.messages import Clock, CmdVel, GnssFix, GoalStatus, Imu, Message, Plan, RgbdFrame, State, TraversabilityMap
from common.ros2 import convert
from common.ros2.topics import IMAGE, TWIST_STAMPED, Ros2Topics
from common.ros2.types import TYPESTORE, ConvertError, serialize
from services.learner import recording

# A fixed datum (near Champaign, Illinois, where the WayFAST paper's robot drove), so that exports of
# recordings without one of their own still place every drive of a sim world at the same lat/lon.
DEFAULT_DATUM = (40.0820, -88.2260, 220.0)
DATUM_KEY = "wayfast.gnss_datum"
EXPORTED = (K.GNSS, K.IMU, K.RGBD, K.CMD_VEL, K.STATE, K.TRAVERSABILITY, K.PLAN, K.GOAL_STATUS, K.CLOCK)

_INFINITE = QosTime(9223372036, 854775807)  # rmw's infinite duration, as `ros2 bag record` writes it
_VOLATILE = Qos(QosHistory.KEEP_LAST, 10, QosReliability.RELIABLE, QosDurability.VOLATILE, _INFINITE, _INFINITE,
                QosLiveliness.AUTOMATIC, _INFINITE, False)
_LATCHED = _VOLATILE._replace(depth=1, durability=QosDurability.TRANSIENT_LOCAL)


def datum_of(metadata: dict[str, str]) -> tuple[float, float, float]:
    """(lat, lon, alt) of the recording's GNSS datum; DEFAULT_DATUM when it names none."""
    text = metadata.get("gnss_datum")
    if text is None:
        return DEFAULT_DATUM
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"gnss_datum {text!r} in the recording's metadata is not 'lat,lon,alt'") from None
    return lat, lon, alt


class RosMessages:
    """Our messages -> (topic, ROS type, ROS message) for every standard ROS message they make."""

    def __init__(self, topics: Ros2Topics, datum: convert.EnuDatum):
        self.topics = topics
        self.datum = datum
        self._extrinsic_written = False

    def of(self, msg: Message) -> list[tuple[str, str, object]]:
        t = self.topics
        if isinstance(msg, GnssFix):
            return [(t.gnss, "sensor_msgs/msg/NavSatFix", convert.navsatfix_from_gnss(msg, self.datum))]
        if isinstance(msg, Imu):
            return [(t.imu, "sensor_msgs/msg/Imu", convert.ros_imu_from_imu(msg))]
        if isinstance(msg, RgbdFrame):
            color, depth, info = convert.ros_images_from_rgbd(msg)
            # Calibration and extrinsic before the images they describe: a reader pairs images as they come.
            out = [(t.camera_info, "sensor_msgs/msg/CameraInfo", info), (t.color, IMAGE, color), (t.depth, IMAGE, depth)]
            if not self._extrinsic_written:  # the camera is fixed on the robot: latched once, as ROS drivers do
                out.insert(0, (t.tf_static, "tf2_msgs/msg/TFMessage", convert.tf_static_from_rgbd(msg)))
                self._extrinsic_written = True
            return out
        if isinstance(msg, CmdVel):
            stamped = t.cmd_vel_type == TWIST_STAMPED
            return [(t.cmd_vel, t.cmd_vel_type, convert.twist_from_cmd(msg, stamped))]
        if isinstance(msg, State):
            return [(t.odom_out, "nav_msgs/msg/Odometry", convert.odometry_from_state(msg))]
        if isinstance(msg, TraversabilityMap):
            if msg.kind == "image":
                return [(t.traversability_image, IMAGE, convert.image_from_traversability(msg))]
            return [(t.traversability_grid, "nav_msgs/msg/OccupancyGrid", convert.occupancy_from_traversability(msg))]
        if isinstance(msg, Plan):
            return [(t.plan, "nav_msgs/msg/Path", convert.path_from_plan(msg))]
        if isinstance(msg, GoalStatus):
            return [(t.goal_status, "diagnostic_msgs/msg/DiagnosticStatus", convert.status_from_goal_status(msg))]
        if isinstance(msg, Clock):
            return [(t.clock, "rosgraph_msgs/msg/Clock", convert.clock_from_time(msg.time))]
        return []


def bag_times(samples: Iterator[recording.Sample]) -> Iterator[tuple[int, recording.Sample]]:
    """Each sample with its bag time on the stamps' clock; one without a stamp is placed by its log time
    and the latest stamped sample's offset between the two clocks."""
    offset = 0
    for sample in samples:
        stamp = sample.message.time if isinstance(sample.message, Clock) else sample.message.stamp
        if stamp > 0:
            ns = int(round(stamp * 1e9))
            offset = ns - sample.log_time_ns
        else:
            ns = sample.log_time_ns + offset
        yield ns, sample


def export_rosbag2(path: str | os.PathLike, out: str | os.PathLike, topics: Ros2Topics = Ros2Topics(),
                   version: int = 9, progress: bool = True) -> dict:
    """Write the recording at `path` as a rosbag2 directory `out` (which must not exist).

    Returns {"topics": {topic: messages}, "skipped": {reason: n}, "datum": (lat, lon, alt)}."""
    path, out = Path(path), Path(out)
    datum = datum_of(recording.metadata(path))
    ros = RosMessages(topics, convert.EnuDatum(*datum))
    writer = Writer(out, version=version, storage_plugin=StoragePlugin.MCAP)
    writer.set_custom_data(DATUM_KEY, ",".join(map(str, datum)))
    connections: dict[tuple[str, str], object] = {}
    skipped, undecodable = Counter(), Counter()
    bar = tqdm(total=recording.message_count(path, EXPORTED), desc=path.name, unit="msg", disable=not progress)
    with writer:
        for bag_ns, sample in bag_times(recording.read(path, EXPORTED, errors=undecodable)):
            bar.update()
            try:
                made = ros.of(sample.message)
            except ConvertError as exc:
                skipped[f"{sample.key}: {exc.kind}"] += 1
                continue
            for topic, ros_type, msg in made:
                connection = connections.get((topic, ros_type))
                if connection is None:
                    qos = _LATCHED if ros_type == "tf2_msgs/msg/TFMessage" else _VOLATILE
                    connection = writer.add_connection(topic, ros_type, typestore=TYPESTORE, offered_qos_profiles=[qos])
                    connections[(topic, ros_type)] = connection
                writer.write(connection, bag_ns, serialize(msg, ros_type))
    bar.close()
    counts = {c.topic: writer.counts[c.id] for c in connections.values()}
    return {"topics": counts, "skipped": dict(skipped) | {f"undecodable: {k}": n for k, n in undecodable.items()},
            "datum": datum}


def register(commands, benches) -> None:
    export = commands.add_parser("export", help="write a recording in another format")
    formats = export.add_subparsers(dest="export_format", required=True, metavar="FORMAT")
    rosbag2 = formats.add_parser("rosbag2", help="a recording (MCAP) -> a rosbag2 (MCAP storage) for ros2 bag play and Foxglove")
    rosbag2.add_argument("recording")
    rosbag2.add_argument("-o", "--out", required=True, help="the bag directory to create")
    rosbag2.add_argument("--topics", metavar="PROFILE_OR_FILE",
                         help="topic names: a YAML file of Ros2Topics fields or a profile with ros2: {topics: ...}")
    rosbag2.add_argument("--bag-version", type=int, choices=(8, 9), default=9,
                         help="rosbag2 metadata version: 9 for Jazzy and later, 8 for Iron")
    rosbag2.add_argument("--quiet", action="store_true")
    rosbag2.set_defaults(func=cmd_export_rosbag2)


def cmd_export_rosbag2(args: argparse.Namespace) -> int:
    if not Path(args.recording).is_file():
        print(f"no such recording: {args.recording}")
        return 2
    if Path(args.out).exists():
        print(f"{args.out} exists; a bag is written to a new directory")
        return 2
    try:
        topics = Ros2Topics.resolve(args.topics)
        result = export_rosbag2(args.recording, args.out, topics, args.bag_version, progress=not args.quiet)
    except ValueError as exc:  # a bad --topics, or a datum in the metadata that is no datum
        print(f"cannot export: {exc}")
        return 2
    if not result["topics"]:
        print(f"nothing in {args.recording} has a ROS topic (is it a wayfast recording?); {args.out} is empty")
        return 1
    print(f"{args.out}: " + ", ".join(f"{topic} {n}" for topic, n in sorted(result["topics"].items())))
    print(f"  GNSS datum {result['datum']} (lat, lon, alt; in the bag's custom_data {DATUM_KEY})")
    for reason, n in result["skipped"].items():
        print(f"  skipped {n}: {reason}")
    return 0
