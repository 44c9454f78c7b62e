"""ROS bags -> the (frames, states) that `wayfast dataset build` labels, so other robots' drives train TravNet.

A bag (ROS 1 `.bag`; rosbag2 directory or storage file, sqlite3 or MCAP) holds a robot's GNSS, IMU,
camera and commands, but not our estimator's `state`, which is what the labels are made of. So the
bag's messages become ours (common/ros2/convert), the estimator core is stepped over them in stamp
order with its state taken at its publish rate, as the node publishes it, and the frames and states
go to the labeling our MCAP recordings go to (dataset.build's `load`). That drives two services'
code, which is why it lives in deploy/.

Time is the messages' header stamps. A plain Twist has none and takes its bag (receive) time, which
is the same clock when the bag was recorded on the stamps' clock (wall time on a robot; a simulation's
bag needs `use_sim_time`, or TwistStamped commands). A stamp far behind the newest one starts a new
drive (a simulation reset), which the estimator starts over on, as its node does.
"""
from __future__ import annotations

import argparse
import math
import os
from collections import Counter
from functools import partial
from pathlib import Path
from typing import Callable, Optional

from mcap.records import Channel
from mcap.stream_reader import StreamReader
from rosbags.convert.converter import migrate_message
from rosbags.highlevel import AnyReader
from tqdm import tqdm

from common.messages import CmdVel, GnssFix, Imu, Message, RgbdFrame, State
from common.ros2 import convert
from common.ros2.topics import IMAGE, TWIST, Ros2Topics
from common.ros2.types import TYPESTORE, ConvertError, deserialize
from services.estimator.estimator import TractionEstimator
from services.estimator.node import commanded, state_message
from services.estimator.settings import EstimatorSettings
from services.learner import recording

FRAME_SIZE = (424, 240)  # TravNet's input, which our own recordings' frames have
NAVSATFIX = "sensor_msgs/msg/NavSatFix"
ROS_IMU = "sensor_msgs/msg/Imu"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
# Stream jitter is well under this; a stamp this far behind the newest is a clock that went back.
CLOCK_RESET_S = 2.0
# No input for this long: the states the node would publish meanwhile are stale, and the labels
# take no pose that far from a state anyway (LabelSettings.max_pose_gap_s).
IDLE_S = 1.0
_INPUT_ORDER = {CmdVel: 0, Imu: 1, GnssFix: 2}  # at one stamp, as the estimator's own synthetic streams


class BagError(recording.RecordingError):
    """A bag that cannot give a dataset: unreadable, a topic missing, or nothing on a topic converts."""


def bag_source(path: str | os.PathLike) -> Optional[Path]:
    """What the bag reader opens for `path` (the bag directory for a storage file inside one), or None
    when it is no bag: our own recordings are MCAP files too, told apart by their channels' encoding."""
    path = Path(path)
    if path.is_dir():
        return path if (path / "metadata.yaml").is_file() else None
    if path.suffix == ".bag":
        return path
    if path.suffix in (".db3", ".mcap") and (path.parent / "metadata.yaml").is_file():
        return path.parent
    if path.suffix == ".db3" or (path.suffix == ".mcap" and _first_channel_encoding(path) == "cdr"):
        return path
    return None


def _first_channel_encoding(path: Path) -> Optional[str]:
    """The message encoding of an MCAP file's first channel (read from the start: no summary needed)."""
    try:
        with open(path, "rb") as f:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Channel):
                    return record.message_encoding
    except Exception:  # any parse failure of a file that is no valid MCAP: then it is no bag either
        return None
    return None


def wanted_topics(topics: Ros2Topics) -> dict[str, tuple[str, str]]:
    """role -> (topic, ROS type) of what a dataset needs from a bag."""
    return {"gnss": (topics.gnss, NAVSATFIX), "imu": (topics.imu, ROS_IMU), "cmd_vel": (topics.cmd_vel, topics.cmd_vel_type),
            "color": (topics.color, topics.color_type), "depth": (topics.depth, IMAGE),
            "camera_info": (topics.camera_info, CAMERA_INFO), "tf_static": (topics.tf_static, TF_MESSAGE)}


