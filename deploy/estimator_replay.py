"""The estimator core against the MuJoCo physics in one process, over many sensor-noise draws.

sim_accuracy runs the sim and the estimator as services, so each run is one draw of the sensor
noise and of the processes' timing. Here the same lanes are driven with the sim's world and the
estimator core stepped in lockstep (the sim's clock, IMU and GNSS rates; 40 Hz lane-holding
commands), once per noise seed: deterministic, about 10 s a draw, and what the settling figure's
spread over draws is measured with. It evaluates the algorithm, not the deployment.

It drives two services' code in one process (the sim's world, the estimator's core), so it lives in
deploy/, not in either service; `wayfast bench estimator --noise-seeds N` runs it.
"""
from __future__ import annotations

from typing import Callable, Iterable, Optional

import numpy as np

from common.messages import Pose3
from common.robot_model import wrap_angle
from services.estimator.estimator import TractionEstimator
from services.estimator.bench import SETTLE_LIMIT_S
from services.estimator.settings import EstimatorSettings
from services.estimator.sim_accuracy import DEFAULT_LANES, SimUnavailable, choose_lane, figures_of_runs

STANDING_S = 1.0  # the estimator gets its first fixes before the robot moves, as after an episode reset
COMMAND_PERIOD_S = 0.025


def drive_lane(settings: EstimatorSettings, scenario: str, seed: int, noise_seed: int, *, speed: float = 0.8,
               compass_offset: float = 0.35, max_slope_deg: Optional[float] = None) -> tuple[str, float, list[tuple]]:
    """One lane: (name, drive start, rows as sim_accuracy's _Recorder.take_rows gives them); max_slope_deg
    is the world's relief (None: the sim's default)."""
    from services.sim.settings import SimSettings
    from services.sim.world import SimWorld

    relief = {} if max_slope_deg is None else {"max_slope_deg": max_slope_deg}
    sim = SimSettings(scenario=scenario, seed=seed, render=False, compass_offset=compass_offset, **relief)
    world = SimWorld(scenario, seed, sim, render=False)
    tick = 1.0 / sim.clock_hz
    imu_every, gnss_every, truth_every = (max(1, round(sim.clock_hz / hz)) for hz in (sim.imu_hz, sim.gnss_hz, sim.truth_hz))
    try:
        chosen = choose_lane(world.truth_map())
        if chosen is None:
            raise SimUnavailable(f"no obstacle-free lane across soft ground in {scenario} seed {seed}")
        _, lane_y, x0, x1, _ = chosen
        world.reset(start=Pose3(x=x0, y=lane_y, yaw=0.0))
        world.rng = np.random.default_rng([noise_seed, seed])
        est = TractionEstimator(settings)
        rows, command, next_command, step = [], (0.0, 0.0), 0.0, 0
        while world.pose().x < x1 - 0.5:
            t, pose = world.time, world.pose()
            if t >= next_command:
                steer = float(np.clip(-1.5 * (pose.y - lane_y) - 2.5 * float(wrap_angle(pose.yaw)), -1.0, 1.0))
                command = (0.0, 0.0) if t < STANDING_S else (speed, steer)
                est.add_command(t, *command, now=t)
                next_command += COMMAND_PERIOD_S
            world.apply_command(*command)
            world.step(tick)
            step += 1
            t = world.time
            if step % imu_every == 0:
                imu = world.imu()
                est.add_imu(t, imu.angular_velocity, imu.roll, imu.pitch, imu.compass_yaw, now=t)
            if step % gnss_every == 0:
                fix = world.gnss()
                if fix is not None:
                    est.add_gnss(t, fix.position, fix.covariance, fix.fix_quality, now=t)
            if step % truth_every == 0 and t > STANDING_S:  # a state per truth sample, as sim_accuracy records
                s, pose, (mu, _) = est.snapshot(t), world.pose(), world.traction()
                rows.append((t, s.mu, mu, s.compass_offset, s.x - pose.x, s.y - pose.y, command[0],
                             world.terrain_under(), s.status))
    finally:
        world.close()
    return f"{scenario} seed {seed}, lane y = {lane_y:.1f} m", STANDING_S, rows


def replay_accuracy(settings: EstimatorSettings, noise_seeds: Iterable[int], *, lanes=DEFAULT_LANES,
                    compass_offset: float = 0.35, progress: Optional[Callable[[], None]] = None,
                    max_slope_deg: Optional[float] = None) -> dict:
    """sim_accuracy's figures per noise seed, and the settling time's spread over them."""
    from services.sim.settings import SimSettings

    gnss_sigma = SimSettings().gnss_sigma
    per_seed = []
    for noise_seed in noise_seeds:
        runs = []
        for scenario, seed in lanes:
            runs.append(drive_lane(settings, scenario, seed, noise_seed, compass_offset=compass_offset,
                                   max_slope_deg=max_slope_deg))
            if progress is not None:
                progress()
        figures = figures_of_runs(runs, compass_offset, gnss_sigma)
        per_seed.append({"noise_seed": noise_seed, **{k: figures[k] for k in (
            "mu_abs_err_p50", "settle_s", "settle_s_strict", "settle_s_each", "dtheta_abs_err_max", "pos_rmse_m")}})
    settle = np.array([f["settle_s"] for f in per_seed])
    return {"per_seed": per_seed, "settle_s_median": float(np.median(settle)), "settle_s_max": float(settle.max()),
            "seeds_settled_in_time": int(np.sum(settle <= SETTLE_LIMIT_S)),
            "mu_abs_err_p50_median": float(np.median([f["mu_abs_err_p50"] for f in per_seed])),
            "dtheta_abs_err_max": float(max(f["dtheta_abs_err_max"] for f in per_seed))}
