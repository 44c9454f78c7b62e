"""Every tunable of the learning pipeline, one pydantic class per step (defaults = the paper's settings)."""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field


class LabelSettings(BaseModel):
    """How a frame's label image is made from the robot's future path."""

    horizon_s: float = Field(8.0, gt=0)  # future path used per frame
    min_future_s: float = Field(1.0, ge=0)  # frames with less future path than this get no label
    pose_step_s: float = Field(0.1, gt=0)  # path poses are taken this far apart in time
    footprint_length_m: float = Field(0.54, gt=0)
    footprint_width_m: float = Field(0.32, gt=0)
    robot_height_m: float = Field(0.35, gt=0)  # seen points up to this height above the path are in the swept volume
    ground_tolerance_m: float = Field(0.05, ge=0)  # and down to this far below it
    grid_resolution_m: float = Field(0.02, gt=0)  # cell of the swept-footprint raster
    obstacle_reach_m: float = Field(0.08, ge=0)  # a stuck pose labels what stands within this of its front edge (the face)
    # Seen points of a stop's front band that decide why the robot stopped: this many standing above the
    # ground there, a face stopped it; fewer, and at least this many on the ground, the ground did.
    stop_evidence_pixels: int = Field(3, ge=1)
    # ... for a robot held in place: stuck poses for stop_min_s within stop_still_m of where they began
    # (an estimate that dips below STUCK_MU while the robot crawls through snow is no stop).
    stop_min_s: float = Field(1.0, ge=0)
    stop_still_m: float = Field(0.1, ge=0)
    max_pose_gap_s: float = Field(0.25, gt=0)  # a frame further than this from any state gets no pose
    max_jump_m: float = Field(1.0, gt=0)  # a pose step longer than this ends a segment (episode reset)
    beyond_range_margin: float = Field(0.05, ge=0)  # relative: a no-return pixel is "beyond range" past (1 - this) x the farthest return
    label_beyond_range: bool = True  # pixels without a depth return whose ground hit lies beyond the sensor's range


class DatasetSettings(BaseModel):
    fps: float = Field(2.0, gt=0)  # frames kept per second of recording
    labels: LabelSettings = Field(default_factory=LabelSettings)
    min_labeled_pixels: int = Field(50, ge=0)  # frames with fewer labeled pixels are skipped
    preview_frames: int = Field(12, ge=0)


class TrainSettings(BaseModel):
    epochs: int = Field(50, ge=1)
    batch_size: int = Field(16, ge=1)
    lr: float = Field(1e-4, gt=0)
    weight_decay: float = Field(1e-5, ge=0)
    width: int = Field(424, ge=16)  # training resolution; the checkpoint always runs at 424x240
    height: int = Field(240, ge=16)
    n_bins: int = Field(5, ge=2)  # label distribution smoothing bins over mu in [0, 1]
    val_fraction: float = Field(0.2, ge=0, lt=1)  # by recording
    variant: Literal["rgbd", "rgb"] = "rgbd"
    outputs: Literal[1, 2] = 1  # 1: mu; 2: mu and nu
    workers: int = Field(0, ge=0)
    seed: int = 0
    flip_p: float = Field(0.5, ge=0, le=1)
    jitter: float = Field(0.2, ge=0, le=1)  # brightness/contrast/saturation amplitude
    half: bool = True  # store weights as float16 (the shipped checkpoint stays small)
    pretrained: str | None = None  # local ImageNet ResNet-18 weights file (never downloaded)
    init: str | None = None  # a TravNet checkpoint to start from (fine-tuning on new data); same variant and outputs


class CollectSettings(BaseModel):
    scenario: str = "mixed"
    minutes: float = Field(10.0, gt=0)  # sim minutes of driving
    seeds: list[int] = Field(default_factory=lambda: [1, 2, 3, 4, 5])  # worlds driven in; eval uses others
    episode_s: float = Field(60.0, gt=0)  # sim seconds per episode before the next goal
    explore_fraction: float = Field(0.6, ge=0, le=1)  # episodes aimed straight across hard terrain
    model: Literal["geometric", "blind"] = "geometric"
    # controller: MPPI drives (errands with `model`, exploration with blind); teleop: collect steers
    # straight at the goal from the estimator's pose, as a person with a joystick; auto: controller if up
    driver: Literal["auto", "controller", "teleop"] = "auto"
    teleop_speed: float = Field(0.8, gt=0)  # m/s
    teleop_gain: float = Field(1.5, gt=0)  # rad/s of yaw rate per rad of heading error
    teleop_max_yaw_rate: float = Field(1.0, gt=0)
    stuck_record_s: float = Field(4.0, gt=0)  # sim seconds recorded pushing against an obstacle
    backoff_s: float = Field(2.0, ge=0)  # then reversing (not recorded) before the next episode
    rgbd_hz: float = Field(4.0, gt=0)  # frames recorded per sim second (the dataset keeps 2 fps)
    goal_tolerance: float = Field(1.0, gt=0)
    realtime_factor: float = Field(1.0, gt=0)
    startup_timeout_s: float = Field(120.0, gt=0)
    seed: int = 0
