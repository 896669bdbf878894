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

The input channel (``LoopConfig.channel``, :mod:`tabjax.model.channel`, :mod:`tabjax.sim.channel`)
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
overshoot, ...: tabjax.sim.metrics.UNREACHED) are NaN, the others count up to the failure.
"""
from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from tabjax.model import controllers, plant, references, sensors, threefry
from tabjax.model.channel import force_sensing
from tabjax.model.channel.sensing import is_sampling_instant
from tabjax.sim import channel, integrators, metrics, runtime
from tabjax.model.controllers import Measurement
from tabjax.model.arrays import materialize
from tabjax.sim.integrators import Flow
from tabjax.sim.params import (  # noqa: F401  (the loop's types, public here too)
    DTYPES, LOOPS, Actuator, InitialState, Limits, LoopConfig, Params, Pulse, Timing, get_leaf, sample_time, set_leaf,
    startup_duration,
)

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


class _Carry(NamedTuple):
    k: Any
    flow: Flow
    alpha_compensation: Any
    controller: Any
    mu: Any          # sampled loops: the input the plant received at the end of the last period [N]
    rate_prev: Any
    status: Any
    acc: metrics.Accumulator
    delay_line: Any  # ring buffer of the last max_delay_steps + 1 commands (slot k mod length)
    lyapunov: Any
    channel: Any = ()   # the channel stages' memory (tabjax.sim.channel), () without a force path
    sensing: Any = ()   # _Sensing with the sensing stage, else ()
    drive: Any = ()     # sampled loops with the actuator: its output force at the end of the last period [N]
    force_sensing: Any = ()  # _ForceSensing where the drive's force is sampled (either sensing stage), else ()


class _Sensing(NamedTuple):
    truth: Any      # (max_latency_steps + 1, 3) ring buffer of the true (alpha, alpha_dot, alpha_ddot)
    held: Any       # (3,) the measurement the controller sees: alpha, alpha_dot, alpha_ddot


class _ForceSensing(NamedTuple):
    truth: Any      # (max_latency_steps + 1,) ring buffer of the drive's true force [N]
    held: Any       # the drive force the controller sees [N]


def _total_friction(cfg, model, params, fstate, t, alpha, alpha_dot):
    force = model.force(params.friction, fstate, t, alpha, alpha_dot)
    if cfg.disturbance:
        d = params.disturbance
        force = force + jnp.where((t >= d.start_s) & (t < d.start_s + d.duration_s), d.magnitude, 0.0)
    return force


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


def _where_tree(cond, new, old):
    return jax.tree_util.tree_map(lambda a, b: jnp.where(cond, a, b), new, old)


def _advance(cfg, f, t, flow, compensation, period, memory=(), commit=None):
    """Integrate over one sample: ``substeps`` steps of period / substeps. alpha is summed with
    Kahan compensation in float32 (``compensation`` is its running term). With a ``commit``,
    ``f`` is ``f(memory, t_step)`` -> the right-hand side of one step that starts at t_step with
    the channel's ``memory``, and ``commit(memory, t_step, t_end, y_end)`` the memory after it."""
    increment = integrators.INTEGRATORS[cfg.integrator]
    h = period / cfg.substeps
    compensated = cfg.dtype == "float32"

    def one(i, state):
        y, comp, mem = state
        t_step = t + i * h
        rhs = f if commit is None else f(mem, t_step)
        dy = increment(rhs, t_step, y, h)
        if compensated:
            y_new, comp = integrators.add(y, dy, comp)
        else:
            y_new = integrators.add(y, dy)
        if commit is not None:
            mem = materialize(commit(mem, t_step, t_step + h, y_new))
        return y_new, comp, mem

    if cfg.substeps == 1:
        return one(0, (flow, compensation, memory))
    return lax.fori_loop(0, cfg.substeps, one, (flow, compensation, memory))


