"""`wayfast bench fuzz`: garbage on every key and queryable of the running sim stack, and on the gateway.

The sim profile's services run as the launcher runs them (each its own process, on a free port).
Each service says what the network may send it (diagnostics `detail.inputs` and `detail.queryables`:
key -> schema); the valid examples are what the stack itself publishes on those keys, recorded for a
few seconds, or built from the schema where nothing in the sim profile publishes one. Each payload
sent is a seeded mutation of an example (deploy/fuzz_payloads.py), restamped with the stack's clock
each time so that valid mutations get past staleness and order checks to the algorithm. Per key: the
payloads sent, the rejections the receiving services counted (diagnostics `rejected/<key>`),
exceptions that escaped into any service's callbacks, handlers or timers meanwhile (`errors/...`),
crashes (a service process that exited; the launcher restarts it and counts) and hangs (a queryable
that no longer answers a valid request). The gateway's HTTP endpoints get mutated JSON and raw bytes
(a 5xx is an unhandled error) and its websocket random frames. Afterwards every service must be back
at its declared rates within RECOVER_WITHIN_S (`recovered_s`; `rates_after` is the first look, right
after the last payload).
"""
from __future__ import annotations

import argparse
import json
import secrets
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import zenoh

from common import keys as K
from common.codec import DecodeError, decode, decode_any, encode, encoding_for
from common.keys import Keys
from common.messages import (REGISTRY, Clock, Diagnostics, EpisodeReply, EpisodeRequest, Estop, GoalRequest,
                             LearnerStatus, Message, ModelRequest, Plan, SimFault, WheelSpeeds)
from common.node import query
from common.testing import free_port
from deploy import fuzz_ros2 as fuzz_ros2_lib
from deploy.fuzz_payloads import Mutator
from deploy.launcher import Launcher
from deploy.mission import stack_on_free_port

# Inputs no service of the sim profile publishes: a valid example of each, to mutate.
BUILT = {Estop: lambda: Estop(engaged=False, source="fuzz"), GoalRequest: lambda: GoalRequest(action="get"),
         ModelRequest: lambda: ModelRequest(action="list"), EpisodeRequest: lambda: EpisodeRequest(action="status"),
         SimFault: lambda: SimFault(kind="gnss_loss", duration_s=0.0),
         WheelSpeeds: lambda: WheelSpeeds(commanded=np.zeros(4), measured=np.zeros(4)),
         Plan: lambda: Plan(trajectory=np.zeros((31, 3), np.float32), controls=np.zeros((31, 2), np.float32),
                            rollouts=np.zeros((4, 31, 3), np.float32), rollout_costs=np.zeros(4, np.float32)),
         # the gateway listens for a learner, which the sim stack does not run
         LearnerStatus: lambda: LearnerStatus(state="collecting", model="default")}
# A request each queryable must still answer after its fuzzing (else it hangs).
PROBES = {"goal": GoalRequest(action="get"), "perception/model": ModelRequest(action="get"),
          "sim/episode": EpisodeRequest(action="status"), "sim/fault": SimFault(kind="gnss_loss", duration_s=0.0)}
HTTP = [("POST", "/api/goal"), ("POST", "/api/goal/cancel"), ("GET", "/api/goal"), ("POST", "/api/estop"),
        ("POST", "/api/models/swap"), ("POST", "/api/models/upload"), ("POST", "/api/record"), ("GET", "/api/status"),
        ("GET", "/api/models"), ("GET", "/api/record")]
RESTAMP_AHEAD_S = 0.2  # examples are stamped this far ahead of the clock, so they are the newest (the real
# stream on the key is refused as out of order meanwhile: two publishers on one key are a fault too)
RATE_KEEP = 0.7  # after fuzzing, each declared rate at least this share of its target
RECOVERED_PERIODS = 2  # diagnostics periods in a row at their rates: the services are back
RECOVER_WITHIN_S = 30.0  # after the last payload; longer, and they did not keep up


