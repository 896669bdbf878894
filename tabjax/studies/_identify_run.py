"""What ``tabjax identify`` computes from a Problem (tabjax.studies._identify_fit): the delay
profiled over its range with several starts at each delay, all as one vmapped batch, the
Gauss-Newton intervals, the identifiability table and, on request, a parametric bootstrap.

- The starts: the initial values, and ``starts - 1`` draws within the bounds (log-uniform for
  the positive leaves).
- The delay: Levenberg-Marquardt from every start at every delay of the range, side by side,
  then every delay again from the best of those fits; the delay of the lowest cost is kept (it
  is an integer: reported exactly, without an interval; the profile's lowest cost at each
  delay is in the output), with how many starts reached the best cost at it to 1e-6 relative.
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

from tabjax.studies import _identify_fit as fit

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


def search(solver, problem: fit.Problem, measured: np.ndarray, command: np.ndarray, states: np.ndarray,
           thetas: np.ndarray) -> dict:
    """The delay and the leaves of L logs at once: every start at every delay of the range in one
    vmapped batch, then every delay again from each log's best fit of that batch (a start stuck in
    a local minimum at the right delay would otherwise leave the delay to a wrong one); the delay
    of the lowest cost is kept.

    ``measured`` and ``command`` (L, n): the logs; ``states`` (L, 2 segments): each log's segment
    starts; ``thetas`` (L, S, n_theta): each log's starts (physical values). Returns per log
    ``delay``, ``z`` and ``cost`` of the best fit, ``profile`` (L, D) the lowest cost at each
    delay, and the S starts' ``costs``, ``steps`` and ``converged`` at the delay kept."""
    delays = np.asarray(problem.delays, int)
    n_logs, n_starts = thetas.shape[:2]
    n_delays = len(delays)
    z_starts = np.stack([np.stack([fit.to_z(problem, t) for t in each]) for each in thetas])   # (L, S, p)
    z0 = np.concatenate([z_starts, np.repeat(states[:, None], n_starts, axis=1)], axis=2)       # (L, S, Z)
    # rows ordered (log, delay, start)
    rows_z = np.repeat(z0[:, None], n_delays, axis=1).reshape(-1, z0.shape[-1])
    rows_d = np.tile(np.repeat(delays, n_starts), n_logs)
    rows_log = np.repeat(np.arange(n_logs), n_delays * n_starts)
    z, cost, steps, ok = solver(rows_z, rows_d, measured[rows_log], command[rows_log])
    shape = (n_logs, n_delays, n_starts)
    z, cost, steps, ok = z.reshape(shape + (-1,)), _finite(cost).reshape(shape), steps.reshape(shape), ok.reshape(shape)
    flat = cost.reshape(n_logs, -1)
    best = np.argmin(flat, axis=1)
    z_best = z.reshape(n_logs, n_delays * n_starts, -1)[np.arange(n_logs), best]                 # (L, Z)
    again_z, again_cost, _, _ = solver(np.repeat(z_best, n_delays, axis=0), np.tile(delays, n_logs),
                                       np.repeat(measured, n_delays, axis=0), np.repeat(command, n_delays, axis=0))
    again_z, again_cost = again_z.reshape(n_logs, n_delays, -1), _finite(again_cost).reshape(n_logs, n_delays)
    first = np.argmin(cost, axis=2)                                                               # (L, D)
    first_cost = np.take_along_axis(cost, first[..., None], axis=2)[..., 0]
    first_z = np.take_along_axis(z, first[..., None, None], axis=2)[:, :, 0]
    use_again = again_cost < first_cost
    profile = np.where(use_again, again_cost, first_cost)
    profile_z = np.where(use_again[..., None], again_z, first_z)
    kept = np.argmin(profile, axis=1)
    logs = np.arange(n_logs)
    return {"delay": delays[kept], "z": profile_z[logs, kept], "cost": profile[logs, kept], "profile": profile,
            "costs": cost[logs, kept], "steps": steps[logs, kept], "converged": ok[logs, kept]}


def _finite(cost: np.ndarray) -> np.ndarray:
    """A failed fit's cost as +inf (it never wins)."""
    return np.where(np.isfinite(cost), cost, np.inf)


def run(problem: fit.Problem, starts: int = 4, bootstrap: int = 0, seed: int = 0, say=None) -> dict:
    """The identification (module docstring) as a dict of NumPy values (see ``summary``)."""
    say = say or (lambda text: None)
    t0 = time.perf_counter()
    solver = fit.make_solver(problem)
    delays = np.asarray(problem.delays, int)
    thetas = start_points(problem, starts, seed)
    if len(delays) > 1:
        say(f"{starts} starts at each delay of {delays[0]}..{delays[-1]} samples ({starts * len(delays)} fits side by side), "
            f"then every delay again from the best")
    else:
        say(f"{starts} starts side by side at a delay of {delays[0]} samples")
    found = search(solver, problem, problem.angle_deg[None], problem.command[None], fit.initial_starts(problem)[None],
                   thetas[None])
    delay = int(found["delay"][0])
    cost = found["costs"][0]
    best_cost = float(found["cost"][0])
    reached = int(np.sum(np.abs(cost - best_cost) <= REACHED * best_cost))
    profile = {"delays": delays.tolist(), "cost": found["profile"][0].tolist()} if len(delays) > 1 else None
    z_best = found["z"][0]
    say(f"delay {delay} samples; the covariance at the best fit")
    cov = fit.covariance(problem, z_best, delay)
    result = {"problem": problem, "delay": delay, "profile": profile, "z": z_best, "cost": best_cost,
              "starts": {"count": starts, "reached_best": reached, "costs": cost.tolist(),
                         "steps": found["steps"][0].tolist(), "converged": found["converged"][0].tolist(),
                         "best": int(np.argmin(cost))},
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
