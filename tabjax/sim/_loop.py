"""The sampled-data closed loop under ``lax.scan``: one jitted program serves any parameter values.

Static structure lives in :class:`LoopConfig` (which controller, friction family, reference
family, loop kind, integrator, number of steps, dtype...). Every
number lives in the :class:`Params` pytree, so new values never retrace and ``jax.vmap`` can
batch any leaf (``simulate_batch``).

Loops:
- ``sampled``: the controller runs every T = ``timing.control_period_s`` and its input is held
  (zero-order hold) while the plant (and any friction state) is integrated with ``substeps``
  steps of T / substeps.
- ``continuous``: a continuous-time controller (the comparators) is integrated together with the
  plant as one ODE, ``substeps`` integrator steps per sample; metrics are sampled every T.

Each is a step (:mod:`tabjax.sim._loop_steps`) from sample k to k + 1; the body here ends every
sample alike from what the step gives: status, metrics, Lyapunov diagnostics, the trajectory's
record, and the next carry, frozen where the rollout has failed.

The input channel (``LoopConfig.channel``, :mod:`tabjax.model.channel`, :mod:`tabjax.sim._channel`)
sits between the command and the plant: the computation delay (a ring buffer), then the
actuator, the sheath and the transmission, whose memory is advanced after every plant step
(sampled loops: exactly over the held command) or, for the actuator in continuous loops,
integrated with the plant; the sensing stage samples and delays what the controller measures.
With the actuator stage, a sampled loop whose law reads it (``Controller.requires``) also measures
the drive's output force (``Measurement.drive_force``: the force at the end of the last period,
sampled like the tip or by the force-sensing stage). With no stage named the loop is the paper's, operation for operation.

Each rollout carries a status (ok, diverged, left_model, nonfinite). A rollout whose state
leaves the valid range (alpha <= alpha_min or >= alpha_max), whose rate exceeds max_rate or
whose state is non-finite is flagged at the first sample where that happens and frozen there:
its metrics stop accumulating; those it never reached (the final error, settling time,
overshoot, ...: tabjax.sim.UNREACHED) are NaN, the others count up to the failure.
"""
from __future__ import annotations

import math
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from tabjax.model import controllers, plant, _references as references
from tabjax.model._arrays import materialize
from tabjax.sim import _channel as channel, _loop_steps as loop_steps, _metrics as metrics, _runtime as runtime
from tabjax.sim._integrators import Flow
from tabjax.sim._loop_steps import Carry, ForceSensing, Sensing, Step, where_tree
from tabjax.sim._params import (  # noqa: F401  (the loop's types, public here too)
    DTYPES, LOOPS, Actuator, InitialState, Limits, LoopConfig, Params, Pulse, Timing, get_leaf, sample_time, set_leaf,
    startup_duration,
)
from tabjax.sim._validation import validate_params

STATUS_CODES = {name: code for code, name in enumerate(metrics.STATUS_NAMES)}


class Trajectory(NamedTuple):
    """Decimated samples (SI): t [s], alpha, alpha_ref [rad], alpha_dot [rad/s], mu, friction,
    friction_estimate [N]."""

    t: Any
    alpha: Any
    alpha_ref: Any
    alpha_dot: Any
    mu: Any
    friction: Any
    friction_estimate: Any


class RolloutResult(NamedTuple):
    """metrics: {name: value} in reporting units (deg, s, N); status: code of STATUS_NAMES;
    trajectory: a Trajectory or None; final_flow: the last valid plant state; diagnostics:
    {name: value} beyond the metrics (``max_abs_rate_deg_s``: the peak |alpha_dot|)."""

    metrics: dict
    status: Any
    trajectory: Optional[Trajectory]
    final_flow: Flow
    diagnostics: dict


