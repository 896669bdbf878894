"""Per-rollout outcomes: a failing member is flagged and frozen, never poisons others; the
metrics it never reached are NaN, those accumulated to its failure keep their value."""
import math

import numpy as np
import pytest

import tabjax as tj
from tabjax.sim._experiments import Settings
from tabjax.sim._metrics import STATUS_NAMES, UNREACHED
from tabjax.model._references import StepParams

import numpy_reference as ref

DEG = math.pi / 180


def _finite(metrics):
    return all(np.all(np.isfinite(np.asarray(v))) for v in metrics.values())


def _failed_metrics(metrics):
    """A failed rollout's metrics: NaN where never reached (the final error, settling, overshoot,
    ...), finite where accumulated to the failure (iae, itae, effort, ...)."""
    reached = {k: v for k, v in metrics.items() if k not in UNREACHED}
    assert {"iae", "itae", "effort"} <= set(reached)
    assert {"final_error_deg", "overshoot_deg", "settling_time_s"} <= set(metrics) - set(reached)
    return _finite(reached) and all(np.isnan(float(metrics[k])) for k in metrics if k in UNREACHED)


def test_sampled_loop_too_fast_for_the_period_diverges_and_freezes():
    # a = 200 gives a T / M = 200 * 2e-5 / 6e-3 ~ 0.7 at 5 deg but ~ 6.5 at 20 deg: the sampled
    # sliding loop loses stability on the way up and the rate exceeds 1e4 deg/s
    T, tf = 2e-5, 0.5
    cfg, p = tj.build("tracking_step", "afsmc", Settings(T, T), final_time_s=tf, record_every=1)
    p = tj.set_leaf(p, "gains.a", 200.0)
    result = tj.simulate(cfg, p)
    assert STATUS_NAMES[int(result.status)] == "diverged"
    assert _failed_metrics(result.metrics)
    tr = {k: np.asarray(getattr(result.trajectory, k)) for k in result.trajectory._fields}
    alpha, rate, mu, t = tr["alpha"], tr["alpha_dot"], tr["mu"], tr["t"]
    assert np.all(np.isfinite(alpha)) and np.all(np.isfinite(rate))
    # Independently of the rollout's status logic: one semi-implicit Euler step of the plant
    # (eq. 1-2, F_f = sin t; tests/numpy_reference.py) from every recorded sample under its
    # recorded held input. The first sample whose step leaves |alpha_dot| <= limit is j.
    np.testing.assert_allclose(tr["friction"], np.sin(t), rtol=0, atol=1e-15)
    rate_next = rate + T * ref.accel(alpha, rate, mu, np.sin(t))
    alpha_next = alpha + T * rate_next
    limit = p.limits.max_rate_rad_s
    over = np.abs(rate_next) > limit
    assert over.any()
    j = int(np.argmax(over))
    assert 100 < j < len(t) - 100  # it ran a while, and the freeze is visible in the record
    # up to j the rollout advanced by exactly that step (round-off: 1e-12 of alpha and of the limit)
    np.testing.assert_allclose(alpha[1:j + 1], alpha_next[:j], rtol=1e-12, atol=0)
    np.testing.assert_allclose(rate[1:j + 1], rate_next[:j], rtol=0, atol=1e-12 * limit)
    assert np.all(np.abs(rate[:j + 1]) <= limit) and alpha.min() > p.limits.alpha_min_rad
    # flagged at j and frozen there: every later record is sample j's state, bit for bit, and so
    # is the final state; the failing step's state (|alpha_dot| > limit) is never stored
    assert np.all(alpha[j:] == alpha[j]) and np.all(rate[j:] == rate[j]) and alpha[j - 1] != alpha[j]
    assert float(result.final_flow.alpha) == alpha[j] and float(result.final_flow.alpha_dot) == rate[j]
    np.testing.assert_allclose(float(result.diagnostics["max_abs_rate_deg_s"]), np.abs(rate[:j + 1]).max() / DEG,
                               rtol=1e-12)
    # the accumulated metrics run to the failure: the IAE and ITAE of samples 0..j, summed here
    # from the record (left rectangle rule, weight T), in deg s and deg s^2
    e_deg = np.abs(tr["alpha_ref"] - alpha) / DEG
    np.testing.assert_allclose(float(result.metrics["iae"]), np.sum(T * e_deg[:j + 1]), rtol=1e-9)
    np.testing.assert_allclose(float(result.metrics["itae"]), np.sum(T * t[:j + 1] * e_deg[:j + 1]), rtol=1e-9)
    # its metrics are those of the same rollout with a horizon ending at sample j (samples
    # 0..j), which also fails at its last step; what neither reached is NaN in both
    cfg_short, p_short = tj.build("tracking_step", "afsmc", Settings(T, T), final_time_s=(j + 1) * T)
    assert cfg_short.n_steps == j + 1
    short = tj.simulate(cfg_short, tj.set_leaf(p_short, "gains.a", 200.0))
    assert STATUS_NAMES[int(short.status)] == "diverged"
    assert _failed_metrics(short.metrics)
    for name, value in short.metrics.items():
        if name in UNREACHED:
            continue
        if name == "max_tde_error":
            # the ideal estimate is exact up to round-off (6e-12 and 9e-12 N in the two programs,
            # which XLA fuses differently): compared on the scale of the 1 N friction amplitude
            assert abs(float(result.metrics[name]) - float(value)) < 1e-10, (name, float(result.metrics[name]), value)
        else:
            assert math.isclose(float(result.metrics[name]), float(value), rel_tol=1e-12, abs_tol=0.0), name


