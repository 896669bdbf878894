"""Per-rollout outcomes: a failing member is flagged and frozen, never NaN, never poisons others."""
import math

import numpy as np

import tabjax as tj
from tabjax.sim.experiments import Settings
from tabjax.sim.metrics import STATUS_NAMES
from tabjax.model.references import StepParams

DEG = math.pi / 180


def _finite(metrics):
    return all(np.all(np.isfinite(np.asarray(v))) for v in metrics.values())


def test_sampled_loop_too_fast_for_the_period_diverges_and_freezes():
    # a = 200 gives a T / M = 200 * 2e-5 / 6e-3 ~ 0.7 at 5 deg but ~ 6.5 at 20 deg: the sampled
    # sliding loop loses stability on the way up and the rate exceeds 1e4 deg/s
    cfg, p = tj.build("tracking_step", "afsmc", Settings(2e-5, 2e-5), final_time_s=0.5, record_every=1)
    result = tj.simulate(cfg, tj.set_leaf(p, "gains.a", 200.0))
    assert STATUS_NAMES[int(result.status)] == "diverged"
    assert _finite(result.metrics)
    alpha = np.asarray(result.trajectory.alpha)
    assert np.all(np.isfinite(alpha))
    # frozen: from some sample on the state no longer changes, and it changed before that
    steps = np.diff(alpha)
    frozen_from = int(np.nonzero(steps != 0)[0][-1]) + 1
    assert 100 < frozen_from < len(steps) and np.all(steps[frozen_from:] == 0)


def test_reference_below_alpha_min_leaves_the_model():
    cfg, p = tj.build("tracking_step", "afsmc", Settings(2e-5, 2e-5), final_time_s=3.0)
    p = tj.set_leaf(p, "reference", StepParams(target_rad=0.2 * DEG))
    result = tj.simulate(cfg, p)
    assert STATUS_NAMES[int(result.status)] == "left_model"
    assert float(result.final_flow.alpha) > p.limits.alpha_min_rad
    assert _finite(result.metrics)


def test_diverging_members_do_not_poison_the_batch():
    cfg, p = tj.build("tracking_step", "afsmc", Settings(2e-5, 2e-5), final_time_s=0.5)
    gains = np.array([5.0, 2000.0, 3.0])  # a = 2000 makes a T / M ~ 65: unstable
    batch = tj.simulate_batch(cfg, p, {"gains.a": gains})
    status = [STATUS_NAMES[int(s)] for s in batch.status]
    assert status[0] == "ok" and status[2] == "ok" and status[1] != "ok"
    assert _finite(batch.metrics)
    for i in (0, 2):
        single = tj.simulate(cfg, tj.set_leaf(p, "gains.a", float(gains[i])))
        for name, v in single.metrics.items():
            np.testing.assert_allclose(float(batch.metrics[name][i]), float(v), rtol=1e-12, atol=1e-12)
