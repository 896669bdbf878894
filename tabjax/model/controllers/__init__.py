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
module in this package that defines ``CONTROLLER = Controller(...)``, or, outside the package, a
file or module that defines one, named by reference (``my_laws.py:PD_TDE``, ``mypkg.laws:STA``)
or installed as a ``tabjax.controllers`` entry point (:mod:`tabjax.model.components`).
"""
from __future__ import annotations

import importlib
import pkgutil
from typing import Any, Callable, NamedTuple, Optional

import jax

from tabjax.model import components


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


def _discover() -> dict[str, Controller]:
    found = {}
    for info in pkgutil.iter_modules(__path__):
        module = importlib.import_module(f"{__name__}.{info.name}")
        controller = getattr(module, "CONTROLLER", None)
        if isinstance(controller, Controller):
            found[controller.name] = controller
    return found


DIAGNOSTIC_KEYS = ("sliding_surface", "boundary_layer", "fuzzy_term", "alpha_dot_a", "alpha_ddot_a", "robust_gain")


def check(ctrl: Controller) -> None:
    """ValueError unless ``ctrl``'s functions return what the loop expects, by one traced call
    (``jax.eval_shape``, nothing computed) with its default gains and the paper's nominal model."""
    from tabjax.model import components
    from tabjax.model.plant import PlantParams
    from tabjax.model.references import ReferenceSample

    for field in ("prepare", "init", "step"):
        if not callable(getattr(ctrl, field)):
            raise ValueError(f"{field} must be a function, got {type(getattr(ctrl, field)).__name__}")
    if (ctrl.output is None) != (ctrl.rate is None):
        raise ValueError("a continuous-time law gives both output and rate (or neither)")
    if not isinstance(ctrl.gains_type, type) or not hasattr(ctrl.gains_type, "_fields"):
        raise ValueError(f"gains_type must be a NamedTuple class, got {ctrl.gains_type!r}")
    follows = ctrl.follows
    if not (isinstance(follows, tuple) and all(isinstance(p, tuple) and len(p) == 2 and all(isinstance(x, str) for x in p)
                                               and p[0].startswith("gains.") for p in follows)):
        raise ValueError(f"follows must be a tuple of ('gains.LEAF', 'PARAMS.LEAF') pairs, got {follows!r}")
    from tabjax.model import channel

    if not (isinstance(ctrl.requires, tuple) and all(k in channel.KINDS for k in ctrl.requires)):
        raise ValueError(f"requires must be a tuple of channel stage kinds ({', '.join(channel.KINDS)}), "
                         f"got {ctrl.requires!r}")
    if ctrl.settings is not None and not isinstance(ctrl.settings, dict):
        raise ValueError(f"settings must be a dict of tabjax.Settings fields or None, got {type(ctrl.settings).__name__}")
    try:
        gains = ctrl.gains_type()
    except TypeError as exc:
        raise ValueError(f"gains_type() must build the default gains (every field with a default): {exc}") from None

    def probe(gains, nominal, alpha, zero, period_s):
        prepared = ctrl.prepare(gains, nominal)
        state = ctrl.init(prepared, nominal)
        meas = Measurement(zero, alpha, zero, zero)
        ref = ReferenceSample(alpha, zero, zero)
        out = ctrl.step(prepared, nominal, state, meas, ref, period_s)
        continuous = (ctrl.output(prepared, nominal, state, meas, ref),
                      ctrl.rate(prepared, nominal, state, meas, ref)) if ctrl.continuous else None
        diag = ctrl.diagnostics(prepared, nominal, state, meas, ref) if ctrl.diagnostics is not None else None
        return state, out, continuous, diag

    state, out, continuous, diag = jax.eval_shape(probe, gains, PlantParams(), 0.35, 0.0, 1e-5)
    if not isinstance(out, tuple) or len(out) != 3:
        raise ValueError(f"step must return (state, mu, friction_estimate), got {components.describe_tree(out)}")
    components.same_structure("step's new state", out[0], state)
    components.scalar("step's mu", out[1])
    components.scalar("step's friction_estimate", out[2])
    if continuous is not None:
        components.scalar("output", continuous[0])
        components.same_structure("rate", continuous[1], state)
    if diag is not None:
        if not isinstance(diag, dict) or set(diag) != set(DIAGNOSTIC_KEYS):
            raise ValueError(f"diagnostics must return a dict with the keys {', '.join(DIAGNOSTIC_KEYS)}")


PAPER_ORDER = ("afsmc", "pid", "smpi", "lqr")
CONTROLLERS = components.Registry("controller", "tabjax.controllers", Controller, _discover(), check)


def get(name) -> Controller:
    """The controller ``name`` refers to (a name, ``file.py:ATTR``, ``module:ATTR``, a Controller
    object: :mod:`tabjax.model.components`), or the switch between laws ``"pid|smpi|lqr"`` (see
    :mod:`tabjax.model.controllers.switch`); one-line ValueError otherwise."""
    if isinstance(name, str) and "|" in name:  # a switch between laws, built on first use
        from tabjax.model.controllers import switch

        return switch.build(name)
    return CONTROLLERS.get(name)


def resolve(ref) -> str:
    """The name under which the controller ``ref`` refers to is registered (see :func:`get`)."""
    if isinstance(ref, str) and "|" in ref:
        switch_ctrl = get(ref)
        return switch_ctrl.name
    return CONTROLLERS.resolve(ref)
