"""The estimator core against the sim's physics in one process (deploy/estimator_replay.py):
deterministic for a noise seed, so it pins the estimator's quality where the service-level test
(test_estimator_sim.py) draws new noise and timing every run."""
import numpy as np

from deploy.estimator_replay import replay_accuracy
from services.estimator.estimator import TractionEstimator
from services.estimator.settings import EstimatorSettings
from services.sim.settings import SimSettings
from services.sim.world import SimWorld


def test_one_noise_draw_meets_the_targets_on_both_lanes_on_level_ground():
    figures = replay_accuracy(EstimatorSettings(), range(1), max_slope_deg=0.0)
    (draw,) = figures["per_seed"]
    assert len(draw["settle_s_each"]) >= 8, draw  # mixed: grass, mud, tall grass, dirt, mud; snowfield: snow twice
    assert draw["mu_abs_err_p50"] <= 0.05, draw  # 0.015 measured; the target is 0.1
    assert draw["settle_s"] <= 1.5, draw  # 1.04 measured
    assert draw["settle_s_strict"] <= 1.5, draw  # 1.12: not one fix off by 0.1 after settling, for this draw
    assert draw["dtheta_abs_err_max"] <= 0.02, draw  # 0.008 measured; the target is 0.05
    assert draw["pos_rmse_m"] <= 1.5 * 0.02, draw


def test_over_relief_the_traction_targets_hold():
    """The sim's default worlds have hills, and on a side slope a slipping robot slides downhill as it
    goes. The NMHE's side slip (kappa) takes the slide, so the compass offset stays near the mounting's:
    0.055 measured, against 0.096 with the paper's model (no side slip). Most of what is left comes from
    the mixed lane's start on sand across a slope, where the roll does not yet change and the slide and
    the offset cannot be told apart."""
    figures = replay_accuracy(EstimatorSettings(), range(1))
    (draw,) = figures["per_seed"]
    assert len(draw["settle_s_each"]) >= 4, draw
    assert draw["mu_abs_err_p50"] <= 0.05, draw
    assert draw["settle_s"] <= 1.5, draw
    assert draw["pos_rmse_m"] <= 1.5 * 0.02, draw
    assert draw["dtheta_abs_err_max"] <= 0.07, draw


def test_the_state_follows_the_ground_over_hills():
    """Height from GNSS, roll and pitch from the IMU: the published 2.5-D state rides the sim's relief."""
    world = SimWorld("forest", 5, SimSettings(render=False), render=False)
    est = TractionEstimator(EstimatorSettings())
    errors, heights, tick = [], [], 1.0 / 100
    try:
        for step in range(1, 1501):  # 15 s at 100 Hz: IMU every tick, GNSS every tenth
            t = step * tick
            command = (0.8, 0.15) if t > 1.0 else (0.0, 0.0)
            est.add_command(t, *command, now=t)
            world.apply_command(*command)
            world.step(tick)
            imu = world.imu()
            est.add_imu(t, imu.angular_velocity, imu.roll, imu.pitch, imu.compass_yaw, now=t)
            if step % 10 == 0:
                fix = world.gnss()
                est.add_gnss(t, fix.position, fix.covariance, fix.fix_quality, now=t)
            if step % 50 == 0 and t > 3.0:
                s, pose = est.snapshot(t), world.pose()
                errors.append((abs(s.z - pose.z), abs(s.roll - pose.roll), abs(s.pitch - pose.pitch)))
                heights.append(pose.z)
    finally:
        world.close()
    z_err, roll_err, pitch_err = np.max(errors, axis=0)
    assert np.ptp(heights) > 0.1  # it drove over relief
    assert z_err < 0.1 and roll_err < 0.03 and pitch_err < 0.03, (z_err, roll_err, pitch_err)  # slopes reach 0.14 rad
