"""Normalised Gaussian fuzzy basis of the proposed controller (paper eq. 15 and 35).

Inputs are alpha and alpha_dot in degrees and deg/s: 5 Gaussian sets per input,
exp(-(x - centre)^2 / (2 sigma^2)), 25 product rules normalised by their sum. Because the
normaliser of a product of per-input memberships factorises,

    phi_ij = mu_i(alpha) nu_j(alpha_dot) / (sum_i mu_i  sum_j nu_j) = softmax(log mu)_i softmax(log nu)_j,

the basis is computed from 10 log-memberships with two softmaxes (log-sum-exp). It never
underflows to 0/0: alpha(0) = 5 deg lies about 7 sigma outside the alpha sets, where the direct
formula of textbook codes returns NaN for moderate rates.
"""
from __future__ import annotations

import functools
import math
import operator
from typing import NamedTuple

import jax
import jax.numpy as jnp

from tabjax.model._arrays import materialize
from tabjax._util.units import RAD_TO_DEG


PAPER_ALPHA_CENTRES_DEG = (
    5 * (9 - math.pi) / 2,
    5 * (18 - math.pi) / 4,
    22.5,
    5 * (18 + math.pi) / 4,
    5 * (9 + math.pi) / 2,
)
PAPER_RATE_CENTRES_DEG_S = (5 * math.pi / 3, 5 * math.pi / 6, 0.0, -5 * math.pi / 6, -5 * math.pi / 3)


class FuzzySets(NamedTuple):
    """Gaussian membership functions (eq. 35). Centres and widths in deg and deg/s.

    denominator_regulariser: the small constant some textbook codes add to the sum of rule
    products [dimensionless]; 0 (the default) is the exact normalised basis.
    """

    alpha_centres_deg: tuple = PAPER_ALPHA_CENTRES_DEG
    alpha_sigma_deg: float = 1.39
    rate_centres_deg_s: tuple = PAPER_RATE_CENTRES_DEG_S
    rate_sigma_deg_s: float = 0.93
    denominator_regulariser: float = 0.0


def _entries(centres) -> list:
    """The centres as a list of scalars (a tuple of leaves, or an array of shape (n,))."""
    return [centres[i] for i in range(len(centres))]


def log_membership_lists(sets: FuzzySets, alpha_rad, alpha_dot_rad_s):
    """Log of the 5 + 5 Gaussian memberships of alpha [rad] and alpha_dot [rad/s], as two lists
    of scalars: under vmap each is one array over the batch, so every operation of the basis is
    elementwise over the batch."""
    x = alpha_rad * RAD_TO_DEG
    v = alpha_dot_rad_s * RAD_TO_DEG
    log_mu = [-0.5 * ((x - c) / sets.alpha_sigma_deg) ** 2 for c in _entries(sets.alpha_centres_deg)]
    log_nu = [-0.5 * ((v - c) / sets.rate_sigma_deg_s) ** 2 for c in _entries(sets.rate_centres_deg_s)]
    return log_mu, log_nu


def basis_factor_lists(sets: FuzzySets, alpha_rad, alpha_dot_rad_s):
    """(phi_alpha, phi_rate), two lists of 5 scalars, with phi_ij = phi_alpha[i] phi_rate[j] (eq. 15).

    With a positive denominator_regulariser r, phi_alpha carries the extra factor S / (S + r),
    S being the sum of the raw rule products. Ten exponentials in all: each softmax shifts by
    its largest log-membership, which also gives S = sum_mu sum_nu exp(top_mu + top_nu).
    """
    log_mu, log_nu = log_membership_lists(sets, alpha_rad, alpha_dot_rad_s)
    # The shifts are constants to AD everywhere, also in r / S below: S = sum_mu sum_nu
    # exp(top_mu + top_nu) with the shift in both factors is exact, and its derivative is
    # exact only if the shift is constant in both (a differentiable top in the exponent alone
    # added a spurious term; tests/model/test_fuzzy.py checks against finite differences).
    # Computed once (materialize), not inside each of the ten exponentials.
    top_mu, top_nu = materialize(jax.lax.stop_gradient(
        (functools.reduce(jnp.maximum, log_mu), functools.reduce(jnp.maximum, log_nu))))
    e_mu = [jnp.exp(x - top_mu) for x in log_mu]
    e_nu = [jnp.exp(x - top_nu) for x in log_nu]
    sum_mu, sum_nu = functools.reduce(operator.add, e_mu), functools.reduce(operator.add, e_nu)
    r = sets.denominator_regulariser
    # r / S = r exp(-(top_mu + top_nu)) / (sum_mu sum_nu); the exponent is clipped so that it stays
    # finite (and so do gradients) where S underflows and the factor is 0 anyway
    r_over_s = jnp.where(r > 0, r, 0.0) * jnp.exp(jnp.minimum(-(top_mu + top_nu), 60.0)) / (sum_mu * sum_nu)
    shrink = jnp.where(r > 0, 1.0 / (1.0 + r_over_s), 1.0)
    scale_mu = shrink / sum_mu
    return [x * scale_mu for x in e_mu], [x / sum_nu for x in e_nu]


def basis_factors(sets: FuzzySets, alpha_rad, alpha_dot_rad_s):
    """(phi_alpha, phi_rate), each of shape (5,), with phi = outer(phi_alpha, phi_rate) (eq. 15);
    see :func:`basis_factor_lists`."""
    phi_alpha, phi_rate = basis_factor_lists(sets, alpha_rad, alpha_dot_rad_s)
    return jnp.stack(phi_alpha), jnp.stack(phi_rate)


def basis(sets: FuzzySets, alpha_rad, alpha_dot_rad_s):
    """The 5 x 5 matrix of normalised rule strengths phi[i, j] (alpha set i, rate set j)."""
    phi_alpha, phi_rate = basis_factors(sets, alpha_rad, alpha_dot_rad_s)
    return jnp.outer(phi_alpha, phi_rate)