class _Lyapunov(NamedTuple):
    s_prev: Any
    seen: Any        # 1 once a sample has set s_prev (the first sample has no backward difference)
    outside: Any
    judged: Any      # samples outside the layer with a previous sample: the violations' denominator
    violations: Any
    max_residual: Any
    max_tde_error: Any
    robust_gain: Any


def _status(params, flow, mu, memory=()):
    leaves = jax.tree_util.tree_leaves((flow, mu, memory))
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
    lim = params.limits
    left = (flow.alpha <= lim.alpha_min_rad) | (flow.alpha >= lim.alpha_max_rad)
    diverged = jnp.abs(flow.alpha_dot) > lim.max_rate_rad_s
    code = jnp.where(diverged, STATUS_CODES["diverged"], STATUS_CODES["ok"])
    code = jnp.where(left, STATUS_CODES["left_model"], code)
    return jnp.where(finite, code, STATUS_CODES["nonfinite"]).astype(jnp.int32)


def _finite_or_zero(x):
    return jnp.where(jnp.isfinite(x), x, jnp.zeros_like(x))


def _make_finish(cfg: LoopConfig, params: Params, prepared):
    """``finish(carry, t, dt, ref, alive, step) -> (carry, record)``: the end of every sample,
    whichever step (tabjax.sim._loop_steps) gave ``step``: the metrics and the Lyapunov
    diagnostics of sample k, the status after the step, and the next carry, frozen where the
    rollout has failed or passed its horizon."""
    ctrl = controllers.get(cfg.controller)
    rmodel = references.get(cfg.reference)
    dtype = jnp.dtype(cfg.dtype)
    T = params.timing.control_period_s
    tf = params.timing.final_time_s
    target = rmodel.set_point(params.reference) if rmodel.is_step else jnp.zeros((), dtype)
    overshoot_sign = jnp.sign(target - params.initial.alpha_rad)
    lyapunov = cfg.lyapunov and ctrl.diagnostics is not None and cfg.loop == "sampled"

    def finish(c: Carry, t, dt, ref, alive, s: Step):
        y = c.flow
        e = materialize(ref.alpha - y.alpha)
        active = alive & (t < tf)
        # the sample at which a rollout fails may compute a non-finite input from its last valid
        # state (an overflowing friction estimate): it is not accumulated, so no metric is NaN
        acc = metrics.update(c.acc, params.metrics, active, t, dt, tf, e, overshoot_sign, y.alpha, target,
                             _finite_or_zero(s.mu), _finite_or_zero(s.friction - s.friction_estimate),
                             params.disturbance.start_s, y.alpha_dot, smooth_settling=cfg.smooth_settling)
        lyap = c.lyapunov
        if lyapunov:
            lyap = _lyapunov_update(c.lyapunov, ctrl.diagnostics(prepared, params.nominal, c.controller, s.measurement, ref),
                                    params, y, ref, s.friction - s.friction_estimate, T, t, active)
        new_status = _status(params, s.flow, s.mu, s.channel)
        new_status = materialize(new_status)
        # a rollout ends at its horizon: past tf (a batch whose rows have different T runs the
        # longest horizon) its state is frozen and its status no longer checked
        keep = active & (new_status == STATUS_CODES["ok"])
        record = Trajectory(t, y.alpha, ref.alpha, y.alpha_dot, s.mu, s.friction, s.friction_estimate)
        carry = Carry(
            k=c.k + 1,
            flow=where_tree(keep, s.flow, y),
            alpha_compensation=jnp.where(keep, s.alpha_compensation, c.alpha_compensation),
            # gated by the status before the step: the controller's update at the failing sample is
            # computed from a valid state and harmless, and a predicate that needs this step's
            # plant update would be fused (recomputed) into every element of the 5 x 5 weights
            controller=where_tree(alive, s.controller, c.controller),
            mu=jnp.where(keep, s.applied, c.mu),
            rate_prev=s.rate,
            status=jnp.where(active, new_status, c.status),
            acc=acc,
            delay_line=where_tree(alive, s.delay_line, c.delay_line),
            lyapunov=lyap,
            channel=where_tree(keep, s.channel, c.channel),
            sensing=where_tree(alive, s.sensing, c.sensing),
            drive=where_tree(keep, s.drive, c.drive),
            force_sensing=where_tree(alive, s.force_sensing, c.force_sensing),
        )
        return carry, record

    return finish


