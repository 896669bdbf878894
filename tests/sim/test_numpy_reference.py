"""tabjax's rollout against the independent float64 NumPy/SciPy reference (tests/numpy_reference.py)."""
import pytest
import numpy as np

import tabjax as tj
from tabjax.sim._experiments import Settings

from numpy_reference import afsmc_step_response, pid_step_response

RAD_TO_DEG = 180 / np.pi


@pytest.mark.slow
def test_afsmc_step_matches_numpy_loop():
    # Same algorithm and discretisation in both: agreement to round-off (stated: 1e-9 deg on
    # alpha, 1e-7 N on mu over 2 s = 2e5 samples).
    t_ref, alpha_ref, mu_ref = afsmc_step_response(tf=2.0, period=1e-5, record_every=100)
    cfg, p = tj.build("tracking_step", "afsmc", Settings(1e-5, 1e-5), final_time_s=2.0, record_every=100)
    traj = tj.simulate(cfg, p).trajectory
    np.testing.assert_allclose(np.asarray(traj.t), t_ref, atol=1e-12)
    np.testing.assert_allclose(np.asarray(traj.alpha) * RAD_TO_DEG, alpha_ref * RAD_TO_DEG, atol=1e-9, rtol=0)
    np.testing.assert_allclose(np.asarray(traj.mu), mu_ref, atol=1e-7, rtol=0)


def test_pid_step_matches_scipy_radau():
    # tabjax integrates the continuous PID with ROS2 at h = 1e-4 s after a graded start; the
    # reference is Radau at rtol 1e-10. Stated tolerance: 1e-4 deg on alpha over 3 s (measured
    # 1.3e-5 deg: the second-order ROS2 error of the ~4 rad/s closed-loop modes at h = 1e-4 s).
    cfg, p = tj.build("tracking_step", "pid", final_time_s=3.0, record_every=50)
    traj = tj.simulate(cfg, p).trajectory
    t = np.asarray(traj.t)
    alpha_ref = pid_step_response(t)
    err = np.abs(np.asarray(traj.alpha) - alpha_ref) * RAD_TO_DEG
    assert err.max() < 1e-4, err.max()
