"""What ``tabjax identify`` computes from a Problem (tabjax.studies.identify_fit): the delay
profiled over its range, several starts as one vmapped batch at the best delay, the
Gauss-Newton intervals, the identifiability table and, on request, a parametric bootstrap.

- The delay: Levenberg-Marquardt from the initial values at every delay of the range, side by
  side, then again from the best of those fits; the delay of the lowest cost is kept (it is an integer: reported exactly, without an
  interval; the profile's costs are in the output).
- The starts: the initial values, and ``starts - 1`` draws within the bounds (log-uniform for
  the positive leaves), fitted side by side at that delay; the best is reported, with how many
  starts reached its cost to 1e-6 relative.
- The intervals: z +- 1.96 se in the fitted coordinates, mapped back (exp for the log-space
  leaves); se from s^2 (J^T J)^-1, s^2 the residual variance.
- Identifiability: a pair of leaves whose correlation exceeds 0.95 in magnitude cannot be told
  apart from this log; a leaf whose relative standard error exceeds 0.5 is not determined by it
  (both are named, and its interval is reported but marked); the singular values of the
  column-scaled information say how many directions the log determines.
- The bootstrap: ``bootstrap`` replicates of the fitted model's angle plus Gaussian noise of the
  residual's variance, each refitted from the best fit (one vmapped batch); their 2.5 and 97.5
  percentiles beside the Gauss-Newton interval.
"""
from __future__ import annotations

import time

import numpy as np

from tabjax.studies import identify_fit as fit

CORRELATED = 0.95
RELATIVE_SE = 0.5
REACHED = 1e-6


def start_points(problem: fit.Problem, starts: int, seed: int) -> np.ndarray:
    """(starts, n_theta) physical values: the initial values, then draws within the bounds."""
    rng = np.random.default_rng(seed)
    rows = [problem.initial]
    log = np.asarray(problem.log_space)
    for _ in range(starts - 1):
        u = rng.uniform(size=problem.n_theta)
        lo, hi = problem.lower, problem.upper
        draw = np.where(log, np.exp(np.log(np.where(log, lo, 1)) + u * (np.log(np.where(log, hi, 1))
                                                                          - np.log(np.where(log, lo, 1)))),
                        lo + u * (hi - lo))
        rows.append(draw)
    return np.stack(rows)


def _batch(rows: np.ndarray, size: int) -> np.ndarray:
    """``rows`` padded to ``size`` rows with copies of the first (one compiled batch size)."""
    return np.concatenate([rows, np.repeat(rows[:1], size - len(rows), axis=0)]) if len(rows) < size else rows


def profile_delays(solver, z_init, delays, size, measured) -> np.ndarray:
    """The lowest cost at each delay: fitted from the initial values, then again from the best
    fit of the first pass (a fit stuck at the right delay would otherwise pick a wrong one)."""
    n = len(delays)
    z, cost, _, _ = solver(_batch(z_init[None], size), _batch(delays, size), measured)
    best = z[int(np.nanargmin(np.where(np.isfinite(cost[:n]), cost[:n], np.inf)))]
    _, again, _, _ = solver(_batch(best[None], size), _batch(delays, size), measured)
    both = np.stack([cost[:n], again[:n]])
    return np.min(np.where(np.isfinite(both), both, np.inf), axis=0)


def run(problem: fit.Problem, starts: int = 4, bootstrap: int = 0, seed: int = 0, say=None) -> dict:
    """The identification (module docstring) as a dict of NumPy values (see ``summary``)."""
    say = say or (lambda text: None)
    t0 = time.perf_counter()
    solver = fit.make_solver(problem)
    delays = np.asarray(problem.delays, int)
    size = max(len(delays), starts)
    z_states = fit.initial_starts(problem)
    z_init = np.concatenate([fit.to_z(problem, problem.initial), z_states])
    measured = np.repeat(problem.angle_deg[None], size, axis=0)
    profile = None
    if len(delays) > 1:
        say(f"profiling the delay over {delays[0]}..{delays[-1]} samples ({len(delays)} fits side by side)")
        cost = profile_delays(solver, z_init, delays, size, measured)
        profile = {"delays": delays.tolist(), "cost": cost.tolist()}
        delay = int(delays[int(np.argmin(cost))])
    else:
        delay = int(delays[0])
    say(f"delay {delay} samples; {starts} starts side by side")
    thetas = start_points(problem, starts, seed)
    z0s = np.concatenate([np.stack([fit.to_z(problem, t) for t in thetas]), np.tile(z_states, (starts, 1))], axis=1)
    z, cost, steps, ok = solver(_batch(z0s, size), np.full(size, delay), measured)
    z, cost, steps, ok = z[:starts], cost[:starts], steps[:starts], ok[:starts]
    best = int(np.nanargmin(np.where(np.isfinite(cost), cost, np.inf)))
    reached = int(np.sum(np.abs(cost - cost[best]) <= REACHED * cost[best]))
    z_best = z[best]
    say("the covariance at the best fit")
    cov = fit.covariance(problem, z_best, delay)
    result = {"problem": problem, "delay": delay, "profile": profile, "z": z_best, "cost": float(cost[best]),
              "starts": {"count": starts, "reached_best": reached, "costs": cost.tolist(),
                         "steps": steps.tolist(), "converged": ok.tolist(), "best": best},
              "covariance": cov}
    if bootstrap:
        say(f"parametric bootstrap: {bootstrap} refits side by side")
        result["bootstrap"] = _bootstrap(problem, z_best, delay, cov, bootstrap, seed)
    result["wall_s"] = time.perf_counter() - t0
    result["leaves"] = summary(problem, result)
    result["flags"] = flags(problem, result)
    return result