def _make_body(cfg: LoopConfig, params: Params, prepared):
    """``body(carry) -> (carry, record)``: one sample, the loop's step then the shared finish."""
    rmodel = references.get(cfg.reference)
    T = params.timing.control_period_s
    finish = _make_finish(cfg, params, prepared)
    step = (loop_steps.sampled_step if cfg.loop == "sampled" else loop_steps.continuous_step)(cfg, params, prepared)

    def body(c: Carry):
        t, dt = sample_time(cfg.startup_steps, cfg.startup_growth, c.k, T)
        alive = c.status == STATUS_CODES["ok"]
        ref = rmodel.evaluate(params.reference, t)
        return finish(c, t, dt, ref, alive, step(c, t, dt, ref))

    return body


def _lyapunov_update(lyap: _Lyapunov, d: dict, params: Params, y, ref, friction_error, T, t, active):
    """Reaching condition s s_dot <= -eta |s| outside the boundary layer (s_dot by backward
    difference), and from t >= lyapunov_after_s the largest fuzzy residual |P - theta^T phi| with
    P = M a_dd + C a_d + G of the true plant, and the largest |F_f - F_hat|."""
    s_now = d["sliding_surface"]
    s_dot = (s_now - lyap.s_prev) / T
    outside = (jnp.abs(s_now) > d["boundary_layer"]) & active
    judged = outside & (lyap.seen > 0)
    settings = params.metrics
    violated = judged & (s_now * s_dot > -settings.reaching_rate_eta * jnp.abs(s_now))
    p_true = (plant.inertia(params.plant, y.alpha) * d["alpha_ddot_a"]
              + plant.coriolis(params.plant, y.alpha, y.alpha_dot) * d["alpha_dot_a"] + plant.elastic(params.plant, y.alpha))
    late = active & (t >= settings.lyapunov_after_s)
    return _Lyapunov(
        s_prev=s_now,
        seen=jnp.where(active, jnp.ones_like(lyap.seen), lyap.seen),
        outside=lyap.outside + jnp.where(outside, 1.0, 0.0),
        judged=lyap.judged + jnp.where(judged, 1.0, 0.0),
        violations=lyap.violations + jnp.where(violated, 1.0, 0.0),
        max_residual=jnp.where(late, jnp.maximum(lyap.max_residual, jnp.abs(p_true - d["fuzzy_term"])), lyap.max_residual),
        max_tde_error=jnp.where(late, jnp.maximum(lyap.max_tde_error, jnp.abs(friction_error)), lyap.max_tde_error),
        robust_gain=d["robust_gain"],
    )


def _cast(tree, dtype):
    return jax.tree_util.tree_map(
        lambda x: jnp.asarray(x, dtype) if jnp.issubdtype(jnp.result_type(x), jnp.floating) else x, tree)


