"""LuGre dynamic friction (Canudas de Wit et al. 1995) on the bending coordinate:

    z_dot = v - sigma0 |v| z / g(v),   g(v) = F_c + (F_s - F_c) exp(-(v / v_s)^2)
    F_f = sigma0 z + sigma1 z_dot + sigma2 v,          v = alpha_dot [rad/s]

z [rad] is the mean bristle deflection (state in the rollout carry), sigma0 [N/rad] the bristle
stiffness, sigma1 [N s/rad] the bristle damping, sigma2 [N s/rad] the viscous coefficient. In
steady sliding z = g(v) sign(v) / sigma0, so F_f = g(v) sign(v) + sigma2 v: the Stribeck curve.
Defaults keep the bristle dynamics (sigma0 |v| / g ~ 1e3 /s at 1 rad/s) resolvable at T = 2e-5 s.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from tabjax.model._arrays import exp_once
from tabjax.model.frictions import FrictionModel


class LuGreParams(NamedTuple):
    """sigma0_N_rad, sigma1_N_s_rad, sigma2_N_s_rad; coulomb_N, static_N [N]; stribeck_velocity_rad_s."""

    sigma0_N_rad: float = 1000.0
    sigma1_N_s_rad: float = 1.0
    sigma2_N_s_rad: float = 0.05
    coulomb_N: float = 0.5
    static_N: float = 1.0
    stribeck_velocity_rad_s: float = 0.1


class LuGreState(NamedTuple):
    """z: bristle deflection [rad]."""

    z: float


def stribeck_curve(p, v):
    """g(v) [N]."""
    return p.coulomb_N + (p.static_N - p.coulomb_N) * exp_once(-((v / p.stribeck_velocity_rad_s) ** 2))


def init(p: LuGreParams) -> LuGreState:
    """Relaxed bristles."""
    return LuGreState(jnp.zeros(()))


def rate(p: LuGreParams, state: LuGreState, t, alpha, alpha_dot) -> LuGreState:
    """z_dot [rad/s]."""
    return LuGreState(alpha_dot - p.sigma0_N_rad * jnp.abs(alpha_dot) * state.z / stribeck_curve(p, alpha_dot))


def force(p: LuGreParams, state: LuGreState, t, alpha, alpha_dot):
    """F_f [N]."""
    z_dot = rate(p, state, t, alpha, alpha_dot).z
    return p.sigma0_N_rad * state.z + p.sigma1_N_s_rad * z_dot + p.sigma2_N_s_rad * alpha_dot


MODEL = FrictionModel(
    name="lugre",
    description="LuGre bristle model, state z in the carry; steady state = Stribeck curve",
    params_type=LuGreParams,
    init=init,
    force=force,
    rate=rate,
    positive=("coulomb_N", "static_N", "stribeck_velocity_rad_s"),
)