def _bootstrap(problem, z_best, delay, cov, count, seed) -> dict:
    rng = np.random.default_rng(seed + 1)
    clean = fit.predicted_deg(problem, z_best, delay)
    noisy = clean[None] + rng.standard_normal((count, len(clean))) * np.sqrt(cov["s2"])
    solver = fit.make_solver(problem)
    z, cost, _, ok = solver(np.tile(z_best, (count, 1)), np.full(count, delay), noisy)
    theta = np.stack([np.asarray(fit.to_theta(problem, row[: problem.n_theta])) for row in z])
    return {"theta": theta, "converged": ok}


def summary(problem: fit.Problem, result: dict) -> dict:
    """{leaf: {value, se, ci95, ...}} of every fitted leaf (the delay included)."""
    z = result["z"][: problem.n_theta]
    se_z = result["covariance"]["se_z"]
    theta = np.asarray(fit.to_theta(problem, z))
    out = {}
    for i, leaf in enumerate(problem.leaves):
        if problem.log_space[i]:
            lo, hi = np.exp(z[i] - 1.96 * se_z[i]), np.exp(z[i] + 1.96 * se_z[i])
            se = theta[i] * se_z[i]
        else:
            lo, hi = z[i] - 1.96 * se_z[i], z[i] + 1.96 * se_z[i]
            se = se_z[i]
        row = {"value": float(theta[i]), "se": float(se), "ci95": [float(lo), float(hi)],
               "log_space": bool(problem.log_space[i])}
        relative = se_z[i] if problem.log_space[i] else se_z[i] / max(abs(theta[i]), 1e-300)
        row["identifiable"] = bool(np.isfinite(relative) and relative <= RELATIVE_SE)
        if "bootstrap" in result:
            column = result["bootstrap"]["theta"][:, i]
            row["bootstrap"] = {"se": float(np.std(column, ddof=1)),
                                "ci95": [float(np.percentile(column, 2.5)), float(np.percentile(column, 97.5))]}
        out[leaf] = row
    if len(problem.delays) > 1:
        out["actuator.delay_steps"] = {"value": result["delay"], "se": 0.0, "ci95": [result["delay"], result["delay"]],
                                       "profiled": list(problem.delays), "identifiable": True}
    return out


def flags(problem: fit.Problem, result: dict) -> list:
    """What this log cannot tell: correlated pairs, undetermined leaves, weak directions."""
    cov = result["covariance"]
    corr = cov["corr"]
    out = []
    for i in range(problem.n_theta):
        for j in range(i + 1, problem.n_theta):
            if abs(corr[i, j]) > CORRELATED:
                out.append({"kind": "correlated", "leaves": [problem.leaves[i], problem.leaves[j]],
                            "correlation": float(corr[i, j])})
    for leaf, row in result["leaves"].items():
        if not row.get("identifiable", True):
            out.append({"kind": "undetermined", "leaves": [leaf], "relative_se": row["se"] / max(abs(row["value"]), 1e-300)})
    sv = cov["singular_values"]
    if sv.size and sv[-1] < 1e-3 * sv[0]:
        vector = cov["singular_vectors"][:, -1]
        names = [problem.leaves[k] for k in np.argsort(-np.abs(vector)) if abs(vector[k]) > 0.3]
        out.append({"kind": "weak_direction", "leaves": names, "ratio": float(sv[-1] / sv[0])})
    return out
