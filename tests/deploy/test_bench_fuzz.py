"""`wayfast bench fuzz`: mutations that are reproducible, and a short run against the real sim stack."""
import argparse
import json
from collections import Counter

import numpy as np
import pytest

from common.codec import DecodeError, decode, encode, encoding_for
from common.messages import REGISTRY, GoalRequest, Pose3, State
from deploy.fuzz_payloads import Mutator


def test_mutations_are_seeded_and_of_every_kind():
    payload, enc = encode(State(pose=Pose3(x=1.0), covariance=np.eye(6))), encoding_for(State)
    a, b, other = (Mutator(seed, list(REGISTRY)) for seed in (3, 3, 4))
    runs = [[m.mutate(payload, enc) for _ in range(200)] for m in (a, b, other)]
    assert runs[0] == runs[1] and runs[0] != runs[2]  # the seed decides everything
    kinds = Counter(name for _, _, name in runs[0])
    assert set(kinds) == {name for name, _ in a.kinds}
    outcomes = Counter()
    for data, e, _ in runs[0]:
        try:
            decode(data, State, e)
            outcomes["valid"] += 1
        except DecodeError:
            outcomes["rejected"] += 1
    # mostly garbage the codec must refuse, some still valid (odd values the algorithm must take)
    assert outcomes["rejected"] > 100 and outcomes["valid"] > 10, outcomes


def test_document_mutations_stay_well_formed_payloads():
    m = Mutator(0, list(REGISTRY))
    payload, enc = encode(GoalRequest(action="set", x=1.0, y=2.0)), encoding_for(GoalRequest)
    doc, arrays = m._split(payload)
    assert doc["x"] == 1.0 and arrays == b""
    joined, _ = m._join(doc, arrays, enc)
    assert decode(bytes(joined), GoalRequest, enc).y == 2.0  # unpacked and packed again, unchanged
    state = encode(State(pose=Pose3(), covariance=np.eye(6)))
    doc, arrays = m._split(state)
    assert len(arrays) == 6 * 6 * 8  # the array bytes, without the document's padding
    assert np.array_equal(decode(bytes(m._join(doc, arrays, enc)[0]), State, encoding_for(State)).covariance, np.eye(6))


@pytest.mark.slow
def test_a_short_fuzz_of_the_sim_stack_crashes_and_hangs_nothing(tmp_path):
    from deploy.bench_fuzz import run

    out = tmp_path / "fuzz.json"
    args = argparse.Namespace(per_key=40, seed=1, profile="sim", model="geometric", bytes_per_s=20e6, skip=[],
                              out=str(tmp_path / "bench"), json_path=str(out))
    rc = run(args)
    report = json.loads(out.read_text())
    assert report["crashes"] == 0 and report["hangs"] == 0 and report["errors"] == 0, report
    assert rc == 0
    keys = report["keys"]
    # every service's declared inputs were found and fuzzed (the gateway's, the controller's queryable, ...)
    for key, receiver in [("sensors/imu", "estimator"), ("sensors/rgbd", "perception"), ("state", "controller"),
                          ("goal", "controller"), ("perception/model", "perception"), ("cmd_vel", "sim"),
                          ("operator/map", "gateway"), ("clock", "estimator")]:
        assert receiver in keys[key]["receivers"], (key, keys.get(key))
    assert not report["skipped"], report["skipped"]
    for key, k in keys.items():
        assert k["sent"] == 40 and k["rejected"] > 0, (key, k)  # the receivers counted what they refused
    assert not any(k.get("hang") for k in keys.values())
    assert report["http"]["server_error_count"] == 0 and report["http"]["statuses"].get("400", 0) > 0
    assert report["websocket"]["still_pushing"]
    assert report["recovered_s"] is not None, report["rates_recovered"]  # back at their rates within 30 s
