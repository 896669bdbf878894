"""Euler-Lagrange model of the tendon-sheath actuated bending tip (paper eq. 1-2).

    M(alpha) alpha_ddot + C(alpha, alpha_dot) alpha_dot + G(alpha) = mu - F_f
    M = m L^2 / (3 alpha^2),  C = -m L^2 alpha_dot / (3 alpha^3),  G = 5 pi E D^4 alpha / (64 L)

Units are SI with angles in radians: alpha [rad], alpha_dot [rad/s], mu and F_f in the paper's
force unit ("N", acting on the bending coordinate). G is the beam's bending stiffness 5 E I / L
(I = pi D^4 / 64) times the arc angle, which only holds in radians.

The same functions serve the true plant and the controller's nominal model: both are a
:class:`PlantParams`, passed separately so that robustness studies perturb one and not the other.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp


class PlantParams(NamedTuple):
    """Physical parameters of the bending tip (a pytree: every field is a leaf).

    m: mass of the bending part [kg]; E: Young's modulus of the epidermis [Pa];
    D: diameter [m]; L: length of the bending part [m].
    """

    m: float = 0.01
    E: float = 500.0
    D: float = 0.003
    L: float = 0.15


class PlantState(NamedTuple):
    """Bending angle alpha [rad] and its rate alpha_dot [rad/s]."""

    alpha: float
    alpha_dot: float


def inertia(p: PlantParams, alpha):
    """M(alpha) = m L^2 / (3 alpha^2) [N s^2 / rad]; alpha in rad."""
    return p.m * p.L**2 / (3.0 * alpha**2)


def coriolis(p: PlantParams, alpha, alpha_dot):
    """C(alpha, alpha_dot) = -m L^2 alpha_dot / (3 alpha^3) [N s / rad]; alpha [rad], alpha_dot [rad/s]."""
    return -p.m * p.L**2 * alpha_dot / (3.0 * alpha**3)


def elastic_stiffness(p: PlantParams):
    """dG/dalpha = 5 pi E D^4 / (64 L) [N / rad]: bending stiffness 5 E I / L with I = pi D^4 / 64."""
    return 5.0 * jnp.pi * p.E * p.D**4 / (64.0 * p.L)


def elastic(p: PlantParams, alpha):
    """G(alpha) = 5 pi E D^4 alpha / (64 L) [N]; alpha in rad."""
    return elastic_stiffness(p) * alpha


def acceleration(p: PlantParams, alpha, alpha_dot, mu, friction):
    """alpha_ddot [rad/s^2] from eq. 1 for input mu [N] and friction force F_f [N]."""
    return (mu - friction - coriolis(p, alpha, alpha_dot) * alpha_dot - elastic(p, alpha)) / inertia(p, alpha)


def inverse_dynamics(p: PlantParams, alpha, alpha_dot, alpha_ddot):
    """M alpha_ddot + C alpha_dot + G [N]: the input that produces alpha_ddot with no friction."""
    return inertia(p, alpha) * alpha_ddot + coriolis(p, alpha, alpha_dot) * alpha_dot + elastic(p, alpha)
