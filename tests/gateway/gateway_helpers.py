import contextlib
import math
import threading
import time

import numpy as np

from common import keys as K
from common.config import ServiceSettings
from common.messages import (Estop, GoalReply, GoalRequest, GoalStatus, Imu, ModelInfo, ModelReply, ModelRequest,
                             Pose3, State)
from common.node import Node


def wait_until(predicate, timeout=5.0, period=0.02):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period)
    return predicate()


def make_state(x=0.0, y=0.0, yaw=0.0, mu=0.8, nu=0.9):
    return State(pose=Pose3(x=x, y=y, yaw=yaw), v=0.5, mu=mu, nu=nu, covariance=np.eye(6))


def make_imu():
    return Imu(angular_velocity=np.zeros(3), linear_acceleration=np.array([0.0, 0.0, 9.81]),
               roll=0.0, pitch=0.0, compass_yaw=0.1)


TOKEN = "test-operator-token"


class FakeRobot:
    """A small stand-in for the controller and perception sides: real Zenoh queryables and publishers.

    It serves `goal` (set/cancel/get, goals farther than 1 km rejected), publishes `goal/status`
    on change, keeps the e-stops it hears and latches them as the controller does (`estop/state` at
    2 Hz while `estop_state_on` is set, and on change), and serves `perception/model` (list/swap, checkpoints kept).
    """

    def __init__(self, zenoh: dict):
        self.node = Node("robot", ServiceSettings(zenoh=zenoh))
        self.lock = threading.Lock()
        self.status = GoalStatus(status="idle")
        self.requests: list[GoalRequest] = []
        self.estops: list[Estop] = []
        self.model_requests: list[ModelRequest] = []
        self.models = [ModelInfo(name="geometric", kind="builtin"), ModelInfo(name="travnet", kind="checkpoint")]
        self.active = self.models[0]
        self.state_pub = self.node.publisher(K.STATE, State)
        self.status_pub = self.node.publisher(K.GOAL_STATUS, GoalStatus)
        self.node.queryable(K.GOAL, GoalRequest, self._goal)
        self.node.queryable(K.PERCEPTION_MODEL, ModelRequest, self._model)
        self.latched = Estop(engaged=False, source="controller")
        self.estop_state_pub = self.node.publisher(K.ESTOP_STATE, Estop)
        self.estop_state_on = threading.Event()  # cleared: the periodic report stops, as from a silent controller
        self.estop_state_on.set()
        self.node.subscribe(K.ESTOP, Estop, self._estop)
        self.node.every(0.5, self._report_estop, name="estop_state", wall=True)

    def _report_estop(self) -> None:
        if self.estop_state_on.is_set():
            self.estop_state_pub.put(self.latched.model_copy())

    def _estop(self, msg: Estop) -> None:
        self.estops.append(msg)
        changed = msg.engaged != self.latched.engaged
        self.latched = Estop(engaged=msg.engaged, source=msg.source, reason=msg.reason)
        if changed:
            self.estop_state_pub.put(self.latched.model_copy())

    def _goal(self, req: GoalRequest) -> GoalReply:
        with self.lock:
            self.requests.append(req)
            if req.action == "set":
                if req.x is None or req.y is None or math.hypot(req.x, req.y) > 1000:
                    return GoalReply(accepted=False, reason="goal outside the 1 km work area", status=self.status)
                self.status = GoalStatus(status="active", goal_x=req.x, goal_y=req.y, distance=math.hypot(req.x, req.y))
            elif req.action == "cancel":
                self.status = GoalStatus(status="canceled", goal_x=self.status.goal_x, goal_y=self.status.goal_y)
            status = self.status.model_copy()
        self.status_pub.put(status.model_copy())
        return GoalReply(accepted=True, status=status)

    def _model(self, req: ModelRequest) -> ModelReply:
        self.model_requests.append(req)
        if req.action == "swap":
            if req.checkpoint is not None:
                self.active = ModelInfo(name=req.name or "uploaded", kind="checkpoint", card={"bytes": len(req.checkpoint)})
                self.models.append(self.active)
            else:
                found = [m for m in self.models if m.name == req.name]
                if not found:
                    return ModelReply(ok=False, error=f"no model {req.name!r}", active=self.active, models=self.models)
                self.active = found[0]
        return ModelReply(ok=True, active=self.active, models=self.models)

    def close(self):
        self.node.close()


@contextlib.contextmanager
def running_gateway(zenoh: dict, tmp_path, **overrides):
    from services.gateway.node import Gateway
    from services.gateway.settings import GatewaySettings

    fields = dict(port=0, token=TOKEN, token_file=str(tmp_path / "token"), record_dir=str(tmp_path / "recordings"))
    settings = GatewaySettings(zenoh=zenoh, **{**fields, **overrides})
    node = Node("gateway", settings)
    gateway = None
    try:
        gateway = Gateway(node, settings)
        yield gateway
    finally:
        if gateway is not None:
            gateway.close()
        node.close()
