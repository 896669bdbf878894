"""The parameters and the static structure of a rollout: :class:`Params`, the pytree of every
number (each a leaf that can be swept, batched or differentiated), and :class:`LoopConfig`, the
hashable structure a program is compiled for; leaf access by dotted path; the sample times of
the graded start of continuous loops."""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax.numpy as jnp

from tabjax.model import channel, controllers, frictions, _references as references
from tabjax.model.frictions import mixture as friction_mixture
from tabjax.model.channel import ChannelParams
from tabjax.model.plant import PlantParams
from tabjax.model._sensors import SensorParams
from tabjax.sim import _integrators as integrators, _metrics as metrics
from tabjax.sim._metrics import MetricSettings
from tabjax._util.units import DEG



class Pulse(NamedTuple):
    """An extra constant force ``magnitude`` [N] added to F_f on [start_s, start_s + duration_s) [s]."""

    start_s: float = 10.0
    duration_s: float = 1.0
    magnitude: float = 1.0


class InitialState(NamedTuple):
    """alpha(0) [rad] and alpha_dot(0) [rad/s] (paper: 5 deg at rest)."""

    alpha_rad: float = 5.0 * DEG
    alpha_dot_rad_s: float = 0.0


class Timing(NamedTuple):
    """control_period_s: T [s] (the sample interval of metrics in continuous loops);
    final_time_s: tf [s]; metrics integrate over [0, tf)."""

    control_period_s: float = 1e-5
    final_time_s: float = 20.0


class Limits(NamedTuple):
    """Validity range: alpha_min_rad (0.5 deg) < alpha < alpha_max_rad (180 deg) keeps the rollout
    in the constant-curvature model; |alpha_dot| > max_rate_rad_s (1e4 deg/s) counts as diverged."""

    alpha_min_rad: float = 0.5 * DEG
    alpha_max_rad: float = 180.0 * DEG
    max_rate_rad_s: float = 1e4 * DEG


class Actuator(NamedTuple):
    """gain: the plant receives gain * mu while the controller (and its friction estimate) uses
    mu [dimensionless]; delay_steps: the computation delay, the plant receives the command of
    delay_steps samples ago (at most LoopConfig.max_delay_steps; in continuous loops, a delay > 0
    holds the law's output at the sample delay_steps periods ago, 0 keeps it continuous)."""

    gain: float = 1.0
    delay_steps: int = 0


class Params(NamedTuple):
    """Every number of a rollout. ``plant`` is the true plant, ``nominal`` the controller's model."""

    plant: PlantParams
    nominal: PlantParams
    friction: Any
    disturbance: Pulse
    reference: Any
    gains: Any
    sensor: SensorParams
    initial: InitialState
    timing: Timing
    limits: Limits
    metrics: MetricSettings
    actuator: Actuator = Actuator()
    channel: ChannelParams = channel.default_params()


