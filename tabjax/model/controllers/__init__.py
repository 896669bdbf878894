"""Controllers as small init/step pairs over pytrees (the way optax writes its transformations).

A :class:`Controller` bundles pure functions of (gains, nominal model, state, measurement,
reference sample):

    prepare(gains, nominal) -> prepared            # once per rollout, e.g. LQR's Riccati gain
    init(prepared, nominal) -> state               # a NamedTuple of arrays
    step(prepared, nominal, state, meas, ref, period_s) -> (state, mu [N], friction_estimate [N])

``step`` is the sampled-data law: it runs every control period and its mu is held (zero-order
hold). Continuous-time laws (the paper's comparators) also give

    output(prepared, nominal, state, meas, ref) -> mu [N]
    rate(prepared, nominal, state, meas, ref) -> d state / dt

so that the rollout can integrate them together with the plant (``loop="continuous"``); their
``step`` is derived from these by :func:`sampled_from_continuous`. A sliding-mode law may give

    diagnostics(prepared, nominal, state, meas, ref) -> {sliding_surface, boundary_layer,
        fuzzy_term, alpha_dot_a, alpha_ddot_a, robust_gain}

for the Lyapunov diagnostics of the rollout (LoopConfig.lyapunov). Adding a controller is one new
module in this package that defines ``CONTROLLER = Controller(...)``.
"""
from __future__ import annotations

import importlib
import pkgutil
from typing import Any, Callable, NamedTuple, Optional

import jax


class Measurement(NamedTuple):
    """What the controller sees at a sample: t [s], alpha [rad], alpha_dot [rad/s] and the
    acceleration alpha_ddot [rad/s^2] of the configured acceleration measurement."""

    t: Any
    alpha: Any
    alpha_dot: Any
    alpha_ddot: Any


class Controller(NamedTuple):
    """A control law; see the module docstring. ``estimates_friction`` marks laws whose third
    step output is a real friction estimate (otherwise it is zero and not reported)."""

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


def _discover() -> dict[str, Controller]:
    found = {}
    for info in pkgutil.iter_modules(__path__):
        module = importlib.import_module(f"{__name__}.{info.name}")
        controller = getattr(module, "CONTROLLER", None)
        if isinstance(controller, Controller):
            found[controller.name] = controller
    return found


CONTROLLERS: dict[str, Controller] = _discover()
PAPER_ORDER = ("afsmc", "pid", "smpi", "lqr")


def get(name: str) -> Controller:
    """The controller called ``name``, or the switch between laws ``"pid|smpi|lqr"`` (see
    :mod:`tabjax.model.controllers.switch`); ValueError listing the known ones otherwise."""
    if isinstance(name, str) and "|" in name:  # a switch between laws, built on first use
        from tabjax.model.controllers import switch

        return switch.build(name)
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise ValueError(f"controller: unknown controller {name!r}; known: {', '.join(CONTROLLERS)}") from None
