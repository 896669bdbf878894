"""The types the control laws are built of (:mod:`tabjax.model.controllers` describes them): what a
law sees, a law, and the helpers the shipped laws share."""
from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional

import jax


class Measurement(NamedTuple):
    """What the controller sees at a sample: t [s], alpha [rad], alpha_dot [rad/s] and the
    acceleration alpha_ddot [rad/s^2] of the configured acceleration measurement; drive_force
    [N]: the drive's output force (after the actuator stage, before the sheath) as sensed
    (:mod:`tabjax.model.channel.force_sensing`), where a sampled loop runs the actuator stage
    and the law declares it reads it (``Controller.requires``); 0 otherwise."""

    t: Any
    alpha: Any
    alpha_dot: Any
    alpha_ddot: Any
    drive_force: Any = 0.0


class Controller(NamedTuple):
    """A control law; see the module docstring. ``estimates_friction`` marks laws whose third
    step output is a real friction estimate (otherwise it is zero and not reported).
    ``settings``: the law's default run settings, a dict of :class:`tabjax.Settings` fields
    (``control_period_s``, ``plant_step_s``, ``loop``, ``integrator``...); None runs it as a
    sampled law at the proposed controller's converged period (``DEFAULT_SETTINGS``).
    ``follows``: (gains leaf, params leaf) pairs, e.g. ``("gains.known_delay_samples",
    "actuator.delay_steps")``: at the start of each rollout a negative value of the gains leaf is
    replaced by the other leaf's (a law that knows the loop's own computation delay).
    ``requires``: the channel stage kinds the law reads a measurement of (``("actuator",)``:
    ``Measurement.drive_force``); a sampled loop without them is refused by the validation."""

    name: str
    description: str
    gains_type: type
    prepare: Callable[..., Any]
    init: Callable[..., Any]
    step: Callable[..., Any]
    output: Optional[Callable[..., Any]] = None
    rate: Optional[Callable[..., Any]] = None
    estimates_friction: bool = False
    diagnostics: Optional[Callable[..., Any]] = None
    settings: Optional[dict] = None
    follows: tuple = ()
    requires: tuple = ()

    @property
    def continuous(self) -> bool:
        """True when the law has a continuous-time form (output and rate)."""
        return self.output is not None and self.rate is not None


def identity_prepare(gains, nominal):
    """prepare for laws whose gains are used as given."""
    return gains


def sampled_from_continuous(output, rate):
    """The sampled-data step of a continuous-time law: evaluate mu at the sample and advance the
    controller state by forward Euler over the control period."""

    def step(prepared, nominal, state, meas, ref, period_s):
        mu = output(prepared, nominal, state, meas, ref)
        d_state = rate(prepared, nominal, state, meas, ref)
        new_state = jax.tree_util.tree_map(lambda x, dx: x + period_s * dx, state, d_state)
        return new_state, mu, 0.0 * mu

    return step


def tracking_errors(meas: Measurement, ref):
    """e = alpha_d - alpha [rad] and e_dot = alpha_d_dot - alpha_dot [rad/s] (eq. 6)."""
    return ref.alpha - meas.alpha, ref.alpha_dot - meas.alpha_dot