def _initial_carry(cfg, params, prepared):
    ctrl = controllers.get(cfg.controller)
    fmodel = cfg.friction_model
    dtype = jnp.dtype(cfg.dtype)
    fstate = _cast(fmodel.init(params.friction), dtype)
    cstate = _cast(ctrl.init(prepared, params.nominal), dtype)
    zero = jnp.zeros((), dtype)
    force_path = channel.path(cfg)
    alpha0, rate0 = params.initial.alpha_rad, params.initial.alpha_dot_rad_s
    # the stages' states for a zero command (the memory is set from the first command at k = 0)
    states = _cast(channel.init(force_path, params, zero, channel.StageContext(zero, alpha0, rate0, zero)), dtype)
    integrated, memory = channel.split(force_path, states)
    extra = fstate if cfg.loop == "sampled" else (fstate, cstate)
    if any(force_path.integrated):
        extra = extra + (integrated,)
    flow = Flow(alpha0, rate0, extra)
    lyap = _Lyapunov(*([zero] * len(_Lyapunov._fields))) if cfg.lyapunov else ()
    sensing = ()
    if channel.has_sensing(cfg):
        first = jnp.stack([jnp.asarray(alpha0, dtype), jnp.asarray(rate0, dtype), zero])
        sensing = Sensing(jnp.tile(first, (cfg.max_latency_steps + 1, 1)), first)
    drive = zero if channel.measures_drive(cfg) else ()
    sensed = channel.measures_drive(cfg) and (channel.has_sensing(cfg) or channel.has_force_sensing(cfg))
    force = ForceSensing(jnp.zeros((cfg.max_latency_steps + 1,), dtype), zero) if sensed else ()
    return Carry(k=jnp.zeros((), jnp.int32), flow=flow, alpha_compensation=zero, controller=cstate, mu=zero,
                 rate_prev=zero, status=jnp.zeros((), jnp.int32), acc=metrics.init(dtype),
                 delay_line=jnp.zeros((cfg.max_delay_steps + 1 if cfg.max_delay_steps else 0,), dtype),
                 lyapunov=lyap, channel=memory, sensing=sensing, drive=drive, force_sensing=force)


