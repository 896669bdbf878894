"""Drive-model time-delay estimate: the proposed controller (paper eq. 6-20) whose friction
estimate pairs the measured acceleration with the force a nominal model of the drive predicts
from the controller's own command history.

Written on tabjax's public extension API only (``import tabjax``): it wraps the proposed
controller, ``tabjax.get_controller("afsmc")``, and changes one input of its step.

Without a force sensor the controller runs the drive it believes it has: the known computation
delay d_hat, the optional saturation u_max_hat, and a first-order lag tau_hat, exact over the
period (the command is held):

    u_hat[k] = beta_hat u_hat[k - 1] + (1 - beta_hat) sat(mu_c[k - 1 - d_hat]),
    beta_hat = exp(-T / tau_hat)   (tau_hat = 0: u_hat[k] = sat(mu_c[k - 1 - d_hat]))
    F_hat = u_hat[k] - M_bar alpha_ddot - C_bar alpha_dot - G_bar

u_hat[k] is the drive's output at t_k, the force the acceleration measured at sample k (ideal)
was produced under; u_hat = 0 and mu_c = 0 before the first command (the drive at rest). With
tau_hat = tau_a, d_hat = d and the saturation known, u_hat is the drive's force to round-off
and the estimate is the force-measuring TDE's (:mod:`tabjax.comparators.tde_force`) with an
exact sensor. At tau_hat = 0, d_hat = 0 and no saturation u_hat[k] = mu_c[k - 1] and the law is
the proposed controller operation for operation.

The model is gain leaves: ``drive_time_constant_s`` tau_hat >= 0 [s] (default 1e-3 s, the
hardware preset's drive), ``drive_force_limit_N`` u_max_hat >= 0 [N] (default 0: no saturation)
and ``known_delay_samples`` d_hat (a float leaf cast to an integer in [0, MAX_DELAY_SAMPLES]; the
default -1, any negative value, means the loop's own actuator.delay_steps, as the delay-aware
TDE's: ``follows``). tau_hat and u_max_hat are the controller's beliefs, not the loop's: a
mismatch study sweeps tau_hat / tau_a (docs/comparators.md).

What remains under a mismatch, and the sampled sliding loop's stability in g = (a + b / Delta) T
/ M and tau_a / T: docs/comparators.md, "Drive-aware TDE". Default gains: the delay-aware TDE's
(the paper's a, b, c, L and fuzzy sets, Delta = 1.0 rad/s).
"""
from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax.numpy as jnp

import tabjax

AFSMC = tabjax.get_controller("afsmc")
_PAPER = AFSMC.gains_type()

#: the static number of past commands kept: known_delay_samples is clipped to [0, MAX_DELAY_SAMPLES]
MAX_DELAY_SAMPLES = 16


class DriveModelGains(NamedTuple):
    """The proposed controller's gains (a [N s/rad], b [N], c [1/s], L, boundary_layer Delta
    [rad/s], fuzzy sets) and the drive model: drive_time_constant_s tau_hat >= 0 [s] (0: no lag),
    known_delay_samples d_hat [samples] (negative: the loop's actuator.delay_steps) and
    drive_force_limit_N u_max_hat >= 0 [N] (0: no saturation)."""

    a: float = _PAPER.a
    b: float = _PAPER.b
    c: float = _PAPER.c
    L: float = _PAPER.L
    boundary_layer: float = 1.0
    fuzzy: Any = _PAPER.fuzzy
    drive_time_constant_s: float = 1e-3
    known_delay_samples: float = -1.0
    drive_force_limit_N: float = 0.0


class DriveModelState(NamedTuple):
    """theta: the proposed controller's 25 fuzzy weights; mu_prev: mu_c[k - 1] [N]; past:
    mu_c[k - 2], ..., mu_c[k - 1 - MAX_DELAY_SAMPLES] [N] (newest first, 0 before the first
    command); drive: the model's drive force at the last sample, u_hat[k - 1] [N]."""

    theta: Any
    mu_prev: Any
    past: Any
    drive: Any


