"""The two steps of the closed loop (:mod:`tabjax.sim._loop`), each from sample k to k + 1, and
the carry they read.

- :func:`sampled_step`: the controller runs once per period T on what the sensors give, its
  command (through the computation delay) is held (zero-order hold) over ``substeps`` plant
  steps of T / substeps, and the channel's memory is advanced after each plant step; with the
  actuator stage and a law that reads it, the drive's output force is measured too.
- :func:`continuous_step`: a continuous-time controller is integrated together with the plant
  (and the channel's integrated stages) as one ODE over the sample's step.

A builder returns ``step(carry, t, dt, ref) -> Step``: the candidate next state and the sample's
own values; the loop's body ends every sample the same way from it (status, metrics, Lyapunov
diagnostics, the trajectory's record, the state frozen at a failure).
"""
from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from tabjax.model import controllers, plant, _references as references, _sensors as sensors, _threefry as threefry
from tabjax.model._arrays import materialize
from tabjax.model.channel import force_sensing
from tabjax.model.channel.sensing import is_sampling_instant
from tabjax.model.controllers import Measurement
from tabjax.sim import _channel as channel, _integrators as integrators, _metrics as metrics
from tabjax.sim._integrators import Flow
from tabjax.sim._params import LoopConfig, Params


class Carry(NamedTuple):
    """The loop's state between samples (``lax.scan``'s carry)."""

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
    channel: Any = ()   # the channel stages' memory (tabjax.sim._channel), () without a force path
    sensing: Any = ()   # Sensing with the sensing stage, else ()
    drive: Any = ()     # sampled loops with the actuator: its output force at the end of the last period [N]
    force_sensing: Any = ()  # ForceSensing where the drive's force is sampled (either sensing stage), else ()


class Sensing(NamedTuple):
    truth: Any      # (max_latency_steps + 1, 3) ring buffer of the true (alpha, alpha_dot, alpha_ddot)
    held: Any       # (3,) the measurement the controller sees: alpha, alpha_dot, alpha_ddot


class ForceSensing(NamedTuple):
    truth: Any      # (max_latency_steps + 1,) ring buffer of the drive's true force [N]
    held: Any       # the drive force the controller sees [N]


class Step(NamedTuple):
    """One step's result. The candidates for the next carry (kept where the rollout stays valid):
    flow, alpha_compensation, channel (the stages' memory), applied (the plant's input at the end
    of the period [N]), controller, drive [N], delay_line, sensing, force_sensing. The sample's
    own values: measurement, rate (the measured alpha_dot [rad/s]), mu [N], friction (the true
    friction force [N]) and friction_estimate [N]."""

    flow: Flow
    alpha_compensation: Any
    channel: Any
    applied: Any
    controller: Any
    drive: Any
    delay_line: Any
    sensing: Any
    force_sensing: Any
    measurement: Measurement
    rate: Any
    mu: Any
    friction: Any
    friction_estimate: Any