class Diag:
    """The newest diagnostics of every service."""

    def __init__(self, session, keys: Keys):
        self.latest: dict[str, Diagnostics] = {}
        self.received: dict[str, float] = {}
        self._sub = session.declare_subscriber(keys.diagnostics("*"), self._on)

    def _on(self, sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), Diagnostics, str(sample.encoding))
        except DecodeError:
            return
        if str(sample.key_expr).rsplit("/", 1)[-1] != msg.service:
            return  # our own fuzzing of diagnostics/* (diagnostics/fuzz), or a service under another's name
        self.latest[msg.service] = msg
        self.received[msg.service] = time.monotonic()

    def counter(self, name: str) -> int:
        return sum(d.counters.get(name, 0) for d in self.latest.values())

    def counter_prefix(self, prefix: str) -> int:
        return sum(v for d in self.latest.values() for k, v in d.counters.items() if k.startswith(prefix))

    def errors(self) -> dict[str, int]:
        """Every `errors/...` counter of every service: exceptions that escaped a callback, a handler or a timer."""
        return {f"{s}:{k}": v for s, d in self.latest.items() for k, v in d.counters.items() if k.startswith("errors/")}

    def receivers(self) -> dict[str, dict]:
        """relative key -> {"schema", "services", "query"} over every service's declared inputs."""
        out: dict[str, dict] = {}
        for service, d in sorted(self.latest.items()):
            for field, query in (("inputs", False), ("queryables", True)):
                for key, schema in (d.detail.get(field) or {}).items():
                    entry = out.setdefault(key, {"schema": schema, "services": [], "query": query})
                    entry["services"].append(service)
        return out


def concrete(key: str) -> str:
    """A key a subscription to `key` (maybe with wildcards) receives."""
    return "/".join("fuzz" if chunk in ("*", "**") else chunk for chunk in key.split("/"))


def record_examples(session, keys: Keys, seconds: float) -> dict[str, tuple[bytes, str]]:
    """The newest payload and encoding the stack published on each key over `seconds`."""
    seen: dict[str, tuple[bytes, str]] = {}

    def on(sample) -> None:
        seen[keys.relative(str(sample.key_expr))] = (sample.payload.to_bytes(), str(sample.encoding))

    sub = session.declare_subscriber(keys.all, on)
    time.sleep(seconds)
    sub.undeclare()
    return seen


def example_for(key: str, schema: str, recorded: dict) -> Optional[tuple[bytes, str]]:
    cls = REGISTRY.get(schema)
    if key in recorded and recorded[key][1].endswith(schema):
        return recorded[key]
    if cls in BUILT:
        return encode(BUILT[cls]()), encoding_for(cls)
    for other, (payload, encoding) in recorded.items():  # the same schema on another key (diagnostics/*)
        if encoding.endswith(";" + schema):
            return payload, encoding
    return None


class Now:
    """The stack's clock as its `clock` key says (sim profile), else wall time."""

    def __init__(self, session, keys: Keys):
        self.time: Optional[float] = None
        self._sub = session.declare_subscriber(keys.clock, self._on)

    def _on(self, sample) -> None:
        try:
            self.time = decode(sample.payload.to_bytes(), Clock, str(sample.encoding)).time
        except DecodeError:
            pass

    def __call__(self) -> float:
        return time.time() if self.time is None else self.time


def restamped(example: tuple[bytes, str], now: float) -> bytes:
    """The example stamped `now`: a valid mutation then reaches the algorithm instead of its staleness check."""
    msg = decode_any(example[0], example[1])
    msg.header.stamp = now
    if isinstance(msg, Clock):
        msg.time = now
    return encode(msg)


def fuzz_key(session, keys: Keys, key: str, entry: dict, example: tuple[bytes, str], mutator: Mutator, n: int,
             bytes_per_s: float, probe: Optional[Message], now: Now) -> dict:
    payload, encoding = example
    target = keys(concrete(key))
    sent, replies, errors_replied, timeouts = 0, 0, 0, 0
    pause = len(payload) / bytes_per_s
    for i in range(n):
        payload = restamped(example, now() + RESTAMP_AHEAD_S + 1e-6 * i)  # each newer than the last
        data, enc, _ = mutator.mutate(payload, encoding)
        kw = {"encoding": zenoh.Encoding(enc)} if enc is not None else {}
        if entry["query"]:
            answered = False
            for r in session.get(target, payload=data, timeout=2.0, **kw):
                answered = True
                replies += r.ok is not None
                errors_replied += r.err is not None
            timeouts += not answered
        else:
            session.put(target, data, **kw)
            if pause > 1e-4:
                time.sleep(pause)
        sent += 1
    result = {"sent": sent, "receivers": entry["services"], "schema": entry["schema"]}
    if entry["query"]:
        result.update(replies=replies, error_replies=errors_replied, no_answer=timeouts)
        if probe is not None:
            answered = [r for r in session.get(target, payload=encode(probe),
                                               encoding=zenoh.Encoding(encoding_for(type(probe))), timeout=5.0)
                        if r.ok is not None]
            result["hang"] = not answered
    return result


