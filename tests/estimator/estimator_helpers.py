"""Feeding synthetic streams (services.estimator.synthetic) into the estimator core, and scoring it."""
import numpy as np

from services.estimator.estimator import TractionEstimator
from services.estimator.settings import EstimatorSettings


def run_core(streams, settings=None, gnss_filter=None, sample_every_s=0.02):
    """Feed every sample in stamp order; returns the estimator and rows of (t, estimate vs truth)."""
    est = TractionEstimator(settings or EstimatorSettings())
    rows = []
    next_sample = 0.0
    for t, kind, e in streams.events():
        if kind == "cmd":
            assert est.add_command(t, e[1], e[2]) is None
        elif kind == "imu":
            assert est.add_imu(t, e[1], e[2], e[3], e[4]) is None
            if t >= next_sample:
                next_sample = t + sample_every_s
                s = est.snapshot(t)
                truth, mu, nu = streams.truth_at(t)
                rows.append(dict(t=t, x=s.x, y=s.y, yaw=s.yaw, mu=s.mu, nu=s.nu, dtheta=s.compass_offset,
                                 status=s.status, tx=truth[0], ty=truth[1], tyaw=truth[2], tmu=mu, tnu=nu,
                                 cov=s.covariance, changing=s.detail.get("traction_changing", False)))
        else:
            xy = e[1] if gnss_filter is None else gnss_filter(t, e[1])
            if xy is None:
                continue
            reason, _ = est.add_gnss(t, np.r_[xy, 0.0], np.eye(3) * e[2])
            assert reason is None, reason
    return est, rows


def column(rows, key, t_min=-np.inf, t_max=np.inf):
    return np.array([r[key] for r in rows if t_min <= r["t"] < t_max])


def steady_mask(t, patch_starts, settle_s):
    """Samples that are not within settle_s after a patch change."""
    t = np.asarray(t)
    mask = np.ones(len(t), bool)
    for s in patch_starts:
        mask &= ~((t >= s) & (t < s + settle_s))
    return mask


def publish_streams(pubs, streams, wall_t0, *, until_s=None, on_event=None):
    """Publish synthetic streams over Zenoh in real time, stamped wall_t0 + t.

    pubs: {"cmd": publisher of CmdVel, "imu": of Imu, "gnss": of GnssFix}. on_event(t, kind, msg)
    may return a list of extra (publisher kind, msg, stamp) to send after the sample, or None.
    """
    import time

    from common.messages import CmdVel, GnssFix, Imu

    for t, kind, e in streams.events():
        if until_s is not None and t > until_s:
            break
        delay = wall_t0 + t - time.time()
        if delay > 0:
            time.sleep(delay)
        if kind == "cmd":
            msg = CmdVel(v=e[1], omega=e[2])
        elif kind == "imu":
            msg = Imu(angular_velocity=e[1], linear_acceleration=np.array([0.0, 0.0, 9.81]), roll=e[2], pitch=e[3],
                      compass_yaw=e[4])
        else:
            msg = GnssFix(position=np.r_[e[1], 0.0], covariance=np.eye(3) * e[2])
        pubs[kind].put(msg, stamp=wall_t0 + t)
        for extra_kind, extra, stamp in (on_event(t, kind, msg) if on_event else None) or []:
            pubs[extra_kind].put(extra, stamp=stamp)