class EstimatorReplay:
    """The estimator node's work over recorded inputs: each one to the core in stamp order (the stamps
    are the clock) and the state every 1 / publish_hz, as the node publishes it."""

    def __init__(self, settings: EstimatorSettings):
        self.core = TractionEstimator(settings)
        self.period = 1.0 / settings.publish_hz
        self.states: list[tuple[int, State]] = []
        self.rejected: Counter = Counter()
        self._next_publish = -math.inf

    def run(self, drives: list[list[tuple[int, Message]]]) -> list[tuple[int, State]]:
        """drives: (bag time ns, input) lists, one per stretch of clock; states as (log ns, State)."""
        for drive in drives:
            for bag_ns, msg in sorted(drive, key=lambda item: (item[1].stamp, _INPUT_ORDER[type(item[1])])):
                self._publish_until(msg.stamp, bag_ns)
                reason = self._add(msg)
                if reason:
                    self.rejected[f"{type(msg).__name__}: {reason.split(' (')[0]}"] += 1
        return self.states

    def _publish_until(self, t: float, bag_ns: int) -> None:
        if not self._next_publish - self.period <= t <= self._next_publish + IDLE_S:
            self._next_publish = t  # the first input, a clock gone back or a long silence
        while self._next_publish <= t:
            snap = self.core.snapshot(self._next_publish)
            if snap is not None:
                state = state_message(snap)
                state.header.stamp, state.header.seq = self._next_publish, len(self.states) + 1
                self.states.append((bag_ns, state))
            self._next_publish += self.period

    def _add(self, msg: Message) -> Optional[str]:
        t, seq = msg.stamp, msg.header.seq
        if isinstance(msg, CmdVel):
            return self.core.add_command(t, *commanded(msg), seq, now=t)
        if isinstance(msg, Imu):
            return self.core.add_imu(t, msg.angular_velocity, msg.roll, msg.pitch, msg.compass_yaw, seq, now=t)
        return self.core.add_gnss(t, msg.position, msg.covariance, msg.fix_quality, seq, now=t)[0]


class _Stream:
    """One topic's messages: how many came, and why those that were not used were not."""

    def __init__(self, role: str, topic: str):
        self.role, self.topic = role, topic
        self.seen = 0
        self.dropped: Counter = Counter()

    def summary(self) -> str:
        reasons = ", ".join(f"{reason} x{n}" for reason, n in self.dropped.most_common(3))
        return f"{sum(self.dropped.values())} of {self.seen} messages on {self.topic} not used ({reasons})"


class _BagReading:
    """The bag's messages turned into our inputs and RGB-D frames."""

    def __init__(self, topics: Ros2Topics, frame_size: tuple[int, int]):
        self.unstamped_cmd = topics.cmd_vel_type == TWIST
        self.datum: Optional[convert.EnuDatum] = None
        self.assembler = convert.RgbdAssembler(*frame_size)
        self.drives: list[list[tuple[int, Message]]] = [[]]
        self.frames: list[tuple[int, RgbdFrame]] = []
        self._newest = -math.inf

    def add(self, role: str, msg, ros_type: str, bag_ns: int) -> None:
        if role == "gnss":
            fix, self.datum = convert.gnss_from_navsatfix(msg, self.datum)
            self._input(fix, bag_ns)
        elif role == "imu":
            self._input(convert.imu_from_ros(msg), bag_ns)
        elif role == "cmd_vel":
            cmd = convert.cmd_from_twist(msg)
            if self.unstamped_cmd:
                cmd.header.stamp = bag_ns * 1e-9
            self._input(cmd, bag_ns)
        elif role == "color":
            self._frames(self.assembler.add_color(msg, ros_type), bag_ns)
        elif role == "depth":
            self._frames(self.assembler.add_depth(msg), bag_ns)
        elif role == "camera_info":
            self._frames(self.assembler.add_camera_info(msg), bag_ns)
        else:
            self._frames(self.assembler.add_tf_static(msg), bag_ns)

    def _frames(self, frames: list[RgbdFrame], bag_ns: int) -> None:
        self.frames.extend((bag_ns, frame) for frame in frames)

    def _input(self, msg: Message, bag_ns: int) -> None:
        if msg.stamp < self._newest - CLOCK_RESET_S:
            self.drives.append([])
            self._newest = msg.stamp
        else:
            self._newest = max(self._newest, msg.stamp)
        self.drives[-1].append((bag_ns, msg))