def _sense(cfg, params, c, y, true_accel, T):
    """The sensing stage at sample k: record the true state, take a new (latent) sample every
    N_s periods and hold it; noise and quantisation on each new sample."""
    p = params.channel.sensing
    size = cfg.max_latency_steps + 1
    truth = c.sensing.truth.at[c.k % size].set(jnp.stack([y.alpha, y.alpha_dot, true_accel]))
    latency = jnp.clip(jnp.asarray(p.latency_samples).astype(jnp.int32), 0, cfg.max_latency_steps)
    seen = truth[(c.k - latency) % size]
    alpha_m, rate_m = sensors.measure(params.sensor, c.k, seen[0], seen[1], cfg.sensor_noise)
    spacing = jnp.maximum(jnp.round(jnp.asarray(p.period_samples, jnp.result_type(T))), 1.0) * T
    accel_m = jnp.where(params.sensor.accel_measurement == sensors.BACKWARD_DIFFERENCE,
                        jnp.where(c.k > 0, (rate_m - c.sensing.held[1]) / spacing, 0.0), seen[2])
    new = is_sampling_instant(p, c.k)
    held = jnp.where(new, jnp.stack([alpha_m, rate_m, accel_m]), c.sensing.held)
    return held, _Sensing(truth, held)


def _sense_force(cfg, params, c):
    """The drive's force at sample k as sensed: its true value recorded, a new (latent) sample
    every N_f periods, held; with the force-sensing stage, its noise and quantisation."""
    own = params.channel.force_sensing if channel.has_force_sensing(cfg) else None
    period, latency = force_sensing.resolved(own, params.channel.sensing if channel.has_sensing(cfg) else None)
    size = cfg.max_latency_steps + 1
    truth = c.force_sensing.truth.at[c.k % size].set(c.drive)
    seen = truth[(c.k - jnp.clip(latency, 0, cfg.max_latency_steps)) % size]
    if own is not None:
        key = jnp.stack(threefry.fold_in(params.sensor.key, np.uint32(force_sensing.NOISE_STREAM)))
        noise = sensors.standard_normals(key, c.k, jnp.result_type(seen))[0]
        seen = sensors.quantize(seen + own.noise_std_N * noise, own.quantum_N)
    held = jnp.where((c.k % period) == 0, seen, c.force_sensing.held)
    return held, _ForceSensing(truth, held)


