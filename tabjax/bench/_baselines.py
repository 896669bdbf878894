"""The two JAX baselines of ``python -m tabjax.bench``, the programs a JAX user would write
without tabjax's batch runner, over the same rows (one friction amplitude per row):

- :func:`vmap_scan_program`: ``jax.jit(jax.vmap(row))`` with ``row`` tabjax's own rollout
  (:func:`tabjax.sim._loop.rollout`, a ``lax.scan`` of the same step) on the same Params, closed
  over as constants as the engine folds them in: the same numbers as the engine, without its
  blocks of rows or its sharding over devices;
- :func:`diffrax_program`: the continuous-time comparators' closed loop as one ODE, solved by
  ``diffrax.diffeqsolve`` with an implicit adaptive solver (the library a JAX user would pick for
  a stiff ODE), vmapped over the rows; the tracking integrals are extra states, so that only the
  final state is saved. diffrax is the ``bench`` extra's (``pip install -e ".[bench]"``),
  imported only here, when a diffrax program is built.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from tabjax.model import controllers, frictions, plant, _references as references
from tabjax.model.controllers import Measurement
from tabjax.sim._loop import LoopConfig, Params, rollout, sample_time, set_leaf
from tabjax.sim._metrics import RAD_TO_DEG

ROW_LEAF = "friction.amplitude"  # what the bench's rows vary (run.py: _amplitudes)


def vmap_scan_program(cfg: LoopConfig, params: Params, leaf: str = ROW_LEAF):
    """``jit(vmap(row))``: ``run(values) -> (metrics, status)`` with one rollout per value of
    ``leaf`` (the rest of ``params`` shared), each ``tabjax.rollout(cfg, params)``."""

    def row(value):
        result = rollout(cfg, set_leaf(params, leaf, value))
        return result.metrics, result.status

    return jax.jit(jax.vmap(row))


# diffrax: an L-stable implicit Runge-Kutta method with its adaptive step (the comparators'
# loop is stiff: the PID's fast pole M / Kd is a few microseconds). The tolerances are the ones diffrax's documentation
# suggests by default, ten times tighter than the 1 % the convergence tests accept for a metric
# (tests/sim/test_convergence.py, tests/studies/test_sweep_convergence.py); tests/bench/test_bench.py checks that
# the IAE then agrees with tabjax's converged one within 1 %. Of the Kvaerno methods the
# third-order one took the least time at these tolerances (docs/performance.md).
SOLVER = "Kvaerno3"
DIFFRAX_RTOL = 1e-3
DIFFRAX_ATOL = 1e-6
# float64: in float32 the step size collapses at these tolerances until max_steps ends the solve
DIFFRAX_DTYPE = "float64"
DIFFRAX_MAX_STEPS = 16_384  # far above what a solve takes; bounds a failed one


class Tracking(NamedTuple):
    """The tracking integrals carried as ODE states: iae = int |e| dt [rad s], ise = int e^2 dt
    [rad^2 s], itae = int t |e| dt [rad s^2]."""

    iae: jnp.ndarray
    ise: jnp.ndarray
    itae: jnp.ndarray


class LoopState(NamedTuple):
    """alpha [rad], alpha_dot [rad/s], the controller's and the friction's states, and the integrals."""

    alpha: jnp.ndarray
    alpha_dot: jnp.ndarray
    controller: tuple
    friction: tuple
    tracking: Tracking


def _check_plain_loop(cfg: LoopConfig) -> None:
    ctrl = controllers.get(cfg.controller)
    plain = (cfg.loop == "continuous" and ctrl.continuous and not cfg.channel and not cfg.max_delay_steps
             and not cfg.disturbance and not cfg.sensor_noise and not ctrl.follows)
    if not plain:
        raise ValueError(f"diffrax baseline: a continuous loop without channel, delay, disturbance or sensor "
                         f"noise is required, got {cfg.controller} ({cfg.loop})")


def closed_loop(cfg: LoopConfig, params: Params):
    """(rhs(t, y, args), y0) of the closed loop of ``cfg`` as one ODE in :class:`LoopState`, from
    tabjax's public model functions: the plant (eq. 1), the friction force and its state's rate,
    the law's output and its state's rate (``Controller.output`` / ``rate``), the reference;
    the same right-hand side the engine's continuous loop integrates (tabjax/sim/_loop.py)."""
    _check_plain_loop(cfg)
    dtype = jnp.dtype(cfg.dtype)
    params = jax.tree_util.tree_map(
        lambda x: jnp.asarray(x, dtype) if jnp.issubdtype(jnp.result_type(x), jnp.floating) else x, params)
    ctrl, fmodel, rmodel = controllers.get(cfg.controller), frictions.get(cfg.friction), references.get(cfg.reference)
    friction = fmodel.prepare(params.friction)
    prepared = ctrl.prepare(params.gains, params.nominal)

    def rhs(t, y: LoopState, args):
        ref = rmodel.evaluate(params.reference, t)
        meas = Measurement(t, y.alpha, y.alpha_dot, jnp.zeros_like(t))
        mu = ctrl.output(prepared, params.nominal, y.controller, meas, ref)
        force = fmodel.force(friction, y.friction, t, y.alpha, y.alpha_dot)
        accel = plant.acceleration(params.plant, y.alpha, y.alpha_dot, params.actuator.gain * mu, force)
        e = ref.alpha - y.alpha
        tracking = Tracking(jnp.abs(e), e * e, t * jnp.abs(e))
        return LoopState(y.alpha_dot, accel, ctrl.rate(prepared, params.nominal, y.controller, meas, ref),
                         fmodel.rate(friction, y.friction, t, y.alpha, y.alpha_dot), tracking)

    cast = lambda tree: jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), tree)
    zero = jnp.zeros((), dtype)
    y0 = LoopState(params.initial.alpha_rad, params.initial.alpha_dot_rad_s,
                   cast(ctrl.init(prepared, params.nominal)), cast(fmodel.init(friction)),
                   Tracking(zero, zero, zero))
    return rhs, y0


