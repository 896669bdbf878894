"""Coulomb + viscous + Stribeck friction with a smoothed sign (static, a function of alpha_dot):

    F_f = (F_c + (F_s - F_c) exp(-(v / v_s)^2)) tanh(v / v_eps) + sigma2 v,    v = alpha_dot [rad/s]

F_c Coulomb level [N], F_s static (breakaway) level [N], v_s Stribeck velocity [rad/s], sigma2
viscous coefficient [N s/rad], v_eps smoothing velocity [rad/s] of the sign. The slope near zero
velocity, about F_s / v_eps, acts as damping F_s / (v_eps M) [1/s] on the plant: with the default
v_eps = 0.05 rad/s it stays below 2 / T for sampled loops at T = 2e-5 s.
"""
from __future__ import annotations

from typing import NamedTuple


from tabjax.model._arrays import exp_once, tanh_once
from tabjax.model.frictions import FrictionModel, no_rate, no_state


class StribeckParams(NamedTuple):
    """coulomb_N, static_N [N], stribeck_velocity_rad_s, smoothing_velocity_rad_s [rad/s], viscous_N_s_rad."""

    coulomb_N: float = 0.5
    static_N: float = 1.0
    stribeck_velocity_rad_s: float = 0.1
    viscous_N_s_rad: float = 0.05
    smoothing_velocity_rad_s: float = 0.05


def stribeck_curve(p, alpha_dot):
    """g(v) = F_c + (F_s - F_c) exp(-(v / v_s)^2) [N]: the steady sliding friction level."""
    return p.coulomb_N + (p.static_N - p.coulomb_N) * exp_once(-((alpha_dot / p.stribeck_velocity_rad_s) ** 2))


def force(p: StribeckParams, state, t, alpha, alpha_dot):
    """F_f [N] at angular velocity alpha_dot [rad/s]."""
    return stribeck_curve(p, alpha_dot) * tanh_once(alpha_dot / p.smoothing_velocity_rad_s) + p.viscous_N_s_rad * alpha_dot


MODEL = FrictionModel(
    name="stribeck",
    description="Coulomb + viscous + Stribeck with a tanh-smoothed sign, a function of alpha_dot",
    params_type=StribeckParams,
    init=no_state,
    force=force,
    rate=no_rate,
    positive=("stribeck_velocity_rad_s", "smoothing_velocity_rad_s"),
)