def where_tree(cond, new, old):
    """``new`` where ``cond``, else ``old``, leaf by leaf."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(cond, a, b), new, old)


def _total_friction(cfg, model, params, fstate, t, alpha, alpha_dot):
    force = model.force(params.friction, fstate, t, alpha, alpha_dot)
    if cfg.disturbance:
        d = params.disturbance
        force = force + jnp.where((t >= d.start_s) & (t < d.start_s + d.duration_s), d.magnitude, 0.0)
    return force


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


def _delayed(cfg, params, c, mu):
    """(delay line with mu in slot k, the command of delay_steps samples ago): before the first
    command the line holds 0."""
    size = cfg.max_delay_steps + 1
    delay_line = c.delay_line.at[c.k % size].set(mu)
    lag = jnp.clip(jnp.asarray(params.actuator.delay_steps).astype(jnp.int32), 0, cfg.max_delay_steps)
    return delay_line, delay_line[(c.k - lag) % size]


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
    return held, Sensing(truth, held)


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
    return held, ForceSensing(truth, held)


def _measure_sampled(cfg, params, c, force, T):
    """(alpha, alpha_dot, alpha_ddot as measured, the sensing stage's state) at sample k of a
    sampled loop; ``force``: the true friction [N]."""
    y = c.flow
    if channel.has_sensing(cfg):
        true_accel = plant.acceleration(params.plant, y.alpha, y.alpha_dot, c.mu, force)
        held, sensing_state = _sense(cfg, params, c, y, true_accel, T)
        return held[0], held[1], held[2], sensing_state
    alpha_m, rate_m = sensors.measure(params.sensor, c.k, y.alpha, y.alpha_dot, cfg.sensor_noise)
    accel = jnp.where(
        params.sensor.accel_measurement == sensors.BACKWARD_DIFFERENCE,
        jnp.where(c.k > 0, (rate_m - c.rate_prev) / T, 0.0),
        plant.acceleration(params.plant, y.alpha, y.alpha_dot, c.mu, force),
    )
    return alpha_m, rate_m, accel, c.sensing


def _hold(cfg, params, c, t, command, friction):
    """(flow, Kahan term, channel memory, plant input [N], drive force [N]) one period T after
    sample k at time t [s], ``command`` held over it; ``friction(fstate, t, alpha, alpha_dot)``."""
    fmodel = cfg.friction_model
    force_path = channel.path(cfg)
    T = params.timing.control_period_s
    y = c.flow
    if not force_path.stages:
        applied = params.actuator.gain * command

        def f(tt, z):
            a = plant.acceleration(params.plant, z.alpha, z.alpha_dot, applied, friction(z.extra, tt, z.alpha, z.alpha_dot))
            return Flow(z.alpha_dot, a, fmodel.rate(params.friction, z.extra, tt, z.alpha, z.alpha_dot))

        new_flow, new_comp, _ = materialize(_advance(cfg, f, t, y, c.alpha_compensation, T))
        return new_flow, new_comp, c.channel, applied, c.drive
    memory = where_tree(c.k == 0, channel.init(force_path, params, command, channel.context(t, y, 0.0 * t)), c.channel)

    def f(mem, t_step):
        def rhs(tt, z, linearized=False):
            ctx = channel.context(tt, z, tt - t_step, linearized)
            u = channel.apply(force_path, params, mem, command, ctx)
            a = plant.acceleration(params.plant, z.alpha, z.alpha_dot, u, friction(z.extra, tt, z.alpha, z.alpha_dot))
            return Flow(z.alpha_dot, a, fmodel.rate(params.friction, z.extra, tt, z.alpha, z.alpha_dot))
        return integrators.Linearized(rhs, functools.partial(rhs, linearized=True))

    def commit(mem, t_step, t_end, z):
        return channel.advance(force_path, params, mem, command, channel.context(t_end, z, t_end - t_step))

    new_flow, new_comp, new_memory = materialize(_advance(cfg, f, t, y, c.alpha_compensation, T, memory, commit))
    applied = channel.apply(force_path, params, new_memory, command, channel.context(t + T, new_flow, 0.0 * t))
    new_drive = (channel.drive_force(force_path, params, new_memory, command,
                                     channel.context(t + T, new_flow, 0.0 * t)) if channel.measures_drive(cfg) else c.drive)
    return new_flow, new_comp, new_memory, applied, new_drive


def sampled_step(cfg: LoopConfig, params: Params, prepared):
    """The step of a sampled loop: measure, run ``Controller.step`` once, hold its (delayed)
    command over the period. ``prepared``: the controller's prepared gains."""
    ctrl = controllers.get(cfg.controller)
    friction = functools.partial(_total_friction, cfg, cfg.friction_model, params)
    drive_measured = channel.measures_drive(cfg)
    drive_sensed = drive_measured and (channel.has_sensing(cfg) or channel.has_force_sensing(cfg))
    T = params.timing.control_period_s

    def step(c: Carry, t, dt, ref) -> Step:
        y = c.flow
        force = friction(y.extra, t, y.alpha, y.alpha_dot)
        alpha_m, rate_m, accel, sensing_state = _measure_sampled(cfg, params, c, force, T)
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
        new_flow, new_comp, new_memory, applied, new_drive = _hold(cfg, params, c, t, command, friction)
        return Step(flow=new_flow, alpha_compensation=new_comp, channel=new_memory, applied=applied, controller=cstate,
                    drive=new_drive, delay_line=delay_line, sensing=sensing_state, force_sensing=force_state,
                    measurement=meas, rate=rate_m, mu=mu, friction=force, friction_estimate=f_hat)

    return step


def _command_at(cfg, params, prepared, seen, held_command, delayed):
    """``command_at(tt, z)`` -> (command, measurement, reference, friction state, controller
    state) of a continuous loop at time tt [s] on the state z. ``seen``: the sensing stage's
    held (alpha, alpha_dot), or None where the law reads the state itself; ``held_command``:
    the delay line's output, used where ``delayed``."""
    ctrl = controllers.get(cfg.controller)
    rmodel = references.get(cfg.reference)

    def command_at(tt, z):
        fs, cs = z.extra[0], z.extra[1]
        r = rmodel.evaluate(params.reference, tt)
        m = Measurement(tt, seen[0] if seen is not None else z.alpha, seen[1] if seen is not None else z.alpha_dot,
                        jnp.zeros_like(tt))
        live = ctrl.output(prepared, params.nominal, cs, m, r)
        return jnp.where(delayed, held_command, live) if cfg.max_delay_steps else live, m, r, fs, cs

    return command_at


def _integrate(cfg, params, prepared, c, t, dt, command_at):
    """(flow, Kahan term, channel memory) after the step dt [s] from sample k at time t [s]: the
    plant, the friction state, the controller's state and the integrated stages as one ODE."""
    ctrl = controllers.get(cfg.controller)
    fmodel = cfg.friction_model
    friction = functools.partial(_total_friction, cfg, fmodel, params)
    force_path = channel.path(cfg)
    integrated = any(force_path.integrated)
    y = c.flow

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
            extra = (fmodel.rate(params.friction, fs, tt, z.alpha, z.alpha_dot), ctrl.rate(prepared, params.nominal, cs, m, r))
            if integrated:
                extra = extra + (channel.rates(force_path, params, states, inputs, ctx),)
            return Flow(z.alpha_dot, a, extra)
        return integrators.Linearized(rhs, functools.partial(rhs, linearized=True)) if force_path.stages else rhs

    def commit(mem, t_step, t_end, z):
        command = command_at(t_end, z)[0]
        states = channel.advance(force_path, params, stage_states(mem, z), command, channel.context(t_end, z, 0.0 * t_end))
        return channel.split(force_path, states)[1]

    if not force_path.stages:
        new_flow, new_comp, _ = materialize(_advance(cfg, f((), t), t, y, c.alpha_compensation, dt))
        return new_flow, new_comp, c.channel
    first = channel.init(force_path, params, command_at(t, y)[0], channel.context(t, y, 0.0 * t))
    memory = where_tree(c.k == 0, channel.split(force_path, first)[1], c.channel)
    return materialize(_advance(cfg, f, t, y, c.alpha_compensation, dt, memory, commit))


def continuous_step(cfg: LoopConfig, params: Params, prepared):
    """The step of a continuous loop: the law's output at the sample (for the delay line and the
    metrics), then the law integrated with the plant over the sample's step. ``prepared``: the
    controller's prepared gains."""
    ctrl = controllers.get(cfg.controller)
    friction = functools.partial(_total_friction, cfg, cfg.friction_model, params)
    sensing = channel.has_sensing(cfg)
    T = params.timing.control_period_s

    def step(c: Carry, t, dt, ref) -> Step:
        y = c.flow
        fstate, cstate0 = y.extra[0], y.extra[1]
        force = friction(fstate, t, y.alpha, y.alpha_dot)
        if sensing:
            held, sensing_state = _sense(cfg, params, c, y, jnp.zeros_like(t), T)
            seen_alpha, seen_rate = held[0], held[1]
        else:
            seen_alpha, seen_rate, sensing_state = y.alpha, y.alpha_dot, c.sensing
        meas = Measurement(t, seen_alpha, seen_rate, jnp.zeros_like(t))
        mu = ctrl.output(prepared, params.nominal, cstate0, meas, ref)
        mu, force = materialize((mu, force))
        if cfg.max_delay_steps:
            delay_line, held_command = _delayed(cfg, params, c, mu)
            delayed = params.actuator.delay_steps > 0
        else:
            delay_line, held_command, delayed = c.delay_line, mu, False
        command_at = _command_at(cfg, params, prepared, (seen_alpha, seen_rate) if sensing else None, held_command, delayed)
        new_flow, new_comp, new_memory = _integrate(cfg, params, prepared, c, t, dt, command_at)
        applied = params.actuator.gain * held_command  # (carry.mu: read by sampled loops only)
        return Step(flow=new_flow, alpha_compensation=new_comp, channel=new_memory, applied=applied,
                    controller=c.controller, drive=c.drive, delay_line=delay_line, sensing=sensing_state,
                    force_sensing=c.force_sensing, measurement=meas, rate=seen_rate, mu=mu, friction=force,
                    friction_estimate=force)

    return step
