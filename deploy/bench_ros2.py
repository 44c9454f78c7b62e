"""`wayfast bench ros2`: what the ROS 2 bridge adds on each mapped topic, and one sim-ros2 mission.

This process plays both ends: a ROS 2 robot (rmw_zenoh publishers of NavSatFix, Imu, colour +
depth + CameraInfo + /tf_static at the sim's sensor rates, a /cmd_vel subscription) and the stack
(subscriptions to our sensor keys, publishers of cmd_vel and state). Between them run, each its
own process, the bridge (`python -m services.ros2`) and a plain Zenoh relay that forwards the same
bytes unchanged to `relay/...`. Both paths are timed the same way, from the send time the source
put in the message (a header stamp, or the index encoded in a command) to its arrival here, so
what the bridge adds is its latency less the relay's; both pay the same hops and processes. The
bridge's CPU share (percent of one core) is read over the same window. Then `sim-ros2` runs one
mission with the real launcher.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import psutil
import zenoh

from common import keys as K
from common.codec import DecodeError, decode, encode, encoding_for
from common.config import ZenohSettings
from common.messages import CameraInfo, CmdVel, GnssFix, Imu, Pose3, RgbdFrame, State
from common.ros2 import convert
from common.ros2.rmw import LATCHED_QOS, SENSOR_QOS, RosNode
from common.ros2.topics import Ros2Topics
from common.ros2.types import deserialize
from common.session import open_session
from common.testing import connect_zenoh, endpoint, free_port, listen_zenoh

ROBOT = "bench"
RELAY = "relay"
RATES_HZ = {"gnss": 10.0, "imu": 100.0, "rgbd": 15.0, "cmd_vel": 20.0, "state": 50.0}  # the sim's rates


def relay_main(port: int) -> None:
    """Child process: forward the ROS 2 robot's keys and our stack's keys, byte for byte, under relay/."""
    session = open_session(ZenohSettings(**connect_zenoh(port)))
    stop = threading.Event()
    subs = []
    for pattern in ("0/**", f"{K.ROOT}/{ROBOT}/{K.CMD_VEL}", f"{K.ROOT}/{ROBOT}/{K.STATE}"):
        def forward(sample: zenoh.Sample) -> None:
            session.put(f"{RELAY}/{sample.key_expr}", sample.payload, encoding=sample.encoding,
                        attachment=sample.attachment)
        subs.append(session.declare_subscriber(pattern, forward))
    session.declare_subscriber(f"{RELAY}/stop", lambda _: stop.set())
    stop.wait(600)
    session.close()


class Timings:
    def __init__(self):
        self.lock = threading.Lock()
        self.us: dict[tuple[str, str], list[float]] = defaultdict(list)

    def add(self, path: str, topic: str, sent: float) -> None:
        with self.lock:
            self.us[(path, topic)].append(1e6 * (time.time() - sent))


def _frame(rng: np.random.Generator) -> RgbdFrame:
    camera = CameraInfo(fx=308.0, fy=308.0, cx=211.5, cy=119.5, width=424, height=240)
    T = np.eye(4)
    T[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # optical axes in the base frame: z forward, x right, y down
    T[:3, 3] = [0.17, 0.0, 0.37]
    return RgbdFrame(rgb=rng.integers(0, 255, (240, 424, 3), dtype=np.uint8),
                     depth=rng.integers(300, 5000, (240, 424), dtype=np.uint16), camera=camera, T_base_camera=T)


def measure(port: int, stop: threading.Event, timings: Timings, topics: Ros2Topics) -> None:
    """Drive both ends until `stop`: ROS sensors out, our sensor keys in; our commands out, ROS /cmd_vel in."""
    session = open_session(ZenohSettings(**listen_zenoh(port)))
    keys = K.Keys(ROBOT)
    robot = RosNode(session, "bench_robot")
    rng = np.random.default_rng(0)
    frame = _frame(rng)
    datum = convert.EnuDatum(40.0656, -88.2086, 220.0)
    pubs = {"gnss": robot.publisher(topics.gnss, "sensor_msgs/msg/NavSatFix", SENSOR_QOS),
            "imu": robot.publisher(topics.imu, "sensor_msgs/msg/Imu", SENSOR_QOS),
            "color": robot.publisher(topics.color, "sensor_msgs/msg/Image", SENSOR_QOS),
            "depth": robot.publisher(topics.depth, "sensor_msgs/msg/Image", SENSOR_QOS),
            "info": robot.publisher(topics.camera_info, "sensor_msgs/msg/CameraInfo", SENSOR_QOS),
            "tf": robot.publisher(topics.tf_static, "tf2_msgs/msg/TFMessage", LATCHED_QOS)}
    sent_cmd: dict[int, float] = {}

    def ours(topic: str, cls):
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes(), cls, str(sample.encoding))
            except DecodeError:
                return
            timings.add("bridge", topic, msg.header.stamp)
        return on_sample

    def relayed_ros(topic: str, ros_type: str):
        def on_sample(sample: zenoh.Sample) -> None:
            msg = deserialize(sample.payload.to_bytes(), ros_type)
            timings.add("relay", topic, convert.stamp_s(msg.header.stamp))
        return on_sample

    def relayed_ours(topic: str, cls):
        def on_sample(sample: zenoh.Sample) -> None:
            msg = decode(sample.payload.to_bytes(), cls, str(sample.encoding))
            timings.add("relay", topic, sent_cmd.get(round(msg.v * 1e4), 0.0) if topic == "cmd_vel" else msg.header.stamp)
        return on_sample

    def cmd_arrived(msg, _received) -> None:
        index = round(msg.linear.x * 1e4)
        if index in sent_cmd:
            timings.add("bridge", "cmd_vel", sent_cmd[index])

    def odom_arrived(msg, _received) -> None:
        timings.add("bridge", "state", convert.stamp_s(msg.header.stamp))

    subs = [session.declare_subscriber(keys(K.GNSS), ours("gnss", GnssFix)),
            session.declare_subscriber(keys(K.IMU), ours("imu", Imu)),
            session.declare_subscriber(keys(K.RGBD), ours("rgbd", RgbdFrame)),
            session.declare_subscriber(f"{RELAY}/{pubs['gnss'].key}", relayed_ros("gnss", "sensor_msgs/msg/NavSatFix")),
            session.declare_subscriber(f"{RELAY}/{pubs['imu'].key}", relayed_ros("imu", "sensor_msgs/msg/Imu")),
            session.declare_subscriber(f"{RELAY}/{pubs['color'].key}", relayed_ros("rgbd", "sensor_msgs/msg/Image")),
            session.declare_subscriber(f"{RELAY}/{keys.cmd_vel}", relayed_ours("cmd_vel", CmdVel)),
            session.declare_subscriber(f"{RELAY}/{keys.state}", relayed_ours("state", State))]
    robot.subscription(topics.cmd_vel, "geometry_msgs/msg/Twist", cmd_arrived, lambda kind, reason: None)
    robot.subscription(topics.odom_out, "nav_msgs/msg/Odometry", odom_arrived, lambda kind, reason: None)
    cmd_pub = session.declare_publisher(keys.cmd_vel, encoding=zenoh.Encoding(encoding_for(CmdVel)))
    state_pub = session.declare_publisher(keys.state, encoding=zenoh.Encoding(encoding_for(State)))
    time.sleep(2.0)  # the bridge's and relay's declarations propagate
    pubs["tf"].publish(convert.tf_static_from_rgbd(frame))
    state = State(pose=Pose3(x=1.0, y=2.0, yaw=0.3), v=0.8, covariance=np.eye(6) * 0.01)
    due = {name: 0.0 for name in RATES_HZ}
    index = 0
    while not stop.is_set():
        now_m = time.monotonic()
        for name, hz in RATES_HZ.items():
            if now_m < due[name]:
                continue
            due[name] = now_m + 1.0 / hz
            t = time.time()
            if name == "gnss":
                fix = GnssFix(position=rng.normal(0, 1, 3), covariance=np.eye(3) * 1e-4)
                fix.header.stamp = t
                pubs["gnss"].publish(convert.navsatfix_from_gnss(fix, datum))
            elif name == "imu":
                imu = Imu(angular_velocity=[0, 0, 0.1], linear_acceleration=[0, 0, 9.81], roll=0, pitch=0, compass_yaw=0.3)
                imu.header.stamp = t
                pubs["imu"].publish(convert.ros_imu_from_imu(imu))
            elif name == "rgbd":
                frame.header.stamp = t
                color, depth, info = convert.ros_images_from_rgbd(frame)
                pubs["info"].publish(info)
                pubs["depth"].publish(depth)
                pubs["color"].publish(color)
            elif name == "cmd_vel":
                index += 1
                sent_cmd[index] = time.time()
                cmd = CmdVel(v=index * 1e-4, omega=0.0)
                cmd.header.stamp = t
                cmd_pub.put(encode(cmd))
            else:
                state.header.stamp = t
                state_pub.put(encode(state))
        time.sleep(0.001)
    time.sleep(0.5)
    session.put(f"{RELAY}/stop", b"")
    robot.close()
    for sub in subs:
        sub.undeclare()
    session.close()


def latency_table(timings: Timings) -> dict:
    out = {}
    for topic in RATES_HZ:
        bridge, relay = timings.us.get(("bridge", topic), []), timings.us.get(("relay", topic), [])
        if not bridge or not relay:
            out[topic] = {"added_p50_us": None, "added_p99_us": None, "relay_p50_us": None,
                          "bridge_samples": len(bridge), "relay_samples": len(relay)}
            continue
        b50, b99 = np.percentile(bridge, [50, 99])
        r50, r99 = np.percentile(relay, [50, 99])
        out[topic] = {"added_p50_us": float(b50 - r50), "added_p99_us": float(b99 - r99), "relay_p50_us": float(r50),
                      "relay_p99_us": float(r99), "bridge_p50_us": float(b50), "bridge_p99_us": float(b99),
                      "bridge_samples": len(bridge), "relay_samples": len(relay)}
    return out


def run_latency(seconds: float, startup_s: float = 90.0) -> tuple[dict, float]:
    port = free_port()
    timings, stop = Timings(), threading.Event()
    topics = Ros2Topics()
    measurer = threading.Thread(target=measure, args=(port, stop, timings, topics), daemon=True)
    measurer.start()
    time.sleep(0.5)  # this side listens; the others connect to it
    bridge = subprocess.Popen([sys.executable, "-m", "services.ros2", f"robot={ROBOT}", "clock=wall",
                               f"zenoh.connect=[{endpoint(port)}]", "zenoh.listen=[]", "log_level=WARNING"])
    relay = subprocess.Popen([sys.executable, "-m", "deploy.bench_ros2", "--relay", str(port)])
    try:
        deadline = time.monotonic() + startup_s  # both paths deliver before the window opens
        while not all(timings.us.get((path, topic)) for path in ("bridge", "relay") for topic in RATES_HZ):
            if time.monotonic() > deadline:
                raise RuntimeError(f"the bridge and the relay did not both deliver within {startup_s:.0f} s")
            time.sleep(0.2)
        proc = psutil.Process(bridge.pid)
        proc.cpu_percent(None)
        with timings.lock:
            timings.us.clear()
        time.sleep(seconds)
        cpu = proc.cpu_percent(None)
        stop.set()
        measurer.join(30.0)
    finally:
        stop.set()
        for p in (bridge, relay):
            p.terminate()
        for p in (bridge, relay):
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
    return latency_table(timings), float(cpu)


def run_mission_ros2(out: Path, model: str, rtf: float, time_limit: float) -> dict:
    from common.keys import Keys
    from deploy.launcher import Launcher, profile_on_port
    from deploy.mission import run_mission, wait_for_services

    port = free_port()
    profile = profile_on_port("sim-ros2", port, out / "sim-ros2.yaml", sim={"realtime_factor": rtf})
    log = open(out / "services.log", "w")
    launcher = Launcher(str(profile), services=["router", "sim", "ros2", "estimator", "perception", "controller"],
                        log_dir=out / "logs", console=log)
    launcher.start()
    session = open_session(ZenohSettings(**connect_zenoh(port)))
    keys = Keys("wf1")
    try:
        services = ["sim", "ros2", "estimator", "perception", "controller"]
        deadline, missing = time.monotonic() + 180, services
        while missing and time.monotonic() < deadline:
            launcher.poll()
            missing = wait_for_services(session, keys, services, timeout=2.0)
        if missing:
            return {"outcome": f"services did not come up: {missing}", "time_s": None}
        result = run_mission(session, keys, "mixed", 7, model, time_limit_s=time_limit)
        return {"outcome": result.outcome, "time_s": result.time_s, "success": result.success,
                "path_length_m": result.path_length_m, "straight_m": result.straight_m,
                "final_distance_m": result.final_distance_m, "wall_s": result.wall_s}
    finally:
        session.close()
        launcher.stop()
        log.close()


def run(args: argparse.Namespace) -> int:
    print(f"latency: {args.seconds:.0f} s at the sim's sensor rates, bridge and plain relay side by side ...", flush=True)
    topics, cpu = run_latency(args.seconds)
    print(f"\n{'topic':10s} {'bridge p50':>11s} {'p99':>9s} {'relay p50':>10s} {'p99':>9s} {'added p50':>10s} "
          f"{'p99':>9s}   (us)")
    for name, row in topics.items():
        if row["added_p50_us"] is None:
            print(f"{name:10s} no samples (bridge {row['bridge_samples']}, relay {row['relay_samples']})")
            continue
        print(f"{name:10s} {row['bridge_p50_us']:11.0f} {row['bridge_p99_us']:9.0f} {row['relay_p50_us']:10.0f} "
              f"{row['relay_p99_us']:9.0f} {row['added_p50_us']:10.0f} {row['added_p99_us']:9.0f}")
    print(f"bridge CPU: {cpu:.1f} % of one core")
    figures = {"topics": topics, "cpu_percent": cpu, "seconds": args.seconds}
    if args.mission:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        print(f"\nsim-ros2 mission (mixed seed 7, model {args.model}, real-time factor {args.rtf}) ...", flush=True)
        figures["mission"] = run_mission_ros2(out, args.model, args.rtf, args.time_limit)
        print(f"mission: {figures['mission']['outcome']} in {figures['mission']['time_s']} sim s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(figures, indent=2))
        print(f"wrote {args.json}")
    return 0


def register(benches) -> None:
    p = benches.add_parser("ros2", help="latency the ROS 2 bridge adds per topic against a plain relay; a sim-ros2 mission")
    p.add_argument("--seconds", type=float, default=20.0, help="the latency window")
    p.add_argument("--no-mission", dest="mission", action="store_false", help="latency and CPU only")
    p.add_argument("--model", default="default", help="perception model for the mission")
    p.add_argument("--rtf", type=float, default=0.5, help="the mission's sim real-time factor")
    p.add_argument("--time-limit", type=float, default=120.0, help="sim seconds for the mission")
    p.add_argument("--out", default="out/bench_ros2")
    p.add_argument("--json", type=Path, default=None)
    p.set_defaults(func=run)


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--relay", type=int, required=True, help="the bench's port")
    relay_main(parser.parse_args().relay)