LOOPS = ("sampled", "continuous")
DTYPES = ("float32", "float64")


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """The static structure of a rollout (hashable; a new config compiles a new program).

    n_steps: number of samples (tf / T); substeps: plant steps per sample; record_every: keep
    every n-th sample in the trajectory (0: metrics only; samples 0, n, 2n, ...); unroll: lax.scan unroll factor;
    max_delay_steps: the length of the actuator delay line (actuator.delay_steps may be up to
    this); lyapunov: also accumulate the Lyapunov diagnostics of controllers that
    expose them (reaching condition, fuzzy residual, the sufficient condition's slack);
    smooth_settling: also accumulate settling_time_smooth_s, a differentiable surrogate of the
    settling time (see tabjax/sim/_metrics.py), for gradient search.
    checkpoint_every: for gradients, rematerialise the scan in chunks of this many steps
    (jax.checkpoint): reverse mode then stores one carry per chunk and recomputes inside it, so
    memory grows like n / C + C (sqrt(n) at C ~ sqrt(n)) instead of n; 0 = off.
    startup_steps, startup_growth: continuous loops only, K first steps that grow geometrically
    by the factor r from about T / r^K up to T, so that fast initial transients (the PID's
    M / Kd = 5e-5 s at 5 deg, SMPI's 84 Hz ringing) are resolved; see :func:`sample_time`.
    friction_family: with the mixture friction, the one family of every rollout of this
    program ("" = any, chosen per rollout): only its force is computed, the same number as the
    mixture's (validation refuses rows of another family); a sweep splits its rows by family
    onto such programs.
    """

    controller: str
    n_steps: int
    reference: str = "step"
    friction: str = "sinusoid"
    loop: str = "sampled"
    substeps: int = 1
    integrator: str = "semi_implicit_euler"
    sensor_noise: bool = False
    disturbance: bool = False
    record_every: int = 0
    dtype: str = "float64"
    unroll: int = 1
    startup_steps: int = 0
    startup_growth: float = 1.1
    checkpoint_every: int = 0
    max_delay_steps: int = 0
    channel: tuple = ()
    max_latency_steps: int = 0
    lyapunov: bool = False
    smooth_settling: bool = False
    friction_family: str = ""

    def __post_init__(self):
        # references (a file's or module's component, an object) are kept by their registered name
        object.__setattr__(self, "controller", controllers.resolve(self.controller))
        object.__setattr__(self, "friction", frictions.resolve(self.friction))
        if isinstance(self.channel, tuple):
            object.__setattr__(self, "channel", tuple(channel.resolve(n) for n in self.channel))
        references.get(self.reference)
        if self.friction_family:
            if self.friction != "mixture":
                raise ValueError(f"friction_family: only the mixture friction takes one, not {self.friction!r}")
            friction_mixture.family_name(self.friction_family)
        _check_choice("loop", self.loop, LOOPS)
        _check_choice("integrator", self.integrator, tuple(integrators.INTEGRATORS))
        _check_choice("dtype", self.dtype, DTYPES)
        for name in ("n_steps", "substeps", "unroll"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {value!r}")
        if not isinstance(self.max_delay_steps, int) or self.max_delay_steps < 0:
            raise ValueError(f"max_delay_steps: must be an integer >= 0, got {self.max_delay_steps!r}")
        if not isinstance(self.channel, tuple):
            raise ValueError(f"channel: must be a tuple of stage names, got {self.channel!r}")
        if self.channel != channel.ordered(self.channel):
            raise ValueError(f"channel: stages must be given in the channel's order, "
                             f"{', '.join(channel.ordered(self.channel))}; got {', '.join(self.channel)}")
        if not isinstance(self.max_latency_steps, int) or self.max_latency_steps < 0:
            raise ValueError(f"max_latency_steps: must be an integer >= 0, got {self.max_latency_steps!r}")
        if self.max_latency_steps and not {"sensing", "force_sensing"} & {channel.get(n).kind for n in self.channel}:
            raise ValueError("max_latency_steps: only a channel with a sensing stage (tip or force) has a latency line")
        if not isinstance(self.checkpoint_every, int) or self.checkpoint_every < 0:
            raise ValueError(f"checkpoint_every: must be an integer >= 0, got {self.checkpoint_every!r}")
        if not isinstance(self.record_every, int) or self.record_every < 0:
            raise ValueError(f"record_every: must be an integer >= 0, got {self.record_every!r}")
        if not isinstance(self.startup_steps, int) or self.startup_steps < 0:
            raise ValueError(f"startup_steps: must be an integer >= 0, got {self.startup_steps!r}")
        if self.startup_steps and self.loop != "continuous":
            raise ValueError("startup_steps: only continuous loops take a graded start")
        if not isinstance(self.startup_growth, float) or not 1.0 < self.startup_growth <= 2.0:
            raise ValueError(f"startup_growth: must be a float in (1, 2], got {self.startup_growth!r}")
        if self.loop == "continuous":
            if not controllers.get(self.controller).continuous:
                raise ValueError(f"loop: controller {self.controller!r} has no continuous-time form; use 'sampled'")
            if self.sensor_noise:
                raise ValueError("sensor_noise: only sampled loops take sensor noise")

    @property
    def friction_model(self):
        """The friction model the loop evaluates: the configured one, or the mixture restricted
        to ``friction_family``."""
        if self.friction_family:
            return friction_mixture.restricted(self.friction_family)
        return frictions.get(self.friction)

    @property
    def metric_names(self) -> tuple:
        """The metrics (tabjax/sim/_metrics.py) that apply to this structure."""
        skip = set()
        if not references.get(self.reference).is_step:
            skip.add("overshoot_deg")
        if not self.disturbance:
            skip |= {"disturbance_peak_deg", "disturbance_recovery_s"}
        if not (controllers.get(self.controller).estimates_friction and self.loop == "sampled"):
            skip.add("max_tde_error")
        names = tuple(name for name in metrics.METRIC_NAMES if name not in skip)
        return names + ("settling_time_smooth_s",) if self.smooth_settling else names


def _startup_periods(startup_steps: int, growth: float) -> int:
    """m: the graded start replaces the first m uniform periods (m = 10 for K = 72, r = 1.1)."""
    return max(1, round((1.0 - growth ** (-startup_steps)) / (growth - 1.0)))


def startup_duration(startup_steps: int, growth: float, period_s):
    """Time covered by the graded start [s]: exactly m T, so later samples lie on the grid j T."""
    return _startup_periods(startup_steps, growth) * period_s if startup_steps else 0.0 * period_s


def sample_time(startup_steps: int, growth: float, k, period_s):
    """(t_k, h_k): time [s] of sample k and the step that follows it. Uniform (k T, T) without a
    graded start. With one of K steps and growth r, h_k = c T r^(k-K) for k < K (c ~ 1 scales
    their sum to m T), then T, and t_k = (k - K + m) T, so that the samples after the start lie
    on the same grid as without it (reference corners at multiples of T stay sampled)."""
    kk = k.astype(jnp.result_type(period_s))
    if not startup_steps:
        return kk * period_s, period_s
    r, K, m = growth, startup_steps, _startup_periods(startup_steps, growth)
    scale = m * (r - 1.0) / (1.0 - r ** (-K))
    early = kk < K
    h = jnp.where(early, scale * period_s * r ** jnp.minimum(kk - K, 0.0), period_s)
    t_early = scale * period_s * r ** (-K) * (r**kk - 1.0) / (r - 1.0)
    t = jnp.where(early, t_early, (kk - K + m) * period_s)
    return t, h


def _check_choice(field, value, allowed):
    if value not in allowed:
        raise ValueError(f"{field}: must be one of {', '.join(allowed)}; got {value!r}")


def get_leaf(tree: Any, path: str) -> Any:
    """The leaf (or sub-tree) of ``tree`` at a dotted ``path`` such as ``"gains.a"`` or ``"plant.m"``.

    Args:
        tree: a Params or any NamedTuple pytree.
        path: the dotted path.

    Raises:
        ValueError: the path does not exist (the message lists the fields known there).
    """
    node = tree
    for part in path.split("."):
        if not hasattr(node, "_fields") or part not in node._fields:
            known = ", ".join(getattr(node, "_fields", ()))
            raise ValueError(f"{path}: no field {part!r} here; known: {known}")
        node = getattr(node, part)
    return node


def set_leaf(tree: Any, path: str, value: Any) -> Any:
    """A copy of ``tree`` with the leaf at dotted ``path`` replaced by ``value``.

    Args:
        tree: a Params or any NamedTuple pytree.
        path: the dotted path of an existing leaf (or sub-tree).
        value: its new value (a number, an array, a tracer or a sub-tree).

    Raises:
        ValueError: the path does not exist.
    """
    get_leaf(tree, path)  # names the whole path if it does not exist

    def replace(node, parts):
        head = parts[0]
        new = value if len(parts) == 1 else replace(getattr(node, head), parts[1:])
        return node._replace(**{head: new})

    return replace(tree, path.split("."))
