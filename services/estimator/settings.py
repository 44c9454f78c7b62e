"""Every tunable of the estimator (NMHE window, weights, solver, gates, EKF noise, rates) in one place."""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from common.config import ServiceSettings


class NmheSettings(BaseModel):
    """The moving-horizon problem. Weights are inverse variances (diagonals)."""

    nodes: int = Field(20, ge=3, description="states in the window (one per GNSS fix at the nominal rate)")
    rate_hz: float = Field(10.0, gt=0, description="nominal node rate; GNSS gaps are filled with nodes at this rate")
    solver: Literal["gn", "ipopt"] = "gn"
    max_iter: int = Field(20, ge=1)
    tol: float = Field(1e-7, gt=0, description="Gauss-Newton step norm at which it stops")
    # P_x: arrival cost on the first state (x, y, yaw); P_m: on (mu, nu, dtheta, kappa) against the previous
    # estimate. kappa, the side slip (nmhe.py), is the ground's and changes with it; it is barely held, so a
    # window's fixes decide it: held as tightly as mu (sigma 0.2), it stiffened while the roll stayed
    # constant (the slide and the offset cannot be told apart then), and the offset took up the slide.
    P_x: tuple[float, float, float] = (100.0, 100.0, 100.0)
    P_m: tuple[float, float, float, float] = (25.0, 25.0, 1.0 / 0.01**2, 1.0 / 5.0**2)
    # P_w: measurement weights (GNSS x, y, compass yaw); P_q: model residual weights (x, y, yaw) per step.
    P_w: tuple[float, float, float] = (1.0 / 0.05**2, 1.0 / 0.05**2, 1.0 / 0.02**2)
    P_q: tuple[float, float, float] = (1.0 / 0.02**2, 1.0 / 0.02**2, 1.0 / 0.01**2)
    # Older nodes weigh less (measurements and model steps, a factor per step of age). 1 is the paper's equal
    # weighting, whose mu settles ~1.8 s after a traction step (one fit over the whole 2 s window). One
    # factor cannot serve both cases: 0.7 settles in ~1 s but doubles the noise on steady ground, 0.85
    # halves it but lags at a patch edge. So the window keeps the long memory until a CUSUM on the fixes'
    # along-track innovations (fixes that keep landing ahead of or behind where mu puts the robot) detects
    # a change; the steps from its onset until change_hold_s after it take the short factor, so what was
    # driven before the change fades within a few fixes. `wayfast bench estimator --noise-seeds 16`: settling
    # 0.84-1.28 s in 15 draws (1.66 s in one), median mu error 0.013-0.016 (0.021-0.025 with 0.7 throughout).
    forgetting: float = Field(0.6, gt=0, le=1, description="per step, across a detected traction change")
    steady_forgetting: float = Field(0.85, gt=0, le=1, description="per step, on steady ground")
    change_drift: float = Field(0.25, ge=0, description="CUSUM allowance per fix (sigmas of along-track innovation)")
    change_threshold: float = Field(3.0, gt=0, description="CUSUM level (sigmas) at which the traction counts as changing")
    change_hold_s: float = Field(0.5, ge=0, description="how long the short memory is kept after a detected change")
    use_gnss_covariance: bool = Field(True, description="weight each fix by its reported covariance instead of P_w")
    # Before the first window has slid, the start state and dtheta are barely known.
    initial_P_x: tuple[float, float, float] = (1.0, 1.0, 1e-4)
    initial_P_m: tuple[float, float, float, float] = (1.0, 1.0, 1e-4, 1.0 / 5.0**2)
    initial_m: tuple[float, float, float, float] = (1.0, 1.0, 0.0, 0.0)
    max_side_slip: float = Field(6.0, gt=0, description="upper bound of kappa, the crab angle (rad) per unit sin(roll)")
    min_fixes: int = Field(3, ge=2, description="GNSS fixes a window needs before it is solved")
    # The compass offset is held at initial_m's until the track has shown the heading (horizon.OneWayTrack).
    heading_track_sigmas: float = Field(15.0, gt=0, description="GNSS track, in fix sigmas, driven one way, that shows the heading")
    heading_min_speed: float = Field(0.05, gt=0, description="commanded |v| (m/s) below which a drive is not one way")
    heading_hold_sigma: float = Field(1e-3, gt=0, description="how tightly (rad) the offset is held until then")


class GateSettings(BaseModel):
    gnss_sigma: float = Field(5.0, gt=0, description="a fix further than this many sigmas from the prediction is an outlier")
    gnss_floor_m: float = Field(0.3, gt=0, description="smallest gate radius (m)")
    compass_rad: float = Field(0.5, gt=0, description="compass innovation (rad) beyond which a reading is an outlier")
    max_consecutive: int = Field(10, ge=1, description="after this many rejected fixes in a row the estimator restarts")


class EkfSettings(BaseModel):
    # Random-walk process noise densities (per second) of (x, y, yaw, mu, nu, dtheta).
    # mu and nu move fast at a patch edge: their random walk lets the filter follow the NMHE within a step or two.
    # dtheta is constant, but each NMHE output already carries every fix that NMHE has seen: they are not
    # independent measurements, and a filter that averaged them as such would hold its first values.
    q: tuple[float, float, float, float, float, float] = (0.05**2, 0.05**2, 0.02**2, 0.5**2, 0.5**2, 0.01**2)
    initial_sigma: tuple[float, float, float, float, float, float] = (10.0, 10.0, 3.2, 0.5, 0.5, 3.2)
    nmhe_sigma_floor: tuple[float, float, float, float, float, float] = (0.01, 0.01, 0.005, 0.01, 0.01, 0.005)
    history_s: float = Field(2.0, gt=0, description="how far back a delayed NMHE output can be applied")


class EstimatorSettings(ServiceSettings):
    nmhe: NmheSettings = Field(default_factory=NmheSettings)
    gate: GateSettings = Field(default_factory=GateSettings)
    ekf: EkfSettings = Field(default_factory=EkfSettings)
    publish_hz: float = Field(50.0, gt=0)
    cmd_timeout_s: float = Field(0.5, gt=0, description="an older command counts as zero (a robot without inputs stops)")
    gnss_timeout_s: float = Field(2.0, gt=0, description="no fix for this long marks the estimate degraded")
    imu_timeout_s: float = Field(0.5, gt=0)
    heading_known_sigma: float = Field(0.1, gt=0, description="dtheta sigma (rad) below which the compass offset counts as observed")
    clock_reset_s: float = Field(0.05, gt=0, description="the node clock going back this far restarts the estimate")
    max_future_s: float = Field(1.0, gt=0, description="messages stamped further ahead of the node clock are rejected")
