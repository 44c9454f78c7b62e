"""Every tunable of the gateway (web UI, operator commands, recorder) in one place."""
from __future__ import annotations

from typing import Optional

from pydantic import Field

from common.config import ServiceSettings


class GatewaySettings(ServiceSettings):
    host: str = "127.0.0.1"  # bind address; 0.0.0.0 to serve the field network
    port: int = Field(8080, ge=0, le=65535)  # 0 picks a free port (tests)
    # Operator token: this setting, else the WAYFAST_GATEWAY_TOKEN environment variable, else the
    # token stored in token_file (generated and printed at the first start).
    token: Optional[str] = None
    token_file: str = "~/.local/state/wayfast/gateway-token"
    session_ttl_s: float = Field(12 * 3600.0, gt=0)  # browser session cookie lifetime
    push_rate_hz: float = Field(15.0, gt=0, le=100)  # state/plan/camera updates to each browser
    offline_after_s: float = Field(1.5, gt=0)  # no state for this long (wall time): robot offline
    # Full camera frames (sensors/rgbd, ~0.5 MB each) and maps (traversability) are fine on one machine
    # or a LAN; across a field link turn this off and let the robot send its JPEG `operator/image`
    # (always used when it arrives).
    subscribe_rgbd: bool = True
    jpeg_quality: int = Field(75, ge=10, le=100)
    camera_max_width: int = Field(640, ge=64)  # larger frames are downscaled before JPEG
    max_rollouts_shown: int = Field(32, ge=0)
    # What every page is sent on connecting (a reload, a second operator): the trail driven and the
    # ground the controller saw (its `operator/map`), pasted on world tiles.
    trail_spacing: float = Field(0.1, gt=0)  # m between kept trail points
    trail_chunk: int = Field(200, ge=2)  # points per trail message; only the newest chunk is re-sent
    trail_max_points: int = Field(20000, ge=2)  # the oldest go beyond this (2 km at 0.1 m)
    ground_tile: int = Field(64, ge=8)  # cells per side of a ground tile (16 m at the route memory's 0.25 m)
    ground_max_tiles: int = Field(400, ge=1)  # the least recently updated go beyond this
    query_timeout_s: float = Field(3.0, gt=0)  # goal queries to the robot
    model_timeout_s: float = Field(30.0, gt=0)  # model list/swap (loading a checkpoint takes a while)
    max_upload_mb: float = Field(200.0, gt=0)  # checkpoint uploads
    command_history: int = Field(50, ge=1)  # recent operator commands shown in the UI
    # memory: free heap pages given back every this many wall seconds (common/memory.py says why)
    trim_heap_period_s: float = Field(60.0, gt=0)
    # Recorder (the UI's record button): keys relative to wayfast/<robot>/, truth excluded.
    record_dir: str = "recordings"
    record_keys: list[str] = Field(default_factory=lambda: ["**"])
    record_truth: bool = False
    record_on_start: bool = False  # `wayfast up --profile laptop` records from the start when set
    record_chunk_kb: int = Field(256, ge=1)
    record_queue: int = Field(2000, ge=10)  # samples waiting for the disk; more are dropped and counted
