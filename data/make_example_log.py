"""Make data/example_log.csv: a SYNTHETIC robot log, from a known model in closed loop.

    python data/make_example_log.py            # writes data/example_log.csv (10 s at 1 kHz)

A PID written on tabjax's public API tracks the paper's sine (15 deg + 5 deg sin t) at 1 kHz
from a noisy angle (0.02 deg) and rate (0.5 deg/s); its command passes two samples of delay, a
drive of 4 ms and 0.02 N of play into a plant of 12 g with Stribeck friction. The log holds
what the controller commanded and what it measured (the noise tabjax drew, recomputed from the
same key): t_s, command_N, angle_deg. TRUTH below is the model it was made from; tabjax
identify should find it (docs/identify.md).
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

HERE = Path(__file__).resolve().parent
TRUTH = {"plant.m": 0.012, "channel.actuator.time_constant_s": 4e-3, "channel.transmission.half_width_N": 0.02,
         "actuator.delay_steps": 2, "friction.coulomb_N": 0.05, "friction.static_N": 0.08,
         "friction.stribeck_velocity_rad_s": 0.2, "friction.viscous_N_s_rad": 0.01,
         "friction.smoothing_velocity_rad_s": 0.05}
NOISE_DEG, RATE_NOISE_DEG_S = 0.02, 0.5


def main(out: Path = HERE / "example_log.csv", duration_s: float = 10.0) -> Path:
    import jax
    import jax.numpy as jnp
    import tabjax as tj
    from tabjax.model import _sensors as sensors
    from tabjax.sim import _runtime as runtime
    from tabjax.sim import InitialState

    class Gains(NamedTuple):
        kp: float = 4.0
        ki: float = 20.0
        kd: float = 0.05

    class State(NamedTuple):
        integral: Any

    def step(g, nominal, state, meas, ref, period_s):
        e, e_dot = tj.tracking_errors(meas, ref)
        integral = state.integral + e * period_s
        mu = g.kp * e + g.ki * integral + g.kd * e_dot
        return State(integral), mu, jnp.zeros_like(mu)

    pid = tj.Controller(name="example_log_pid", description="PID of the example log", gains_type=Gains,
                        prepare=tj.identity_prepare, init=lambda g, n: State(jnp.zeros(())), step=step)
    exp = dataclasses.replace(tj.EXPERIMENTS["tracking_sine"], friction="stribeck", friction_params=None)
    cfg, params = tj.build(exp, pid, settings=tj.Settings(control_period_s=1e-3, plant_step_s=1e-4),
                           channel=("actuator", "play"), final_time_s=duration_s, record_every=1, sensor_noise=True,
                           initial=InitialState(alpha_rad=15 * np.pi / 180, alpha_dot_rad_s=0.0))
    for leaf, value in TRUTH.items():
        params = tj.set_leaf(params, leaf, value)
    params = tj.set_leaf(params, "sensor.alpha_noise_std_rad", NOISE_DEG * np.pi / 180)
    params = tj.set_leaf(params, "sensor.rate_noise_std_rad_s", RATE_NOISE_DEG_S * np.pi / 180)
    result = tj.simulate(cfg, params)
    assert int(result.status) == 0, result.status
    tr = result.trajectory
    with runtime.float64_scope("float64"):
        k = jnp.arange(len(tr.t))
        measured = jax.vmap(lambda kk, a, v: sensors.measure(params.sensor, kk, a, v, True)[0])(
            k, jnp.asarray(tr.alpha), jnp.asarray(tr.alpha_dot))
    data = np.stack([np.asarray(tr.t), np.asarray(tr.mu), np.degrees(np.asarray(measured))], axis=1)
    header = "t_s,command_N,angle_deg"
    np.savetxt(out, data, delimiter=",", header=header, comments="", fmt="%.10g")
    return out


if __name__ == "__main__":
    print(f"wrote {main(*(Path(a) for a in sys.argv[1:2]))}")