def fuzz_http(base: str, token: str, n: int, rng: np.random.Generator) -> dict:
    """Mutated JSON and raw bytes on each endpoint; counts by status, and 5xx (unhandled) separately."""
    odd = [None, 2 ** 70, -1, float("nan"), "x" * 5000, [], {"a": {"b": [1, None]}}, True, "", 1e308]
    fields = ["x", "y", "tolerance", "engaged", "reason", "name", "recording", "checkpoint"]
    statuses: dict[str, int] = {}
    server_errors, unreachable = [], 0
    for i in range(n):
        method, path = HTTP[i % len(HTTP)]
        headers = {"Authorization": f"Bearer {token}"} if rng.random() < 0.9 else {}
        kind = int(rng.integers(3))
        if kind == 0:
            body = json.dumps({fields[int(rng.integers(len(fields)))]: odd[int(rng.integers(len(odd)))]
                               for _ in range(int(rng.integers(0, 4)))}).encode()
            headers["Content-Type"] = "application/json"
        elif kind == 1:
            body = rng.bytes(int(rng.integers(0, 512)))
            headers["Content-Type"] = ["application/json", "multipart/form-data; boundary=x", "text/plain"][i % 3]
        else:
            body = json.dumps(odd[int(rng.integers(len(odd)))]).encode()
            headers["Content-Type"] = "application/json"
        query = "?" + rng.bytes(8).hex() + "=%00%ff" if rng.random() < 0.2 else ""
        request = urllib.request.Request(base + path + query, data=body if method == "POST" else None,
                                         headers=headers, method=method)
        try:
            with urllib.request.urlopen(request, timeout=10) as r:
                status = r.status
        except urllib.error.HTTPError as exc:
            status = exc.code
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            unreachable += 1
            continue
        statuses[str(status)] = statuses.get(str(status), 0) + 1
        if status >= 500 and status != 502:  # 502: the robot side answered with an error, as designed
            server_errors.append(f"{method} {path}: {status}")
    return {"sent": n, "statuses": statuses, "server_errors": server_errors[:20], "server_error_count": len(server_errors),
            "unreachable": unreachable}


def fuzz_websocket(base: str, token: str, n: int, rng: np.random.Generator) -> dict:
    import asyncio

    import aiohttp

    async def go() -> dict:
        closed_early = 0
        async with aiohttp.ClientSession(headers={"Authorization": f"Bearer {token}"}) as http:
            ws = await http.ws_connect(base.replace("http", "ws") + "/ws")
            for i in range(n):
                if ws.closed:
                    closed_early += 1
                    ws = await http.ws_connect(base.replace("http", "ws") + "/ws")
                if i % 2:
                    await ws.send_bytes(rng.bytes(int(rng.integers(0, 4096))))
                else:
                    await ws.send_str(rng.bytes(int(rng.integers(0, 256))).hex())
            await asyncio.sleep(0.5)
            got = await ws.receive(timeout=5.0)  # still pushing to us
            alive = got.type in (aiohttp.WSMsgType.TEXT, aiohttp.WSMsgType.BINARY)
            await ws.close()
        return {"sent": n, "reconnects": closed_early, "still_pushing": alive}

    return asyncio.run(go())


def rates_ok(diag: Diag) -> dict[str, dict]:
    """Each service's declared rates against their targets, now."""
    out = {}
    for service, d in sorted(diag.latest.items()):
        targets = d.detail.get("rate_targets_hz") or {}
        rates = {k: round(d.rates_hz.get(k, 0.0), 1) for k in targets}
        out[service] = {"rates_hz": rates, "targets_hz": targets,
                        "ok": all(rates[k] >= RATE_KEEP * t for k, t in targets.items()),
                        "diagnostics_age_s": round(time.monotonic() - diag.received[service], 1)}
    return out