def test_reference_below_alpha_min_leaves_the_model():
    cfg, p = tj.build("tracking_step", "afsmc", Settings(2e-5, 2e-5), final_time_s=3.0)
    p = tj.set_leaf(p, "reference", StepParams(target_rad=0.2 * DEG))
    result = tj.simulate(cfg, p)
    assert STATUS_NAMES[int(result.status)] == "left_model"
    assert float(result.final_flow.alpha) > p.limits.alpha_min_rad
    assert _failed_metrics(result.metrics)


def test_diverging_members_do_not_poison_the_batch():
    cfg, p = tj.build("tracking_step", "afsmc", Settings(2e-5, 2e-5), final_time_s=0.5)
    gains = np.array([5.0, 2000.0, 3.0])  # a = 2000 makes a T / M ~ 65: unstable
    batch = tj.simulate_batch(cfg, p, {"gains.a": gains})
    status = [STATUS_NAMES[int(s)] for s in batch.status]
    assert status[0] == "ok" and status[2] == "ok" and status[1] != "ok"
    assert _failed_metrics({k: v[1] for k, v in batch.metrics.items()})
    assert _finite({k: np.asarray(v)[[0, 2]] for k, v in batch.metrics.items()})
    # what it never reached is null in JSON (no bare NaN) and an empty cell in metrics.csv, which
    # reads back as NaN; the valid rows' numbers survive both exactly
    import io
    import json

    from tabjax.report import results, _sweep_tables as sweep_tables
    from tabjax._util import files

    metrics = {k: np.asarray(v) for k, v in batch.metrics.items()}
    text = json.loads(json.dumps(files.jsonable(metrics), allow_nan=False))
    assert text["final_error_deg"][1] is None and text["itae"][1] == float(metrics["itae"][1])
    assert text["final_error_deg"][0] == float(metrics["final_error_deg"][0])
    columns = {"index": np.arange(3), "controller": np.full(3, "afsmc", dtype=object),
               **{k: v.astype(object) for k, v in metrics.items()},
               "status": np.array(status, dtype=object)}
    frame = results.typed_frame(io.StringIO(sweep_tables.to_csv(columns)), "metrics.csv")
    for name, values in metrics.items():
        np.testing.assert_array_equal(frame[name].to_numpy(), values, err_msg=name)   # NaN == NaN here
    for i in (0, 2):
        single = tj.simulate(cfg, tj.set_leaf(p, "gains.a", float(gains[i])))
        for name, v in single.metrics.items():
            np.testing.assert_allclose(float(batch.metrics[name][i]), float(v), rtol=1e-12, atol=1e-12)


@pytest.mark.slow
def test_a_failed_members_nan_does_not_reach_the_valid_members_gradient():
    """The NaN of what a failed member never reached is a select, so reverse mode gives the
    valid member the derivative that central differences give, and the failed one a zero."""
    import jax
    import jax.numpy as jnp

    from tabjax.sim import _runtime as runtime

    cfg, p = tj.build("tracking_step", "afsmc", Settings(2e-5, 2e-5), final_time_s=0.02)

    def final_error(a):
        return tj.rollout(cfg, tj.set_leaf(p, "gains.a", a)).metrics["final_error_deg"]

    with runtime.float64_scope(cfg.dtype):
        a = jnp.array([5.0, 2000.0])   # a = 2000: a T / M ~ 65, unstable
        value = jax.vmap(final_error)(a)
        grad = jax.vmap(jax.grad(final_error))(a)
        h = 1e-4
        central = (jax.vmap(final_error)(a + h) - jax.vmap(final_error)(a - h)) / (2 * h)
    assert np.isfinite(float(value[0])) and np.isnan(float(value[1]))
    assert float(grad[1]) == 0.0 and float(grad[0]) != 0.0
    np.testing.assert_allclose(float(grad[0]), float(central[0]), rtol=1e-5)