def covered_time(cfg: LoopConfig, params: Params) -> float:
    """The time [s] tabjax's n_steps samples cover, min(tf, t_{n-1} + h_{n-1}): the interval its
    metrics integrate over (a horizon shorter than the graded start ends inside it)."""
    T = float(params.timing.control_period_s)
    t, h = sample_time(cfg.startup_steps, cfg.startup_growth, jnp.asarray(cfg.n_steps - 1), T)
    return min(float(params.timing.final_time_s), float(t) + float(h))


def diffrax_program(cfg: LoopConfig, params: Params, leaf: str = ROW_LEAF, rtol: float = DIFFRAX_RTOL,
                    atol: float = DIFFRAX_ATOL, max_steps: int = DIFFRAX_MAX_STEPS):
    """``jit(vmap(solve))``: ``run(values) -> (metrics, stats)`` with one ``diffeqsolve`` per value
    of ``leaf``, from t = 0 to :func:`covered_time`, saving the final state only. metrics: iae,
    ise, itae [deg s, deg^2 s, deg s^2] (the integrals; the engine's other metrics are sample
    statistics, and it also gives each row's status); stats: diffrax's accepted and rejected
    step counts and whether the solve succeeded. ImportError when diffrax is not installed."""
    import diffrax

    t1 = covered_time(cfg, params)
    dtype = jnp.dtype(cfg.dtype)
    first_step = float(sample_time(cfg.startup_steps, cfg.startup_growth, jnp.asarray(0),
                                   float(params.timing.control_period_s))[1])

    def row(value):
        rhs, y0 = closed_loop(cfg, set_leaf(params, leaf, value))
        # one state vector: diffrax's implicit stages take no empty sub-trees (a static
        # friction's or LQR's state is ())
        flat0, unravel = ravel_pytree(y0)
        flat_rhs = lambda t, y, args: ravel_pytree(rhs(t, unravel(y), args))[0]
        solution = diffrax.diffeqsolve(
            diffrax.ODETerm(flat_rhs), getattr(diffrax, SOLVER)(), jnp.asarray(0.0, dtype), jnp.asarray(t1, dtype),
            jnp.asarray(first_step, dtype), flat0, saveat=diffrax.SaveAt(t1=True),
            stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol), max_steps=max_steps, throw=False)
        final = unravel(solution.ys[-1]).tracking
        metrics = {"iae": final.iae * RAD_TO_DEG, "ise": final.ise * RAD_TO_DEG**2,
                   "itae": final.itae * RAD_TO_DEG}
        stats = {"accepted_steps": solution.stats["num_accepted_steps"],
                 "rejected_steps": solution.stats["num_rejected_steps"],
                 "successful": solution.result == diffrax.RESULTS.successful}
        return metrics, stats

    return jax.jit(jax.vmap(row))