def recovery(diag: Diag, after: dict[str, dict]) -> tuple[Optional[float], dict[str, dict]]:
    """Seconds past the first look (`after`) until every service is at its rates, held over
    RECOVERED_PERIODS diagnostics periods in a row (0 when it already was), and the rates then; None
    if not within RECOVER_WITHIN_S. On two shared cores a service may still be working off the flood
    right after it: a robot that survives a flood is one that is back at its rates soon after, which
    one look cannot tell."""
    t0 = time.monotonic()
    seen, rates = dict(diag.received), after
    back_since: Optional[float] = t0 if all(v["ok"] for v in after.values()) else None
    kept = 1 if back_since is not None else 0
    while kept < RECOVERED_PERIODS and time.monotonic() - t0 < RECOVER_WITHIN_S:
        time.sleep(0.2)
        if any(diag.received.get(s, 0.0) <= t for s, t in seen.items()):
            continue  # a service has not published its next period yet
        seen, rates = dict(diag.received), rates_ok(diag)
        if all(v["ok"] for v in rates.values()):
            back_since, kept = back_since if kept else time.monotonic(), kept + 1
        else:
            back_since, kept = None, 0
    if kept < RECOVERED_PERIODS:
        return None, rates
    return round(back_since - t0, 1), rates


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    web_port, token = free_port(), secrets.token_urlsafe(12)
    with stack_on_free_port(args.profile, out, perception={"model": args.model},
                            gateway={"port": web_port, "token": token, "record_dir": str(out / "recordings")}) as (
            launcher, session, keys):
        diag = Diag(session, keys)
        time.sleep(3.0)  # a diagnostics period or two: every service's inputs known, rates settled
        report = fuzz_stack(args, launcher, session, keys, diag, f"http://127.0.0.1:{web_port}", token)
    print_report(report)
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(report, indent=2))
    return 0 if report["crashes"] == 0 and report["hangs"] == 0 and report["errors"] == 0 else 1


def fuzz_stack(args, launcher: Launcher, session, keys: Keys, diag: Diag, base: str, token: str) -> dict:
    receivers = diag.receivers()
    now = Now(session, keys)
    recorded = record_examples(session, keys, 3.0)
    before = rates_ok(diag)
    mutator = Mutator(args.seed, list(REGISTRY))
    rng = np.random.default_rng(args.seed)
    results: dict[str, dict] = {}
    skipped: dict[str, str] = {}
    restarts0 = {c.name: c.restarts for c in launcher.children}

    def measured(rejections: Callable[[], int], fuzz: Callable[[], dict]) -> dict:
        """fuzz(), then what the receivers counted and which services crashed meanwhile."""
        nonlocal restarts0
        rejected, errors = rejections(), diag.errors()
        t0 = time.monotonic()
        r = fuzz()
        time.sleep(2.5)  # the receivers' next diagnostics carry the counts
        launcher.poll()
        r.update(seconds=round(time.monotonic() - t0, 1), rejected=rejections() - rejected,
                 errors={k: v - errors.get(k, 0) for k, v in diag.errors().items() if v > errors.get(k, 0)},
                 crashed=[c.name for c in launcher.children if c.restarts > restarts0[c.name]])
        restarts0 = {c.name: c.restarts for c in launcher.children}
        return r

    # The clock last but one: every service's time depends on it. The sim's faults last: a mutation that
    # stays valid injects one, and the episode reset after them clears them all.
    order = sorted(receivers.items(), key=lambda item: (item[0] == K.SIM_FAULT, item[0] == K.CLOCK, item[0]))
    ros2_results: Optional[dict[str, dict]] = None
    for i, (key, entry) in enumerate(order):
        if key == K.SIM_FAULT:  # the ROS 2 topics before the faults, on a sim that still runs as it should
            ros2_results = fuzz_ros2(args, session, diag, now, measured, skipped)
        if key in args.skip:
            skipped[key] = "--skip"
            continue
        example = example_for(key, entry["schema"], recorded)
        if example is None:
            skipped[key] = f"no example of {entry['schema']}"
            continue
        r = measured(lambda: diag.counter(f"rejected/{key}"),
                     lambda: fuzz_key(session, keys, key, entry, example, mutator, args.per_key, args.bytes_per_s,
                                      PROBES.get(key), now))
        results[key] = r
        print(f"[{i + 1}/{len(receivers)}] {key}: {r['sent']} sent, {r['rejected']} rejected by "
              f"{', '.join(entry['services'])}, errors {r['errors'] or 'none'}, crashed {r['crashed'] or 'none'}"
              + (f", hang {r['hang']}" if "hang" in r else ""), flush=True)
    if ros2_results is None:
        ros2_results = fuzz_ros2(args, session, diag, now, measured, skipped)
    if K.SIM_FAULT in results:
        query(session, keys(K.SIM_EPISODE), EpisodeRequest(action="reset"), EpisodeReply, timeout=60.0)
        time.sleep(3.0)  # the estimator starts over on the new episode
    http = fuzz_http(base, token, args.per_key, rng)
    print(f"gateway HTTP: {http['sent']} requests, statuses {http['statuses']}, {http['server_error_count']} 5xx", flush=True)
    websocket = fuzz_websocket(base, token, min(args.per_key, 2000), rng)
    print(f"gateway websocket: {websocket}", flush=True)
    time.sleep(4.0)  # rates over a diagnostics period after the last payload
    launcher.poll()
    after = rates_ok(diag)
    recovered_s, recovered = recovery(diag, after)
    every = [*results.values(), *ros2_results.values()]
    crashes = sum(len(r["crashed"]) for r in every) + sum(c.restarts > restarts0[c.name] for c in launcher.children)
    return {"per_key": args.per_key, "seed": args.seed, "keys": results, "ros2_topics": ros2_results,
            "skipped": skipped, "http": http, "websocket": websocket, "rates_before": before, "rates_after": after,
            "crashes": crashes, "hangs": sum(bool(r.get("hang")) for r in results.values()),
            "errors": sum(sum(r["errors"].values()) for r in every) + http["server_error_count"],
            "rates_recovered": recovered, "recovered_s": recovered_s,
            "services_keep_up": recovered_s is not None,
            "payloads": sum(r["sent"] for r in every) + http["sent"] + websocket["sent"]}