def afsmc_gains(gains: DriveModelGains):
    """The proposed controller's gains within ``gains``."""
    return AFSMC.gains_type(**{f: getattr(gains, f) for f in AFSMC.gains_type._fields})


@functools.cache
def _afsmc_state_type():
    return type(AFSMC.init(_PAPER, tabjax.PlantParams()))


def init(gains: DriveModelGains, nominal) -> DriveModelState:
    """The proposed controller's initial state, no past commands, the drive at rest."""
    inner = AFSMC.init(afsmc_gains(gains), nominal)
    return DriveModelState(theta=inner.theta, mu_prev=inner.mu_prev,
                           past=tuple(jnp.zeros(()) for _ in range(MAX_DELAY_SAMPLES)), drive=jnp.zeros(()))


def applied_command(gains: DriveModelGains, history):
    """mu_c[k - 1 - d_hat] from history = (mu_c[k - 1], mu_c[k - 2], ...): d_hat cast to an
    integer and clipped to [0, MAX_DELAY_SAMPLES], by a chain of selects (exact, and elementwise
    over a batch)."""
    index = jnp.clip(jnp.asarray(gains.known_delay_samples).astype(jnp.int32), 0, MAX_DELAY_SAMPLES)
    out = history[0]
    for i in range(1, len(history)):
        out = jnp.where(index == i, history[i], out)
    return out


def predicted_drive(gains: DriveModelGains, previous, command, period_s):
    """u_hat[k] [N] from u_hat[k - 1] under the command held over the period: the exact
    first-order step toward sat(command) (the command itself where u_max_hat <= 0; sat(command)
    where tau_hat <= 0)."""
    limit = gains.drive_force_limit_N
    target = jnp.where(limit > 0, jnp.clip(command, -limit, limit), command)
    tau = gains.drive_time_constant_s
    lagged = tau > 0
    beta = jnp.exp(-period_s / jnp.where(lagged, tau, 1.0))
    return jnp.where(lagged, beta * previous + (1.0 - beta) * target, target)


def step(gains: DriveModelGains, nominal, state: DriveModelState, meas, ref, period_s):
    """One control sample: the proposed controller's step with mu_prev replaced by the model's
    drive force u_hat[k]. Returns (new state, mu [N], F_hat [N])."""
    history = (state.mu_prev,) + tuple(state.past)  # mu_c[k - 1], mu_c[k - 2], ...
    drive = predicted_drive(gains, state.drive, applied_command(gains, history), period_s)
    paired = _afsmc_state_type()(theta=state.theta, mu_prev=drive)
    inner, mu, f_hat = AFSMC.step(afsmc_gains(gains), nominal, paired, meas, ref, period_s)
    return DriveModelState(theta=inner.theta, mu_prev=mu, past=history[:-1], drive=drive), mu, f_hat


def diagnostics(gains: DriveModelGains, nominal, state: DriveModelState, meas, ref) -> dict:
    """The proposed controller's Lyapunov quantities (they do not depend on the estimate's pairing)."""
    inner = _afsmc_state_type()(theta=state.theta, mu_prev=state.mu_prev)
    return AFSMC.diagnostics(afsmc_gains(gains), nominal, inner, meas, ref)


FOLLOWS = (("gains.known_delay_samples", "actuator.delay_steps"),)

CONTROLLER = tabjax.Controller(
    name="tde_drive_model",
    description="the proposed controller with eq. 16 paired with the force a nominal drive model (delay, lag, "
                "saturation) predicts",
    gains_type=DriveModelGains,
    prepare=tabjax.identity_prepare,
    init=init,
    step=step,
    estimates_friction=True,
    diagnostics=diagnostics,
    settings=dict(control_period_s=1e-5, plant_step_s=1e-5),  # the proposed controller's converged period
    follows=FOLLOWS,
)