def load_bag(path: str | os.PathLike, topics: Ros2Topics = Ros2Topics(), settings: Optional[EstimatorSettings] = None,
             progress: bool = True, log: Callable[[str], None] = tqdm.write,
             frame_size: tuple[int, int] = FRAME_SIZE) -> tuple[list[tuple[int, RgbdFrame]], list[tuple[int, State]]]:
    """(frames, states) of a bag as recording.load gives them for our recordings, the states made by
    the estimator over the bag's GNSS, IMU and commands, the frames resized to frame_size (width, height).
    BagError when the bag cannot give them; messages that are garbage or do not convert are skipped,
    and said (`log`)."""
    path = Path(path)
    source = bag_source(path)
    if source is None:
        raise BagError(f"{path.name}: not a ROS bag (a .bag file, or a rosbag2 directory or storage file)")
    try:
        reader = AnyReader([source], default_typestore=TYPESTORE)
        reader.open()
    except Exception as exc:  # rosbags raises many kinds on a damaged or foreign file; all mean "cannot read"
        raise BagError(f"{path.name}: not a readable bag ({type(exc).__name__}: {exc})") from None
    try:
        streams = _select(reader, topics, path.name)
        reading = _read(reader, streams, _BagReading(topics, frame_size), path.name, progress, log)
    finally:
        reader.close()
    _check(reading, streams, path.name, log)
    replay = EstimatorReplay(settings or EstimatorSettings())
    states = replay.run(reading.drives)
    if replay.rejected:
        log(f"{path.name}: the estimator rejected " + ", ".join(f"{r} x{n}" for r, n in replay.rejected.most_common(3)))
    return reading.frames, states


def _select(reader: AnyReader, topics: Ros2Topics, name: str) -> dict[tuple[str, str], _Stream]:
    """(topic, type) -> stream for every role; BagError naming each role the bag does not have."""
    types_of: dict[str, set[str]] = {}
    for connection in reader.connections:
        types_of.setdefault(connection.topic, set()).add(connection.msgtype)
    streams, problems = {}, []
    for role, (topic, ros_type) in wanted_topics(topics).items():
        if ros_type in types_of.get(topic, ()):
            streams[(topic, ros_type)] = _Stream(role, topic)
        elif topic in types_of:
            problems.append(f"{role} topic {topic} is {', '.join(sorted(types_of[topic]))}, not {ros_type}")
        else:
            others = sorted(t for t, types in types_of.items() if ros_type in types)
            problems.append(f"no {role} topic {topic} ({ros_type})"
                            + (f"; {ros_type.rsplit('/', 1)[1]} is on {', '.join(others)}" if others else ""))
    if problems:
        raise BagError(f"{name}: " + "; ".join(problems) + " (name the bag's topics with --topics FILE)")
    return streams


def _read(reader: AnyReader, streams: dict[tuple[str, str], _Stream], reading: _BagReading, name: str,
          progress: bool, log: Callable[[str], None]) -> _BagReading:
    connections = [c for c in reader.connections if (c.topic, c.msgtype) in streams]
    migrations: dict = {}
    bar = tqdm(total=sum(c.msgcount for c in connections), desc=name, unit="msg", leave=False, disable=not progress)
    messages = reader.messages(connections=connections)
    while True:
        try:
            connection, bag_ns, raw = next(messages)
        except StopIteration:
            break
        except Exception as exc:  # a damaged chunk ends the readable part of the bag, as a torn recording's tail
            log(f"{name}: read up to a damaged part ({type(exc).__name__}: {exc})")
            break
        bar.update()
        stream = streams[(connection.topic, connection.msgtype)]
        stream.seen += 1
        try:
            msg = _message(reader, raw, connection.msgtype, migrations)
            reading.add(stream.role, msg, connection.msgtype, bag_ns)
        except ConvertError as exc:
            stream.dropped[exc.kind] += 1
    bar.close()
    return reading


