"""Sensing of the tip: the state is sampled every ``period_samples`` control periods and held
between samples, with a latency of ``latency_samples`` control periods; noise and quantisation
(:mod:`tabjax.model._sensors`) are then applied to each new sample. The acceleration of the
time-delay estimate comes from the configured measurement: ``ideal``, the plant's acceleration
at the sensed instant, or ``backward_difference``, the difference of the last two sensed rates
over the time between them (period_samples T). Before t = 0 the sensor reads the initial state.

The loop applies this (a ring buffer of ``LoopConfig.max_latency_steps`` + 1 samples); this module
holds its parameters and the sampling rule.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from tabjax.model.channel._base import ChannelStage


class SensingParams(NamedTuple):
    """period_samples N_s (an integer >= 1: sample every N_s control periods); latency_samples
    l (an integer >= 0, at most LoopConfig.max_latency_steps)."""

    period_samples: int = 1
    latency_samples: int = 0


def is_sampling_instant(p: SensingParams, k):
    """True at the control samples k where a new measurement arrives (k = 0, N_s, 2 N_s, ...)."""
    period = jnp.maximum(jnp.asarray(p.period_samples).astype(jnp.int32), 1)
    return (k % period) == 0


STAGE = ChannelStage(
    name="sensing",
    kind="sensing",
    description="tip sensing: sample period N_s T and latency l T, held between samples",
    params_type=SensingParams,
)
