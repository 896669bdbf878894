"""Whether a gradient through the loop means something: per-member derivative diagnostics and the
loop's largest Lyapunov exponent from the growth of a forward-mode tangent.

A sampled loop that chatters amplifies a perturbation by |pole| per control period, so its
derivatives grow like exp(lambda t) and say nothing useful about the loss beyond the horizon's
first few periods; a contracting loop (lambda < 0) forgets perturbations and its gradient is the
loss's sensitivity. ``tabjax tune`` records both per Adam step and ``method = "auto"`` decides
on them (docs/tune.md).
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from tabjax.sim import _batch as batch
from tabjax.sim._loop import get_leaf, rollout, set_leaf
from tabjax.studies import _tune_objective as tune_objective

# samples of the tangent over the horizon (a decimated trajectory: where it left floating point)
TANGENT_SAMPLES = 64


def growth_rate(t, norm) -> float:
    """The growth rate [1/s] of a tangent's norm sampled at times ``t`` (t[0] its start):
    log(|v(T)| / |v(0)|) / T, the finite-time Lyapunov exponent over the horizon. A tangent that
    left floating point (overflowed, or underflowed to 0) is measured up to its last sample before
    that; with none after the start the rate is +inf (overflow) or -inf (underflow)."""
    t, norm = np.asarray(t, float), np.asarray(norm, float)
    bad = np.flatnonzero(~(np.isfinite(norm) & (norm > 0)))
    end = int(bad[0]) if bad.size else norm.size
    if end < 2:
        return -math.inf if bad.size and norm[end] == 0 else math.inf
    return float(math.log(norm[end - 1] / norm[0]) / (t[end - 1] - t[0]))


def tangent_program(problem):
    """jit(theta -> (t, |tangent|, status)) over the training members: the forward-mode tangent
    of the angle along a perturbation of the initial angle, through the whole rollout (one jvp,
    recorded at TANGENT_SAMPLES points). The angle is what the metrics integrate; on the sliding
    surface its tangent decays exactly as e^{-ct}, where a norm over (alpha, alpha_dot) would carry
    the prefactor |(1, -c)| into a finite-time rate."""
    cfg = dataclasses.replace(problem.cfg, checkpoint_every=0,
                              record_every=max(1, problem.cfg.n_steps // TANGENT_SAMPLES))
    paths = tuple(leaf for leaf, _ in problem.train)

    def row(base, values):
        p = batch.set_leaves(base, paths, values)

        def trajectory(alpha0):
            r = rollout(cfg, set_leaf(p, "initial.alpha_rad", alpha0))
            return (r.trajectory.alpha, r.trajectory.alpha_dot), (r.trajectory.t, r.status)

        a0 = jnp.asarray(get_leaf(p, "initial.alpha_rad"), jnp.dtype(cfg.dtype))
        _, (d_alpha, _), (t, status) = jax.jvp(trajectory, (a0,), (jnp.ones_like(a0),), has_aux=True)
        return t, jnp.abs(d_alpha), status

    def run(theta):
        base = tune_objective.with_gains(problem, problem.params, tune_objective.physical(problem, theta))
        return batch.batch(row)(base, tuple(v for _, v in problem.train))

    return jax.jit(run)


def exponents(t, norms, status) -> np.ndarray:
    """Per member: the growth rate of its tangent [1/s]; +inf for a member whose rollout failed
    (it diverged: its tangent's growth is not bounded by the recorded part)."""
    t, norms, status = np.asarray(t), np.asarray(norms), np.asarray(status)
    return np.array([growth_rate(t[i], norms[i]) if status[i] == 0 else math.inf for i in range(norms.shape[0])])


def gradient_spread(member_gradients) -> dict:
    """From the members' own derivatives (scalars x members): the fraction with a finite
    derivative and the min / median / max of their norms (scaled first: 1e200 stays finite)."""
    g = np.asarray(member_gradients, float)
    if g.size == 0:
        return {"finite_fraction": math.nan, "grad_norm_min": math.nan, "grad_norm_median": math.nan,
                "grad_norm_max": math.nan}
    finite = np.all(np.isfinite(g), axis=0)
    norms = []
    for i in np.flatnonzero(finite):
        col = g[:, i]
        scale = float(np.max(np.abs(col)))
        norms.append(scale * float(np.sqrt(np.sum((col / scale) ** 2))) if scale > 0 else 0.0)
    q = np.quantile(norms, [0.0, 0.5, 1.0]) if norms else [math.nan] * 3
    return {"finite_fraction": float(np.mean(finite)), "grad_norm_min": float(q[0]),
            "grad_norm_median": float(q[1]), "grad_norm_max": float(q[2])}


def summary(member_gradients, t, norms, status) -> dict:
    """The history's diagnostic columns of one gradient step."""
    lam = exponents(t, norms, status)
    finite = lam[np.isfinite(lam)]
    with np.errstate(divide="ignore", invalid="ignore"):
        peak = np.log10(np.nanmax(np.where(np.isfinite(norms), norms, np.inf), axis=1))
    return {**gradient_spread(member_gradients),
            "tangent_peak_decades": float(np.max(peak)) if peak.size else math.nan,
            "exponent_max": float(np.max(lam)) if lam.size else math.nan,
            "exponent_median": float(np.median(lam)) if lam.size else math.nan,
            "diverged_members": int(np.count_nonzero(np.isinf(lam) & (lam > 0))),
            "exponent_finite_max": float(np.max(finite)) if finite.size else math.nan}


def decide(problem, diag: dict) -> tuple[str, str]:
    """(method, reason) of ``method = "auto"`` from the diagnostics at the initial gains."""
    o = problem.optimizer
    frac, lam = diag["finite_fraction"], diag["exponent_max"]
    rate = f"largest tangent growth rate {lam:.4g} 1/s (threshold {o['auto_max_exponent']:g} 1/s)"
    if math.isnan(frac):  # reverse mode: no per-member derivatives, the rate alone decides
        numbers, frac_ok = f"{rate} (reverse mode: no per-member derivatives)", True
    else:
        numbers = f"finite derivative in {frac:.0%} of the training members (threshold {o['auto_min_finite']:.0%}), {rate}"
        frac_ok = frac >= o["auto_min_finite"]
    if frac_ok and lam <= o["auto_max_exponent"]:
        return "adam", "the gradient is informative: " + numbers
    return "cmaes", "the gradient is not informative: " + numbers
