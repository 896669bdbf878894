"""Delay-aware time-delay estimate: the proposed controller (paper eq. 6-20) whose friction
estimate pairs the measured acceleration with the command that caused it.

Written on tabjax's public extension API only (``import tabjax``): it wraps the proposed
controller, ``tabjax.get_controller("afsmc")``, and changes one input of its step.

With a computation delay of d samples the plant receives, over [k - 1, k], the command
mu_c[k - 1 - d], and the acceleration measured at sample k (ideal, or the backward difference of
the rate) is the one that command produced. Eq. 16 pairs it with mu_c[k - 1]:

    F_hat = mu_c[k - 1] - M_bar alpha_ddot - C_bar alpha_dot - G_bar             (eq. 16)
          = F_f + (mu_c[k - 1] - mu_c[k - 1 - d])        (nominal model, exact measurement)

so under a delay the estimate's error is the change of the command over the last d samples, and
the command's recursion mu_c[k] = mu_c[k - 1] - mu_c[k - 1 - d] + ... has roots on or outside the
unit circle for every d >= 1 (z^(d+1) - z^d + 1: |z| = 1 at d = 1, outside beyond): the proposed
controller's delay margin is 0 samples. This variant uses

    F_hat = mu_c[k - 1 - d] - M_bar alpha_ddot - C_bar alpha_dot - G_bar

with d = ``known_delay_samples`` (a float leaf cast to an integer and clipped to
[0, MAX_DELAY_SAMPLES]; MAX_DELAY_SAMPLES = 16 commands are kept, one scalar each). Everything else
is the proposed controller's step (eq. 18-20), called with its state's ``mu_prev`` replaced by
mu_c[k - 1 - d]; at d = 0 it is the proposed controller operation for operation.
``known_delay_samples`` < 0 (the default, -1) means "the loop's own computation delay": the
controller declares ``follows = (("gains.known_delay_samples", "actuator.delay_steps"),)``, by
which the loop replaces a negative value by ``actuator.delay_steps`` at the start of each rollout.
A negative value that reaches the law itself (a direct call of ``step``) acts as 0.

What remains under a known delay. With the estimate paired right, mu_c[k] = H(t_k) + a s_k +
b sat(s_k / Delta) + theta^T phi (H = C alpha_dot + G + F_f, nominal model), the plant receives it
d samples later, and inside the boundary layer the sliding variable obeys, sampled,

    s[k + 1] = s[k] - g s[k - d],      g = (a + b / Delta) T / M(alpha)

stable iff 0 < g < 2 sin(pi / (2 (2 d + 1))): g < 1, 0.618, 0.445, 0.347 for d = 1, 2, 3, 4.
At the paper's gains (a = 5, b = 2) and the proposed controller's Delta = 0.1 rad/s, a + b / Delta
= 25 N s/rad; at T = 2e-5 s (the margins' period, sweeps/margins.toml) and 20 deg
(M = 6.2e-4) g = 0.81, so the known-delay loop is stable for d = 1 only; at 25 deg (M = 3.9e-4),
g = 1.27.

Default gains: the paper's a = 5, b = 2, c = 2, L = 2 and fuzzy sets, and a boundary layer
Delta = 1.0 rad/s (the proposed controller's is 0.1): a + b / Delta = 7, g = 0.23 at 20 deg and
0.36 at 25 deg for T = 2e-5 s, stable to d = 6 at 20 deg and d = 3 at 25 deg (about twice that
at the converged T = 1e-5 s). Delta only sets the in-layer gain: the 15 deg step starts inside
it (s(0) = c e(0) = 0.52 rad/s), the sliding time constant M / (a + b / Delta) stays below
1.5 ms over 5-25 deg, hundreds of times faster than the surface's own 1 / c = 0.5 s, and the
residual the wider layer leaves on s, (estimate error) / (a + b / Delta), is of order 1e-5 rad/s.
Measured (docs/comparators_part_a.md), tracking_step and tracking_sine at T = 2e-5 s, 5 s,
float64, known delay = actuator delay: the paper's specification (settling <= 3 s, overshoot
<= 0.5 deg, final error <= 0.05 deg) holds with an unchanged response (total variation of the
input within 0.1 % of d = 0's) up to d = 6 (step and sine; 13 and 14 at T = 1e-5 s), as the
analysis predicts; the proposed controller fails it at d = 1 (its input runs away: margin 0).
At the proposed controller's Delta = 0.1 the delay-aware law is clean to d = 1 only; from d = 2
it still meets the specification (to d = 4 on the sine, 6 on the step) but in a limit cycle of
the sliding variable across the layer, the input's total variation 3e4 times d = 0's: hence the
wider default. At d = 0 the law is the proposed controller's (at the paper's Delta, run it with
``boundary_layer=0.1``).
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


class DelayAwareGains(NamedTuple):
    """The proposed controller's gains (a [N s/rad], b [N], c [1/s], L, boundary_layer Delta
    [rad/s], fuzzy sets) and known_delay_samples d, the computation delay eq. 16 accounts for
    (samples, a float leaf; negative: the loop's actuator.delay_steps)."""

    a: float = _PAPER.a
    b: float = _PAPER.b
    c: float = _PAPER.c
    L: float = _PAPER.L
    boundary_layer: float = 1.0
    fuzzy: Any = _PAPER.fuzzy
    known_delay_samples: float = -1.0


class DelayAwareState(NamedTuple):
    """theta: the proposed controller's 25 fuzzy weights; mu_prev: the command of the last sample
    mu_c[k - 1] [N]; past: the commands mu_c[k - 2], ..., mu_c[k - 1 - MAX_DELAY_SAMPLES] [N]
    (newest first, one scalar each; 0 before the first command, as the loop's delay line)."""

    theta: Any
    mu_prev: Any
    past: Any


def afsmc_gains(gains: DelayAwareGains):
    """The proposed controller's gains within ``gains``."""
    return AFSMC.gains_type(**{f: getattr(gains, f) for f in AFSMC.gains_type._fields})


@functools.cache
def _afsmc_state_type():
    """The proposed controller's state type, AFSMCState(theta, mu_prev) (from its init)."""
    return type(AFSMC.init(_PAPER, tabjax.PlantParams()))


def _afsmc_state(state: DelayAwareState, mu_prev):
    """The proposed controller's state with the command ``mu_prev`` as its mu_{k-1}."""
    return _afsmc_state_type()(theta=state.theta, mu_prev=mu_prev)


def init(gains: DelayAwareGains, nominal) -> DelayAwareState:
    """The proposed controller's initial state (theta = 0, no previous input) and no past commands."""
    inner = AFSMC.init(afsmc_gains(gains), nominal)
    return DelayAwareState(theta=inner.theta, mu_prev=inner.mu_prev,
                           past=tuple(jnp.zeros(()) for _ in range(MAX_DELAY_SAMPLES)))


def delay_index(gains: DelayAwareGains):
    """d as an index into [mu_c[k - 1], mu_c[k - 2], ...]: known_delay_samples cast to an integer
    and clipped to [0, MAX_DELAY_SAMPLES] (negative: 0)."""
    return jnp.clip(jnp.asarray(gains.known_delay_samples).astype(jnp.int32), 0, MAX_DELAY_SAMPLES)


def select(index, values):
    """values[index] for an integer index (under vmap: batched) in [0, len(values)), by a chain
    of selects: exact, values[0] bit for bit at index 0, and elementwise over a batch (an index
    into jnp.stack(values) by a batched value is a gather instead)."""
    out = values[0]
    for i in range(1, len(values)):
        out = jnp.where(index == i, values[i], out)
    return out


def step(gains: DelayAwareGains, nominal, state: DelayAwareState, meas, ref, period_s):
    """One control sample: the proposed controller's step on its state with mu_prev replaced by
    mu_c[k - 1 - d], the command that produced the acceleration measured now (eq. 16 paired
    right). Returns (new state, mu [N], F_hat [N])."""
    history = (state.mu_prev,) + tuple(state.past)  # mu_c[k - 1], mu_c[k - 2], ...
    caused = select(delay_index(gains), history)
    inner, mu, f_hat = AFSMC.step(afsmc_gains(gains), nominal, _afsmc_state(state, caused), meas, ref, period_s)
    return DelayAwareState(theta=inner.theta, mu_prev=mu, past=history[:-1]), mu, f_hat


def diagnostics(gains: DelayAwareGains, nominal, state: DelayAwareState, meas, ref) -> dict:
    """The proposed controller's Lyapunov quantities (they do not depend on the estimate's pairing)."""
    return AFSMC.diagnostics(afsmc_gains(gains), nominal, _afsmc_state(state, state.mu_prev), meas, ref)


FOLLOWS = (("gains.known_delay_samples", "actuator.delay_steps"),)

CONTROLLER = tabjax.Controller(
    name="delay_aware_tde",
    description="the proposed controller with eq. 16 paired with the command the known computation delay applied",
    gains_type=DelayAwareGains,
    prepare=tabjax.identity_prepare,
    init=init,
    step=step,
    estimates_friction=True,
    diagnostics=diagnostics,
    settings=dict(control_period_s=1e-5, plant_step_s=1e-5),  # the proposed controller's converged period
    follows=FOLLOWS,
)