def fuzz_ros2(args, session, diag: Diag, now: Now, measured, skipped: dict) -> dict[str, dict]:
    """Every ROS 2 topic the bridge takes (none outside the ROS 2 profiles), /clock last."""
    topics, domain = fuzz_ros2_lib.ros2_receivers(diag.latest)
    if not topics:
        return {}
    recorded = fuzz_ros2_lib.record_examples(session, domain, 3.0)
    mutator = fuzz_ros2_lib.RosMutator(args.seed)
    results = {}
    for i, (topic, entry) in enumerate(sorted(topics.items(), key=lambda item: (item[0] == "/clock", item[0]))):
        name = f"ros2:{topic}"
        example = fuzz_ros2_lib.example_for(topic, entry["type"], domain, recorded, now())
        if name in args.skip or example is None:
            skipped[name] = "--skip" if name in args.skip else f"nothing published {entry['type']} to start from"
            continue
        r = measured(lambda: diag.counter_prefix(f"rejected/ros2{topic}/"),
                     lambda: fuzz_ros2_lib.fuzz_topic(session, domain, topic, entry["type"], example, mutator,
                                                      args.per_key, args.bytes_per_s, now, RESTAMP_AHEAD_S))
        r["receivers"] = entry["services"]
        results[topic] = r
        print(f"[ros2 {i + 1}/{len(topics)}] {topic} ({entry['type']}): {r['sent']} sent, {r['rejected']} rejected, "
              f"errors {r['errors'] or 'none'}, crashed {r['crashed'] or 'none'}", flush=True)
    return results


def print_report(r: dict) -> None:
    print(f"\n{'key':<28} {'sent':>7} {'rejected':>9} {'errors':>7}  receivers / crashed / hang")
    for key, k in r["keys"].items():
        print(f"{key:<28} {k['sent']:>7} {k['rejected']:>9} {sum(k['errors'].values()):>7}  {','.join(k['receivers'])}"
              f" / {','.join(k['crashed']) or '-'} / {k.get('hang', '-')}")
    for topic, k in r["ros2_topics"].items():
        print(f"{'ros2:' + topic:<28} {k['sent']:>7} {k['rejected']:>9} {sum(k['errors'].values()):>7}  "
              f"{','.join(k['receivers'])} / {','.join(k['crashed']) or '-'} / -")
    for key, why in r["skipped"].items():
        print(f"{key:<28} skipped: {why}")
    behind = ', '.join(s for s, v in r['rates_after'].items() if not v['ok']) or 'none'
    back = (f"back at their rates {r['recovered_s']:.1f} s later" if r["recovered_s"] is not None else
            f"not back at their rates within {RECOVER_WITHIN_S:g} s "
            f"({', '.join(s for s, v in r['rates_recovered'].items() if not v['ok'])})")
    print(f"crashes {r['crashes']}, hangs {r['hangs']}, unhandled errors {r['errors']}; behind their rates right "
          f"after the last payload: {behind}; {back}")


def register(benches) -> None:
    p = benches.add_parser("fuzz", help="mutated payloads on every key and queryable of the sim stack and on the "
                                        "gateway: rejections, errors, crashes, hangs")
    p.add_argument("--per-key", type=int, default=10000, help="payloads per key, queryable and HTTP endpoint set")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--profile", default="sim")
    p.add_argument("--model", default="geometric", help="perception model (the shipped TravNet: default)")
    p.add_argument("--bytes-per-s", type=float, default=20e6, help="pace of the puts on a key, in payload bytes")
    p.add_argument("--skip", nargs="*", default=[], help="keys not to fuzz (relative, as the services declare them)")
    p.add_argument("--out", default="out/bench_fuzz")
    p.add_argument("--json", dest="json_path")
    p.set_defaults(func=run)