def _make_body(cfg: LoopConfig, params: Params, prepared):
    ctrl = controllers.get(cfg.controller)
    fmodel = cfg.friction_model
    rmodel = references.get(cfg.reference)
    dtype = jnp.dtype(cfg.dtype)
    T = params.timing.control_period_s
    tf = params.timing.final_time_s
    target = rmodel.set_point(params.reference) if rmodel.is_step else jnp.zeros((), dtype)
    overshoot_sign = jnp.sign(target - params.initial.alpha_rad)
    friction = lambda fstate, t, a, v: _total_friction(cfg, fmodel, params, fstate, t, a, v)
    force_path = channel.path(cfg)
    integrated = any(force_path.integrated)
    sensing = channel.has_sensing(cfg)
    drive_measured = channel.measures_drive(cfg)
    drive_sensed = drive_measured and (sensing or channel.has_force_sensing(cfg))

    def body(c: _Carry):
        t, dt = sample_time(cfg.startup_steps, cfg.startup_growth, c.k, T)
        alive = c.status == STATUS_CODES["ok"]
        ref = rmodel.evaluate(params.reference, t)
        y = c.flow
        if cfg.loop == "sampled":
            fstate = y.extra
            force = friction(fstate, t, y.alpha, y.alpha_dot)
            if sensing:
                true_accel = plant.acceleration(params.plant, y.alpha, y.alpha_dot, c.mu, force)
                held, sensing_state = _sense(cfg, params, c, y, true_accel, T)
                alpha_m, rate_m, accel = held[0], held[1], held[2]
            else:
                alpha_m, rate_m = sensors.measure(params.sensor, c.k, y.alpha, y.alpha_dot, cfg.sensor_noise)
                accel = jnp.where(
                    params.sensor.accel_measurement == sensors.BACKWARD_DIFFERENCE,
                    jnp.where(c.k > 0, (rate_m - c.rate_prev) / T, 0.0),
                    plant.acceleration(params.plant, y.alpha, y.alpha_dot, c.mu, force),
                )
                sensing_state = c.sensing
            if drive_sensed:
                drive_m, force_state = _sense_force(cfg, params, c)
            else:
                drive_m, force_state = c.drive, c.force_sensing
            meas = Measurement(t, alpha_m, rate_m, accel, drive_m) if drive_measured else Measurement(t, alpha_m, rate_m, accel)
            cstate, mu, f_hat = ctrl.step(prepared, params.nominal, c.controller, meas, ref, T)
            mu, f_hat, force = materialize((mu, f_hat, force))
            if cfg.max_delay_steps:  # a ring buffer: O(1) per step whatever its length
                delay_line, command = _delayed(cfg, params, c, mu)
            else:
                command, delay_line = mu, c.delay_line
            if force_path.stages:
                memory = _where_tree(c.k == 0, channel.init(force_path, params, command, channel.context(t, y, 0.0 * t)),
                                     c.channel)

                def f(mem, t_step):
                    def rhs(tt, z, linearized=False):
                        ctx = channel.context(tt, z, tt - t_step, linearized)
                        u = channel.apply(force_path, params, mem, command, ctx)
                        a = plant.acceleration(params.plant, z.alpha, z.alpha_dot, u, friction(z.extra, tt, z.alpha, z.alpha_dot))
                        return Flow(z.alpha_dot, a, fmodel.rate(params.friction, z.extra, tt, z.alpha, z.alpha_dot))
                    return integrators.Linearized(rhs, functools.partial(rhs, linearized=True))

                def commit(mem, t_step, t_end, z):
                    return channel.advance(force_path, params, mem, command, channel.context(t_end, z, t_end - t_step))

                new_flow, new_comp, new_memory = materialize(
                    _advance(cfg, f, t, y, c.alpha_compensation, T, memory, commit))
                applied = channel.apply(force_path, params, new_memory, command,
                                        channel.context(t + T, new_flow, 0.0 * t))
                new_drive = (channel.drive_force(force_path, params, new_memory, command,
                                                 channel.context(t + T, new_flow, 0.0 * t)) if drive_measured else c.drive)
            else:
                applied, new_memory = params.actuator.gain * command, c.channel

                def f(tt, z):
                    a = plant.acceleration(params.plant, z.alpha, z.alpha_dot, applied, friction(z.extra, tt, z.alpha, z.alpha_dot))
                    return Flow(z.alpha_dot, a, fmodel.rate(params.friction, z.extra, tt, z.alpha, z.alpha_dot))

                new_flow, new_comp, _ = materialize(_advance(cfg, f, t, y, c.alpha_compensation, T))
                new_drive = c.drive
            new_cstate = cstate
        else:
            fstate, cstate0 = y.extra[0], y.extra[1]
            force = friction(fstate, t, y.alpha, y.alpha_dot)
            if sensing:
                held, sensing_state = _sense(cfg, params, c, y, jnp.zeros_like(t), T)
                seen_alpha, seen_rate = held[0], held[1]
            else:
                seen_alpha, seen_rate, sensing_state = y.alpha, y.alpha_dot, c.sensing
            rate_m = seen_rate
            meas = Measurement(t, seen_alpha, seen_rate, jnp.zeros_like(t))
            mu = ctrl.output(prepared, params.nominal, cstate0, meas, ref)
            mu, force = materialize((mu, force))
            f_hat = force
            if cfg.max_delay_steps:
                delay_line, held_command = _delayed(cfg, params, c, mu)
                delayed = params.actuator.delay_steps > 0
            else:
                delay_line, held_command, delayed = c.delay_line, mu, False

            def command_at(tt, z):
                """(command, measurement, reference, friction state, controller state) at (tt, z)."""
                fs, cs = z.extra[0], z.extra[1]
                r = rmodel.evaluate(params.reference, tt)
                m = Measurement(tt, seen_alpha if sensing else z.alpha, seen_rate if sensing else z.alpha_dot,
                                jnp.zeros_like(tt))
                live = ctrl.output(prepared, params.nominal, cs, m, r)
                return jnp.where(delayed, held_command, live) if cfg.max_delay_steps else live, m, r, fs, cs

            def stage_states(mem, z):
                return channel.join(force_path, z.extra[2], mem) if integrated else mem

            def f(mem, t_step):
                def rhs(tt, z, linearized=False):
                    command, m, r, fs, cs = command_at(tt, z)
                    if force_path.stages:
                        states = stage_states(mem, z)
                        ctx = channel.context(tt, z, 0.0 * tt, linearized)
                        u, inputs = channel.chain(force_path, params, states, command, ctx)
                    else:
                        u = params.actuator.gain * command
                    a = plant.acceleration(params.plant, z.alpha, z.alpha_dot, u, friction(fs, tt, z.alpha, z.alpha_dot))
                    extra = (fmodel.rate(params.friction, fs, tt, z.alpha, z.alpha_dot),
                             ctrl.rate(prepared, params.nominal, cs, m, r))
                    if integrated:
                        extra = extra + (channel.rates(force_path, params, states, inputs, ctx),)
                    return Flow(z.alpha_dot, a, extra)
                return integrators.Linearized(rhs, functools.partial(rhs, linearized=True)) if force_path.stages else rhs

            def commit(mem, t_step, t_end, z):
                command = command_at(t_end, z)[0]
                states = channel.advance(force_path, params, stage_states(mem, z), command,
                                         channel.context(t_end, z, 0.0 * t_end))
                return channel.split(force_path, states)[1]

            if force_path.stages:
                first = channel.init(force_path, params, command_at(t, y)[0], channel.context(t, y, 0.0 * t))
                memory = _where_tree(c.k == 0, channel.split(force_path, first)[1], c.channel)
                new_flow, new_comp, new_memory = materialize(
                    _advance(cfg, f, t, y, c.alpha_compensation, dt, memory, commit))
            else:
                new_flow, new_comp, _ = materialize(_advance(cfg, f((), t), t, y, c.alpha_compensation, dt))
                new_memory = c.channel
            applied = params.actuator.gain * held_command  # (carry.mu: read by sampled loops only)
            new_cstate = c.controller
            new_drive, force_state = c.drive, c.force_sensing

        e = materialize(ref.alpha - y.alpha)
        active = alive & (t < tf)
        # the sample at which a rollout fails may compute a non-finite input from its last valid
        # state (an overflowing friction estimate): it is not accumulated, so no metric is NaN
        acc = metrics.update(c.acc, params.metrics, active, t, dt, tf, e, overshoot_sign, y.alpha, target,
                             _finite_or_zero(mu), _finite_or_zero(force - f_hat), params.disturbance.start_s,
                             y.alpha_dot, smooth_settling=cfg.smooth_settling)
        lyap = c.lyapunov
        if cfg.lyapunov and ctrl.diagnostics is not None and cfg.loop == "sampled":
            lyap = _lyapunov_update(c.lyapunov, ctrl.diagnostics(prepared, params.nominal, c.controller, meas, ref),
                                    params, y, ref, force - f_hat, T, t, active)
        new_status = _status(params, new_flow, mu, new_memory)
        new_status = materialize(new_status)
        # a rollout ends at its horizon: past tf (a batch whose rows have different T runs the
        # longest horizon) its state is frozen and its status no longer checked
        keep = active & (new_status == STATUS_CODES["ok"])
        record = Trajectory(t, y.alpha, ref.alpha, y.alpha_dot, mu, force, f_hat)
        carry = _Carry(
            k=c.k + 1,
            flow=_where_tree(keep, new_flow, y),
            alpha_compensation=jnp.where(keep, new_comp, c.alpha_compensation),
            # gated by the status before the step: the controller's update at the failing sample is
            # computed from a valid state and harmless, and a predicate that needs this step's
            # plant update would be fused (recomputed) into every element of the 5 x 5 weights
            controller=_where_tree(alive, new_cstate, c.controller),
            mu=jnp.where(keep, applied, c.mu),
            rate_prev=rate_m,
            status=jnp.where(active, new_status, c.status),
            acc=acc,
            delay_line=_where_tree(alive, delay_line, c.delay_line),
            lyapunov=lyap,
            channel=_where_tree(keep, new_memory, c.channel),
            sensing=_where_tree(alive, sensing_state, c.sensing),
            drive=_where_tree(keep, new_drive, c.drive),
            force_sensing=_where_tree(alive, force_state, c.force_sensing),
        )
        return carry, record

    return body