def _message(reader: AnyReader, raw: bytes, ros_type: str, migrations: dict):
    """A bag message as a ROS 2 message object (ROS 1's become ROS 2's: CameraInfo's K is k, no seq, ...)."""
    if reader.is2:
        return deserialize(raw, ros_type)
    try:
        ros1 = reader.typestore.deserialize_ros1(raw, ros_type)
        return migrate_message(reader.typestore, TYPESTORE, ros_type, ros_type, migrations, ros1)
    except Exception as exc:  # rosbags raises SerdeError, struct.error, IndexError, ... on bad bytes
        raise ConvertError("malformed_ros1", f"{ros_type}: {type(exc).__name__}: {exc}") from exc


def _check(reading: _BagReading, streams: dict[tuple[str, str], _Stream], name: str, log: Callable[[str], None]) -> None:
    """BagError when a stream the estimator or the frames need gave nothing; partial losses are logged."""
    problems = []
    for stream in streams.values():
        if stream.dropped:
            log(f"{name}: {stream.summary()}")
        if stream.role in ("gnss", "imu", "cmd_vel") and stream.seen == sum(stream.dropped.values()):
            problems.append(f"{stream.role}: " + (stream.summary() if stream.seen else f"no messages on {stream.topic}"))
    if not reading.frames:
        camera = "; ".join(s.summary() if s.dropped else f"{s.seen} messages on {s.topic}" for s in streams.values()
                           if s.role in ("color", "depth", "camera_info", "tf_static"))
        problems.append(f"no RGB-D frame could be assembled ({camera})")
    if problems:
        raise BagError(f"{name}: " + "; ".join(problems))


def load_any(path: str | os.PathLike, topics: Ros2Topics = Ros2Topics(), settings: Optional[EstimatorSettings] = None,
             progress: bool = True, frame_size: tuple[int, int] = FRAME_SIZE):
    """dataset.build's `load` for bags and our recordings alike."""
    path = Path(path)
    if bag_source(path) is not None:
        return load_bag(path, topics, settings, progress, frame_size=frame_size)
    if path.is_dir():
        raise BagError(f"{path.name}: a folder that is no rosbag2 (it has no metadata.yaml)")
    return recording.load(path)


def register(commands, benches) -> None:
    """ROS bags in `wayfast dataset build`, whose parser services/learner/cli.py makes (a
    service package cannot reach deploy/, so deploy extends its command)."""
    build = _subcommand(commands.choices["dataset"], "build")
    build.add_argument("--topics", metavar="PROFILE_OR_FILE",
                       help="which topics of a ROS bag are what: a YAML file of common.ros2.topics.Ros2Topics "
                            "fields, or a profile with a ros2: {topics: ...} section (default: common driver topics)")
    build.set_defaults(func=cmd_dataset_build)


def _subcommand(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    # argparse keeps a parser's subcommands only in its subparsers action; there is no public lookup.
    actions = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return actions[0].choices[name]


def cmd_dataset_build(args) -> int:
    from services.learner import cli as training_cli

    try:
        topics = Ros2Topics.resolve(args.topics)
    except ValueError as exc:
        print(f"cannot build: {exc}")
        return 2
    args.recordings = _one_per_bag(training_cli.expand(args.recordings))
    args.load = partial(load_any, topics=topics, progress=not args.quiet)
    return training_cli.cmd_dataset_build(args)


def _one_per_bag(paths: list[str]) -> list[str]:
    """A rosbag2 directory's storage files become the directory, named once: it is read whole."""
    out: list[str] = []
    for p in paths:
        source = bag_source(p) if Path(p).exists() else None
        name = str(source) if source is not None and source.is_dir() else p
        if name not in out:
            out.append(name)
    return out
