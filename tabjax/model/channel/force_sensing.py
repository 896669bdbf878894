"""Sensing of the drive's force: a load cell at the motor end, after the actuator stage and its
gain, before the sheath (``Measurement.drive_force`` [N]).

With the actuator stage on and a law that reads it (``Controller.requires``), the loop records the drive's force at every sample (its value at the
end of the last period, the force the tip's ``ideal`` acceleration at that sample was produced
under) and measures it like the tip: every N_s control periods a new sample of the force of l
periods ago is taken and held. Without this stage the force is sampled with the tip sensing's
period and latency (every sample, without latency, where the tip sensing is off too) and exactly.
With it, ``period_samples`` and ``latency_samples`` are its own (a negative value: the tip
sensing's), and Gaussian noise of ``noise_std_N`` and quantisation to ``quantum_N`` are applied
to each new sample; the noise is a stream of its own, drawn from ``sensor.key``. Before t = 0 the
drive is at rest: 0 N.

Like the tip sensing, the stage has parameters only; the loop applies them
(:mod:`tabjax.sim._loop`).
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from tabjax.model.channel._base import ChannelStage

#: the value of ``period_samples`` / ``latency_samples`` that means "the tip sensing's"
FOLLOW_TIP = -1
#: the counter the force noise's key is folded from (the tip's noise folds the sample index into
#: ``sensor.key`` itself): an independent stream of the same key
NOISE_STREAM = 0x464F5243


class ForceSensingParams(NamedTuple):
    """period_samples N_f (an integer >= 1, or -1: the tip sensing's period); latency_samples
    l_f (an integer >= 0, at most LoopConfig.max_latency_steps, or -1: the tip sensing's
    latency); noise_std_N: the std of the Gaussian noise [N] on each sample (>= 0);
    quantum_N: the quantisation step [N] (0: none)."""

    period_samples: float = FOLLOW_TIP
    latency_samples: float = FOLLOW_TIP
    noise_std_N: float = 0.0
    quantum_N: float = 0.0


def resolved(p, tip):
    """(period, latency) in control periods, integers: the stage's own, or where negative (or
    without the stage, ``p`` None) the tip sensing's ``tip`` (SensingParams, or None: 1 and 0)."""
    tip_period = 1 if tip is None else jnp.asarray(tip.period_samples)
    tip_latency = 0 if tip is None else jnp.asarray(tip.latency_samples)
    if p is None:
        period, latency = tip_period, tip_latency
    else:
        period = jnp.where(jnp.asarray(p.period_samples) < 0, tip_period, p.period_samples)
        latency = jnp.where(jnp.asarray(p.latency_samples) < 0, tip_latency, p.latency_samples)
    return (jnp.maximum(jnp.round(jnp.asarray(period)).astype(jnp.int32), 1),
            jnp.maximum(jnp.round(jnp.asarray(latency)).astype(jnp.int32), 0))


STAGE = ChannelStage(
    name="force_sensing",
    kind="force_sensing",
    description="drive-force sensing (a load cell at the motor end): sample period, latency, noise, quantisation",
    params_type=ForceSensingParams,
    nonnegative=("noise_std_N", "quantum_N"),
)