def _delayed(cfg, params, c, mu):
    """(delay line with mu in slot k, the command of delay_steps samples ago): before the first
    command the line holds 0."""
    size = cfg.max_delay_steps + 1
    delay_line = c.delay_line.at[c.k % size].set(mu)
    lag = jnp.clip(jnp.asarray(params.actuator.delay_steps).astype(jnp.int32), 0, cfg.max_delay_steps)
    return delay_line, delay_line[(c.k - lag) % size]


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
        sensing = _Sensing(jnp.tile(first, (cfg.max_latency_steps + 1, 1)), first)
    drive = zero if channel.measures_drive(cfg) else ()
    sensed = channel.measures_drive(cfg) and (channel.has_sensing(cfg) or channel.has_force_sensing(cfg))
    force = _ForceSensing(jnp.zeros((cfg.max_latency_steps + 1,), dtype), zero) if sensed else ()
    return _Carry(k=jnp.zeros((), jnp.int32), flow=flow, alpha_compensation=zero, controller=cstate, mu=zero,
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
    """Jitted rollout(config, params) -> RolloutResult; config static, params any pytree of
    values (new values never recompile). It does not validate, nor size the delay and latency
    lines: ``actuator.delay_steps`` and ``channel.sensing.latency_samples`` must be at most
    ``cfg.max_delay_steps`` / ``cfg.max_latency_steps`` (a ValueError where the values are
    concrete; under a transformation they cannot be seen and a larger one is clipped to the
    line); :func:`simulate` sizes them, and ``build(..., max_delay_steps=N,
    max_latency_steps=N)`` makes a config for values up to N. A float64 config needs JAX's 64-bit mode (ValueError when
    it is traced without: see tabjax.sim.runtime); :func:`simulate` enables it for the call."""
    _check_lines(cfg, params)
    return _jitted_rollout(cfg, params)


rollout._cache_size = _jitted_rollout._cache_size  # (the compiled programs: the tests count them)


def _check_lines(cfg: LoopConfig, params: Params) -> None:
    """ValueError, one line, for a concrete delay or latency longer than its line (a traced one
    cannot be seen: it is clipped to the line)."""
    import numpy as np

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
    """One rollout with input validation (ValueError naming the field and its range); a float64
    config runs in 64-bit mode whatever the global setting (see tabjax.sim.runtime). The delay
    and latency lines are sized from ``params`` (``actuator.delay_steps``,
    ``channel.sensing.latency_samples``): lengthened where the values ask for more than ``cfg``
    holds, never shortened."""
    from tabjax.sim.validation import validate_params

    cfg = channel.lines_for(cfg, params)
    validate_params(params, cfg)
    with runtime.float64_scope(cfg.dtype):
        return rollout(cfg, params)
