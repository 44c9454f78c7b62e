"""`wayfast bench fuzz-coverage --seeds RECORDING.mcap`: coverage-guided fuzzing of the decoders that
every payload from the network goes through, with atheris (libFuzzer for Python).

`bench fuzz` sends seeded mutations to the running services and watches them; this goes deeper into
fewer places: it runs the decoders in-process, instrumented, and keeps every input that reaches code
no earlier input reached, so it finds the one byte pattern a blind mutator would need millions of
tries for. The decoders, each only allowed to refuse in its own way:
- ours (common/codec.py): a payload and the encoding it came with -> a message, or DecodeError;
- a ROS 2 message (common/ros2: CDR of the type it names, then the bridge's conversion,
  services/ros2/bridge.Inbound, then our encoding of what it made) -> a message, or ConvertError.
Anything else that escapes is a finding: libFuzzer stops, and writes the input to `crash-<sha1>` in
the artifacts folder (reproduce it with `python -m deploy.fuzz_coverage --seeds S CRASH_FILE`).

The seeds are what a robot sent: mcap files, gateway recordings (our encoding) or ROS 2 bags in mcap
storage (CDR; `wayfast export rosbag2` makes one of a recording). Each channel gives its smallest message. A fuzz input is one byte choosing the
channel's decoder, then the payload.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

from mcap.reader import make_reader

CDR = "cdr"
MAX_LEN = 1 << 20  # bytes of a fuzz input: a 424x240 RGB-D frame is about 0.5 MB
# The ROS 2 types the bridge takes, and the Inbound conversions each goes through.
ROS2_INBOUND: dict[str, tuple[str, ...]] = {
    "sensor_msgs/msg/NavSatFix": ("gnss",),
    "sensor_msgs/msg/Imu": ("imu",),
    "sensor_msgs/msg/Image": ("color", "depth"),
    "sensor_msgs/msg/CompressedImage": ("color",),
    "sensor_msgs/msg/CameraInfo": ("camera_info",),
    "tf2_msgs/msg/TFMessage": ("tf_static",),
    "nav_msgs/msg/Odometry": ("wheels_from_odometry",),
    "sensor_msgs/msg/JointState": ("wheels_from_joint_state",),
    "geometry_msgs/msg/PoseStamped": ("goal",),
    "std_msgs/msg/Bool": ("estop",),
    "geometry_msgs/msg/Twist": ("cmd",),
    "geometry_msgs/msg/TwistStamped": ("cmd",),
}


@dataclass(frozen=True)
class Seed:
    decoder: str  # "wayfast" or "ros2"
    name: str  # our encoding, or the ROS type
    topic: str
    payload: bytes


def seeds_from(paths: list[str]) -> list[Seed]:
    """Seeds of every mcap file named, or inside a folder named (a rosbag2 in mcap storage)."""
    files: list[Path] = []
    for path in map(Path, paths):
        found = sorted(path.glob("*.mcap")) if path.is_dir() else [path]
        if not found:
            raise ValueError(f"{path}: a folder with no .mcap file in it")
        files += found
    return [seed for f in files for seed in seeds_from_mcap(f)]


def seeds_from_mcap(path: str | os.PathLike) -> list[Seed]:
    """The smallest message of each channel that one of the decoders takes, in channel order."""
    from common.codec import MIME  # not at the top: the fuzzing process instruments common first

    smallest: dict[int, Seed] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        try:
            summary = reader.get_summary()
        except Exception as exc:  # the mcap library raises its own kinds for a file still being written
            raise ValueError(f"{path} is not a whole mcap file: {type(exc).__name__}: {exc}") from exc
        if summary is None:
            raise ValueError(f"{path} has no mcap summary (a torn file?)")
        decoders: dict[int, tuple[str, str]] = {}
        for cid, ch in summary.channels.items():
            schema = summary.schemas.get(ch.schema_id)
            if ch.message_encoding.startswith(MIME + ";"):
                decoders[cid] = ("wayfast", ch.message_encoding)
            elif ch.message_encoding == CDR and schema is not None and schema.name in ROS2_INBOUND:
                decoders[cid] = ("ros2", schema.name)
        for _, channel, message in reader.iter_messages():
            if channel.id not in decoders or len(message.data) > MAX_LEN - 1:
                continue
            best = smallest.get(channel.id)
            if best is None or len(message.data) < len(best.payload):
                decoder, name = decoders[channel.id]
                smallest[channel.id] = Seed(decoder, name, channel.topic, bytes(message.data))
    return [smallest[cid] for cid in sorted(smallest)]


class Decoders:
    """One input -> the decoder its first byte picks, run on the rest. Raises only what is a finding."""

    def __init__(self, seeds: list[Seed]):
        # Imported here so that atheris can instrument them first (see main).
        from common import codec
        from common.ros2 import types as ros2_types
        from services.ros2.bridge import Inbound
        from services.ros2.settings import Ros2Settings

        self._codec, self._ros2, self._inbound, self._settings = codec, ros2_types, Inbound, Ros2Settings()
        self.seeds = seeds
        self._run: list[Callable[[bytes], None]] = [
            self._wayfast(s.name) if s.decoder == "wayfast" else self._ros2_message(s.name) for s in seeds]

    def __call__(self, data: bytes) -> None:
        if len(data) < 1 or not self._run:
            return
        self._run[data[0] % len(self._run)](data[1:])

    def _wayfast(self, encoding: str) -> Callable[[bytes], None]:
        codec = self._codec

        def run(payload: bytes) -> None:
            try:
                codec.decode_any(payload, encoding)
            except codec.DecodeError:
                pass
        return run

    def _ros2_message(self, ros_type: str) -> Callable[[bytes], None]:
        codec, types = self._codec, self._ros2

        def run(payload: bytes) -> None:
            try:
                msg = types.deserialize(payload, ros_type)
            except types.ConvertError:
                return
            for method in ROS2_INBOUND[ros_type]:
                inbound = self._inbound(self._settings)  # fresh: the stamp order of one input decides nothing
                try:
                    out = getattr(inbound, method)(msg)
                except types.ConvertError:
                    continue
                for ours in out if isinstance(out, list) else [out]:
                    codec.encode(ours)  # what the bridge publishes must encode
        return run


def main(argv: Optional[list[str]] = None) -> None:
    """The fuzzing process: `python -m deploy.fuzz_coverage --seeds S [libFuzzer flags] [CORPUS | CRASH]`."""
    import atheris

    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--seeds", required=True, action="append")
    args, libfuzzer = parser.parse_known_args(argv)
    with atheris.instrument_imports(include=["common", "services.ros2"]):
        import common.codec  # noqa: F401  (instrumented now, used by Decoders)
        import common.messages  # noqa: F401
        import common.ros2.convert  # noqa: F401
        import common.ros2.types  # noqa: F401
        import services.ros2.bridge  # noqa: F401
    decoders = Decoders(seeds_from(args.seeds))
    print(f"decoders: {len(decoders.seeds)} ({', '.join(s.topic for s in decoders.seeds)})", flush=True)
    atheris.Setup([sys.argv[0], *libfuzzer], decoders)
    atheris.Fuzz()


# libFuzzer's report lines: "#4096 pulse cov: 812 ft: 1903 corp: 95/21Kb ...", "Done 20000 runs in 41 second(s)".
_STATS = re.compile(r"^#(\d+)\s+(INITED|NEW|REDUCE|pulse|DONE)\s+cov: (\d+) ft: (\d+)(?: corp: (\d+)/)?")
_DONE = re.compile(r"^Done (\d+) runs in (\d+) second")
_ARTIFACT = re.compile(r"Test unit written to (\S+)")


def _uncaught(lines: list[str]) -> Optional[str]:
    """The last line of the traceback atheris prints for an uncaught exception ("KeyError: 'frame'")."""
    start = next((i for i, line in enumerate(lines) if "Uncaught Python exception" in line), None)
    if start is None:
        return None
    block = []
    for line in lines[start + 1:]:
        if line.startswith("=="):
            break
        if line.strip():
            block.append(line.strip())
    return block[-1] if block else None


def summarize(output: str, rc: int) -> dict:
    """The run's figures from libFuzzer's output: runs, coverage when it started and at the end, findings."""
    stats = [m.groups() for m in map(_STATS.match, output.splitlines()) if m]
    inited = next((s for s in stats if s[1] == "INITED"), None)
    last = stats[-1] if stats else None
    done = next((m for m in map(_DONE.match, output.splitlines()) if m), None)
    return {
        "runs": int(done.group(1)) if done else (int(last[0]) if last else 0),
        "seconds": int(done.group(2)) if done else None,
        "coverage_seeds": int(inited[2]) if inited else None,
        "coverage": int(last[2]) if last else None,
        "features": int(last[3]) if last else None,
        "corpus": int(last[4]) if last and last[4] else None,
        "findings": _ARTIFACT.findall(output),
        "exception": _uncaught(output.splitlines()),
        "rc": rc,
    }


def run(args: argparse.Namespace) -> int:
    try:
        seeds = seeds_from(args.seeds)
    except (OSError, ValueError) as exc:
        print(f"fuzz-coverage: {exc}", file=sys.stderr)
        return 2
    if not seeds:
        print(f"{' '.join(args.seeds)}: no channel any decoder takes (our encoding, or CDR of {len(ROS2_INBOUND)} ROS types)",
              file=sys.stderr)
        return 2
    if len(seeds) > 256:  # an input's first byte picks its decoder
        print(f"fuzz-coverage: {len(seeds)} channels to fuzz, at most 256 in one run: name fewer seed files",
              file=sys.stderr)
        return 2
    artifacts = Path(args.artifacts)
    artifacts.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as corpus:
        for i, seed in enumerate(seeds):
            Path(corpus, f"seed-{i:03d}").write_bytes(bytes([i]) + seed.payload)
        cmd = [sys.executable, "-m", "deploy.fuzz_coverage", *(f"--seeds={p}" for p in args.seeds), f"-runs={args.runs}",
               f"-seed={args.seed}", f"-max_len={MAX_LEN}", f"-rss_limit_mb={args.rss_limit_mb}",
               f"-artifact_prefix={artifacts}/", "-print_final_stats=1", corpus]
        if args.max_seconds:
            cmd.insert(-1, f"-max_total_time={args.max_seconds}")
        print(f"fuzzing {len(seeds)} decoders from {' '.join(args.seeds)} ({args.runs} runs)", flush=True)
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if re.match(r"#\d+\s+(INITED|pulse|DONE)", line) or line.startswith(("decoders:", "===", "Done")) or "Test unit" in line:
                print(f"  {line.rstrip()}", flush=True)
        rc = proc.wait()
    report = {"seeds": list(args.seeds), "decoders": [{"decoder": s.decoder, "name": s.name, "topic": s.topic}
                                                          for s in seeds], **summarize("".join(lines), rc)}
    print(f"fuzz-coverage: {report['runs']} runs, coverage {report['coverage_seeds']} -> {report['coverage']}, "
          f"{len(report['findings'])} finding(s) {report['findings'] or ''}")
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(report, indent=2))
    return 1 if report["findings"] or rc != 0 else 0


def register(benches) -> None:
    p = benches.add_parser("fuzz-coverage", help="coverage-guided fuzzing (atheris) of our decoders and the ROS 2 "
                                                 "bridge's, seeded from a recording or a ROS 2 bag (mcap)")
    p.add_argument("--seeds", required=True, nargs="+",
                   help="mcap files or rosbag2 folders (mcap storage): gateway recordings, ROS 2 bags")
    p.add_argument("--runs", type=int, default=100000, help="inputs to try")
    p.add_argument("--max-seconds", type=int, default=0, help="stop after this long as well (0: runs only)")
    p.add_argument("--seed", type=int, default=0, help="libFuzzer's random seed")
    p.add_argument("--rss-limit-mb", type=int, default=4096, help="an input that takes more memory is a finding")
    p.add_argument("--artifacts", default="out/fuzz_coverage", help="where a finding's input is written")
    p.add_argument("--json", dest="json_path")
    p.set_defaults(func=run)


if __name__ == "__main__":
    main()