def _rollout(cfg: LoopConfig, params: Params) -> RolloutResult:
    runtime.require_float64(cfg.dtype)  # at trace time: the compile cache is keyed on the mode
    params = _cast(params, jnp.dtype(cfg.dtype))
    params = params._replace(friction=cfg.friction_model.prepare(params.friction))
    ctrl = controllers.get(cfg.controller)
    for leaf, source in ctrl.follows:  # a negative gain follows the loop's own value (e.g. its delay)
        value = jnp.asarray(get_leaf(params, leaf))
        params = set_leaf(params, leaf, jnp.where(value < 0, jnp.asarray(get_leaf(params, source), value.dtype), value))
    prepared = ctrl.prepare(params.gains, params.nominal)
    body = _make_body(cfg, params, prepared)
    carry = _initial_carry(cfg, params, prepared)

    def plain(c, _):
        return body(c)[0], None

    def steps(c, n):
        every = cfg.checkpoint_every
        if not every or n <= every:
            return lax.scan(plain, c, None, length=n, unroll=cfg.unroll)[0]
        chunk = jax.checkpoint(lambda cc: lax.scan(plain, cc, None, length=every, unroll=cfg.unroll)[0])
        c = lax.scan(lambda cc, _: (chunk(cc), None), c, None, length=n // every)[0]
        return lax.scan(plain, c, None, length=n % every)[0] if n % every else c

    if cfg.record_every:
        def record_chunk(c, _):
            c, record = body(c)
            return steps(c, cfg.record_every - 1), record

        carry, trajectory = lax.scan(record_chunk, carry, None, length=cfg.n_steps // cfg.record_every)
        if cfg.n_steps % cfg.record_every:
            carry = steps(carry, cfg.n_steps % cfg.record_every)
    else:
        carry, trajectory = steps(carry, cfg.n_steps), None
    values = metrics.finalize(carry.acc, params.timing.final_time_s,
                              params.disturbance.start_s, cfg.metric_names, params.metrics, carry.status)
    flow = carry.flow
    diagnostics = {"max_abs_rate_deg_s": carry.acc.max_abs_rate * metrics.RAD_TO_DEG}
    if cfg.lyapunov and ctrl.diagnostics is not None and cfg.loop == "sampled":
        lyap = carry.lyapunov
        diagnostics.update({
            "outside_layer_fraction": lyap.outside / cfg.n_steps,
            "reaching_violation_fraction": lyap.violations / jnp.maximum(lyap.judged, 1.0),
            "max_fuzzy_residual_N": lyap.max_residual,
            "max_tde_error_after_N": lyap.max_tde_error,
            "sufficient_condition_slack_N": lyap.robust_gain - (lyap.max_residual + lyap.max_tde_error),
        })
    return RolloutResult(values, carry.status, trajectory, Flow(flow.alpha, flow.alpha_dot), diagnostics)


_jitted_rollout = jax.jit(_rollout, static_argnums=0)


def rollout(cfg: LoopConfig, params: Params) -> RolloutResult:
    """The jitted rollout: ``cfg`` static, ``params`` any pytree of values (new values never
    recompile), to use under ``jax.vmap``, ``jax.grad`` and the like.

    It does not validate, nor size the delay and latency lines: ``actuator.delay_steps`` and
    ``channel.sensing.latency_samples`` must be at most ``cfg.max_delay_steps`` /
    ``cfg.max_latency_steps`` (under a transformation the values cannot be seen, and a larger
    one is clipped to the line); :func:`simulate` sizes them, and ``build(...,
    max_delay_steps=N, max_latency_steps=N)`` makes a config for values up to N.

    Args:
        cfg: the static configuration (:func:`tabjax.build`).
        params: the parameters, concrete or traced.

    Returns:
        The RolloutResult.

    Raises:
        ValueError: a concrete delay or latency longer than its line, or a float64 config
            traced in 32-bit mode (see tabjax/sim/_runtime.py; :func:`simulate` enables it).
    """
    _check_lines(cfg, params)
    return _jitted_rollout(cfg, params)


rollout._cache_size = _jitted_rollout._cache_size  # (the compiled programs: the tests count them)


def _check_lines(cfg: LoopConfig, params: Params) -> None:
    """ValueError, one line, for a concrete delay or latency longer than its line (a traced one
    cannot be seen: it is clipped to the line)."""
    lines = [("actuator.delay_steps", params.actuator.delay_steps, cfg.max_delay_steps, "max_delay_steps")]
    if channel.has_sensing(cfg) and hasattr(params.channel.sensing, "latency_samples"):
        lines.append(("channel.sensing.latency_samples", params.channel.sensing.latency_samples,
                      cfg.max_latency_steps, "max_latency_steps"))
    if channel.has_force_sensing(cfg) and hasattr(params.channel.force_sensing, "latency_samples"):
        lines.append(("channel.force_sensing.latency_samples", params.channel.force_sensing.latency_samples,
                      cfg.max_latency_steps, "max_latency_steps"))
    for leaf, value, length, field in lines:
        if isinstance(value, jax.core.Tracer):
            continue
        largest = float(np.max(np.asarray(value, float), initial=0.0))
        if largest > length:
            raise ValueError(f"{leaf}: {largest:g} exceeds LoopConfig.{field} = {length} (the length of its line): "
                             f"tabjax.simulate sizes the line from the values; for rollout, "
                             f"build(..., {field}={math.ceil(largest)})")


def simulate(cfg: LoopConfig, params: Params) -> RolloutResult:
    """One rollout, its input validated first; a float64 config runs in 64-bit mode whatever
    the global setting (see tabjax/sim/_runtime.py). The delay and latency lines are sized from
    ``params`` (``actuator.delay_steps``, ``channel.sensing.latency_samples``): lengthened where
    the values ask for more than ``cfg`` holds, never shortened.

    Args:
        cfg: the static configuration (:func:`tabjax.build`).
        params: the parameters.

    Returns:
        The RolloutResult: metrics, status and, with ``record_every``, the trajectory.

    Raises:
        ValueError: one line naming the invalid field and its range."""
    cfg = channel.lines_for(cfg, params)
    validate_params(params, cfg)
    with runtime.float64_scope(cfg.dtype):
        return rollout(cfg, params)
