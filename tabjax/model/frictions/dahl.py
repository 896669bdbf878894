"""Dahl dynamic friction (Dahl 1968, exponent 1) on the bending coordinate:

    F_dot = sigma0 (v - |v| F / F_c),   F_f = F + sigma2 v,   v = alpha_dot [rad/s]

The friction force F [N] is the state (rollout carry); sigma0 [N/rad] is the rest stiffness,
F_c [N] the Coulomb level it saturates at (F -> F_c sign(v) in steady sliding), sigma2 [N s/rad]
an optional viscous term.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from tabjax.model.frictions import FrictionModel


class DahlParams(NamedTuple):
    """sigma0_N_rad [N/rad], coulomb_N [N], sigma2_N_s_rad [N s/rad]."""

    sigma0_N_rad: float = 1000.0
    coulomb_N: float = 1.0
    sigma2_N_s_rad: float = 0.0


class DahlState(NamedTuple):
    """hysteretic force F [N]."""

    force: float


def init(p: DahlParams) -> DahlState:
    """No pre-load."""
    return DahlState(jnp.zeros(()))


def rate(p: DahlParams, state: DahlState, t, alpha, alpha_dot) -> DahlState:
    """F_dot [N/s]."""
    return DahlState(p.sigma0_N_rad * (alpha_dot - jnp.abs(alpha_dot) * state.force / p.coulomb_N))


def force(p: DahlParams, state: DahlState, t, alpha, alpha_dot):
    """F_f [N]."""
    return state.force + p.sigma2_N_s_rad * alpha_dot


MODEL = FrictionModel(
    name="dahl",
    description="Dahl hysteretic friction, force state in the carry; saturates at the Coulomb level",
    params_type=DahlParams,
    init=init,
    force=force,
    rate=rate,
    positive=("coulomb_N",),
)
