"""A user's controller, friction family and channel stage, as files outside the package
(tests/project/test_user_components.py and tests/studies/test_cluster.py write them)."""
from pathlib import Path

from definition_files import tiny_base

LAWS = '''
"""A user's law: PD on the tracking error with the nominal model's feedforward and the
one-sample time-delay estimate of everything else."""
from typing import Any, NamedTuple

import jax.numpy as jnp

import tabjax


class Gains(NamedTuple):
    kp: float = 4.0      # N/rad
    kd: float = 0.4      # N s/rad


class State(NamedTuple):
    mu_prev: Any


def init(gains, nominal):
    return State(jnp.zeros(()))


def step(gains, nominal, state, meas, ref, period_s):
    e, e_dot = tabjax.tracking_errors(meas, ref)
    f_hat = state.mu_prev - tabjax.plant.inverse_dynamics(nominal, meas.alpha, meas.alpha_dot, meas.alpha_ddot)
    feedforward = tabjax.plant.inverse_dynamics(nominal, meas.alpha, meas.alpha_dot, ref.alpha_ddot)
    mu = feedforward + f_hat + gains.kp * e + gains.kd * e_dot
    return State(mu), mu, f_hat


PD_TDE = tabjax.Controller(name="pd_tde", description="PD + time-delay estimate", gains_type=Gains,
                           prepare=tabjax.identity_prepare, init=init, step=step, estimates_friction=True,
                           settings={"control_period_s": 2e-5})
PLAIN = PD_TDE._replace(name="pd_tde_plain", settings=None)
NOT_A_CONTROLLER = {"name": "dict"}
SHADOW = PD_TDE._replace(name="pid")


def bad_step(gains, nominal, state, meas, ref, period_s):
    mu = gains.kp * (ref.alpha - meas.alpha)
    return state, mu      # no friction estimate


def vector_step(gains, nominal, state, meas, ref, period_s):
    mu = gains.kp * (ref.alpha - meas.alpha)
    return State(jnp.zeros(3)), mu, 0.0 * mu    # the state changes shape


TWO_OUTPUTS = PD_TDE._replace(name="two_outputs", step=bad_step)
GROWING_STATE = PD_TDE._replace(name="growing_state", step=vector_step)
'''

FRICTION = '''
"""A user's friction family: smoothed Coulomb friction."""
from typing import NamedTuple

import jax.numpy as jnp

import tabjax


class CoulombParams(NamedTuple):
    level_N: float = 0.5
    smoothing_rad_s: float = 0.05


def force(p, state, t, alpha, alpha_dot):
    return p.level_N * jnp.tanh(alpha_dot / p.smoothing_rad_s)


COULOMB = tabjax.FrictionModel(name="smooth_coulomb", description="Fc tanh(alpha_dot / v)", params_type=CoulombParams,
                               init=tabjax.no_state, force=force, rate=tabjax.no_rate, positive=("smoothing_rad_s",))
'''

STAGE = '''
"""A user's transmission stage: a dead zone of half-width w (no memory)."""
from typing import NamedTuple

import jax.numpy as jnp

import tabjax


class DeadZoneParams(NamedTuple):
    half_width_N: float = 0.02


def init(p, u):
    return ()


def output(p, state, u, ctx):
    return jnp.sign(u) * jnp.maximum(jnp.abs(u) - p.half_width_N, 0.0)


def advance(p, state, u, ctx):
    return ()


DEADZONE = tabjax.ChannelStage(name="dead_zone", kind="transmission", description="dead zone",
                               params_type=DeadZoneParams, init=init, output=output, advance=advance,
                               nonnegative=("half_width_N",))
'''


def write_components(directory: Path) -> Path:
    """The three files under ``directory``."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "my_laws.py").write_text(LAWS)
    (directory / "my_friction.py").write_text(FRICTION)
    (directory / "my_stage.py").write_text(STAGE)
    return directory


SWEEP = {   # the user's law, friction family and stage named by file, relative to the definition's directory
    "description": "a user's controller, friction family and channel stage, by file reference",
    "controllers": ["components/my_laws.py:PD_TDE"], "seed": 0,
    "base": tiny_base(0.6, friction="components/my_friction.py:COULOMB",
                      channel=["actuator", "components/my_stage.py:DEADZONE"],
                      set={"channel.actuator.time_constant_s": 1e-4}),
    "axis": [{"leaf": "gains.kp", "linspace": [2.0, 6.0, 3]},
             {"leaf": "channel.transmission.half_width_N", "values": [0.0, 0.05]}],
}
