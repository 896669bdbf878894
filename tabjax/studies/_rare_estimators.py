"""Estimators of a small failure probability P = P[g(U) <= 0], U standard normal in d dimensions.

``limit_state(u, key) -> g``: g of a batch u (n, d), one value per row (<= 0: failure; -inf for
an invalid rollout); ``key`` names the batch ("ss-2-5": subset simulation, level 2, step 5), so
that a caller can keep each batch's values and a rerun that draws the same batch (every draw
comes from a generator seeded by the seed and the key) reuses them: a killed run resumes to the
same estimate. The estimators themselves are NumPy arithmetic on the batches; the limit state is
where the cost is (a batch of rollouts in a study, a closed form in the tests).

- :func:`subset_simulation` (Au & Beck 2001): levels b_1 > b_2 > ... at the level_probability
  quantile p0 of g, each conditional level sampled by Markov chains started from the previous
  level's N p0 failing seeds, their step the adaptive conditional sampling of Papaioannou,
  Betz, Zwirglmaier & Straub (2015), a component-wise move that keeps the prior invariant (the
  modified Metropolis of Au & Beck without its per-component rejection); all chains move in
  one batch per step. Its coefficient
  of variation is Au & Beck's: the sum over levels of (1 - p_i)/(N p_i) (1 + gamma_i), gamma_i
  from the chains' indicator correlations.
- :func:`cross_entropy` (Rubinstein; in standard normal space as in Kurtz & Song 2013): a
  Gaussian proposal N(m, S) moved to the elite samples' weighted moments until the quantile
  reaches 0, then an importance-sampling estimate from fresh draws of the final proposal.
- :func:`monte_carlo`: the reference, with a Wilson interval.

Every estimate reports its coefficient of variation, a 95 % interval, the rollouts used and the
wall time; a run that sees no failure reports the rule-of-three bound 3 / n as an upper bound,
never a probability of 0.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, Optional

import numpy as np

from tabjax.report.stats import Z95, wilson_interval

METHOD_IDS = {"subset": 1, "cross_entropy": 2, "monte_carlo": 3}
REFIT_TOLERANCE = 0.25   # cross-entropy: at level 0, stop refitting once the mean moves less (in u)


@dataclasses.dataclass
class Estimate:
    """One estimator's result. ``probability`` is None when no failure was seen: then
    ``upper_bound`` holds what the rollouts support (rule of three over the last stage)."""

    method: str
    probability: Optional[float]
    cov: Optional[float]
    interval: tuple
    rollouts: int
    wall_s: float
    failures: int
    upper_bound: Optional[float] = None
    history: list = dataclasses.field(default_factory=list)    # (rollouts so far, estimate so far)
    stages: list = dataclasses.field(default_factory=list)     # per level / iteration: threshold, p, ...
    samples: list = dataclasses.field(default_factory=list)    # (stage, u, g) of every batch, for figures

    def summary(self) -> dict:
        """The JSON-ready fields (no samples)."""
        return {"method": self.method, "probability": self.probability, "cov": self.cov,
                "interval_95": list(self.interval), "rollouts": self.rollouts, "wall_s": self.wall_s,
                "failures": self.failures, "upper_bound": self.upper_bound, "history": self.history,
                "stages": self.stages}


def lognormal_interval(p: float, cov: float) -> tuple:
    """95 % interval of a positive estimate p with coefficient of variation cov, symmetric in
    log p (the usual one for products of level probabilities and for importance sampling)."""
    s = math.sqrt(math.log1p(cov * cov))
    return p * math.exp(-Z95 * s), p * math.exp(Z95 * s)


def _rng(seed: int, method: str, *key: int) -> np.random.Generator:
    return np.random.default_rng([seed, METHOD_IDS[method], *key])


def _evaluate(limit_state, u, key):
    g = np.asarray(limit_state(u, key), float).reshape(len(u))
    return np.where(np.isnan(g), -np.inf, g)   # an undefined limit state counts as a failure


# ----------------------------------------------------------------------------- plain Monte Carlo

def monte_carlo(limit_state: Callable, d: int, n: int, seed: int, batch: int = 1000, progress=None) -> Estimate:
    """Plain Monte Carlo over ``n`` draws in batches of ``batch``."""
    t0 = time.perf_counter()
    failures, done, history, samples = 0, 0, [], []
    for i in range(math.ceil(n / batch)):
        m = min(batch, n - done)
        u = _rng(seed, "monte_carlo", i).standard_normal((m, d))
        g = _evaluate(limit_state, u, f"mc-{i}")
        failures += int((g <= 0).sum())
        done += m
        samples.append((0, u, g))
        history.append((done, failures / done if failures else None))
        if progress:
            progress(m, f"Monte Carlo: {failures} failures in {done}")
    lo, hi = wilson_interval(failures, n)
    if failures == 0:
        return Estimate("monte_carlo", None, None, (0.0, 3.0 / n), n, time.perf_counter() - t0, 0, 3.0 / n,
                        history, [], samples)
    p = failures / n
    return Estimate("monte_carlo", p, math.sqrt((1 - p) / (n * p)), (lo, hi), n, time.perf_counter() - t0, failures,
                    None, history, [], samples)


# ----------------------------------------------------------------------------- subset simulation

def conditional_sample(rng: np.random.Generator, u: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """One candidate per chain: each coordinate rho u + sqrt(1 - rho^2) xi, rho = sqrt(1 - sigma^2),
    xi standard normal (a move that keeps the standard normal prior invariant)."""
    rho = np.sqrt(1.0 - sigma * sigma)
    return rho * u + sigma * rng.standard_normal(u.shape)


def _gamma(indicators: np.ndarray, p: float) -> float:
    """Au & Beck's gamma_i of a level: ``indicators`` (Ns steps, Nc chains) of failing the next
    threshold along each chain; 2 sum_k (1 - k/Ns) rho_k from the chains' correlation."""
    ns, nc = indicators.shape
    n = ns * nc
    r0 = (indicators * indicators).mean() - p * p
    if ns < 2 or r0 <= 0:
        return 0.0
    gamma = 0.0
    for k in range(1, ns):
        rk = (indicators[:-k] * indicators[k:]).sum() / (n - k * nc) - p * p
        gamma += 2 * (1 - k / ns) * rk / r0
    return max(gamma, 0.0)


def subset_simulation(limit_state: Callable, d: int, n: int, p0: float, seed: int, max_levels: int = 12,
                      proposal_sd: float = 0.6, progress=None) -> Estimate:
    """Subset simulation with ``n`` samples per level and conditional probability ``p0``;
    ``proposal_sd``: the chains' first spread, as a fraction of the seeds' (then adapted)."""
    t0 = time.perf_counter()
    nc = int(round(n * p0))
    ns = n // nc
    u = _rng(seed, "subset", 0, 0).standard_normal((n, d))
    g = _evaluate(limit_state, u, "ss-0-0")
    if progress:
        progress(n, "level 0")
    rollouts, log_p, delta2 = n, 0.0, 0.0
    history, stages, samples = [], [], [(0, u, g)]
    indicator_chains = None   # (Ns, Nc) of the chains that produced the current level, for gamma
    for level in range(max_levels + 1):
        order = np.argsort(g, kind="stable")
        b = 0.5 * (g[order[nc - 1]] + g[order[nc]]) if nc < n else g[order[-1]]
        last = b <= 0 or level == max_levels
        threshold = 0.0 if b <= 0 or not np.isfinite(b) else float(b)
        fails = g <= threshold
        p_level = float(fails.mean())
        if last and b > 0:  # no level reached failure: the last level's own failures, if any
            threshold, fails = 0.0, g <= 0
            p_level = float(fails.mean())
        gamma = 0.0 if indicator_chains is None else _gamma((indicator_chains <= threshold).astype(float), p_level)
        if p_level > 0:
            delta2 += (1 - p_level) / (n * p_level) * (1 + gamma)
        stages.append({"level": level, "threshold": threshold, "conditional_probability": p_level, "gamma": gamma,
                       "rollouts": rollouts})
        if last or threshold == 0.0:
            failures = int(fails.sum())
            wall = time.perf_counter() - t0
            if failures == 0:  # P <= P(last level) P(F | last level): the first at its 95 % upper end
                bound = lognormal_interval(math.exp(log_p), math.sqrt(delta2))[1] * 3.0 / n
                history.append((rollouts, None))
                return Estimate("subset", None, None, (0.0, bound), rollouts, wall, 0, bound, history, stages, samples)
            p = math.exp(log_p) * p_level
            history.append((rollouts, p))
            cov = math.sqrt(delta2)
            return Estimate("subset", p, cov, lognormal_interval(p, cov), rollouts, wall, failures, None, history,
                            stages, samples)
        log_p += math.log(p_level)
        history.append((rollouts, math.exp(log_p)))
        # seeds: the nc lowest g; each starts a chain of ns states, all chains stepping in one batch
        seeds = order[:nc]
        cur_u, cur_g = u[seeds], g[seeds]
        chain_u, chain_g = [cur_u], [cur_g]
        # conditional sampling (Papaioannou et al. 2015): v = rho u + sqrt(1 - rho^2) xi leaves the
        # prior invariant, so a candidate is kept when it stays in the level; the spread scales
        # with the seeds' own and adapts toward an acceptance of 0.44 after each step
        spread = np.minimum(1.0, cur_u.std(axis=0) if nc > 1 else np.ones(d))
        log_scale = math.log(proposal_sd)
        for step in range(1, ns):
            rng = _rng(seed, "subset", level + 1, step)
            sigma = np.minimum(1.0, math.exp(log_scale) * spread)
            cand = conditional_sample(rng, cur_u, sigma)
            cand_g = _evaluate(limit_state, cand, f"ss-{level + 1}-{step}")
            rollouts += nc
            ok = cand_g <= threshold
            cur_u = np.where(ok[:, None], cand, cur_u)
            cur_g = np.where(ok, cand_g, cur_g)
            chain_u.append(cur_u)
            chain_g.append(cur_g)
            log_scale += (ok.mean() - 0.44) / math.sqrt(step)
            if progress:
                progress(nc, f"level {level + 1}, step {step}/{ns - 1}, threshold {threshold:.4g}")
        indicator_chains = np.stack(chain_g)            # (ns, nc)
        u, g = np.concatenate(chain_u), np.concatenate(chain_g)
        samples.append((level + 1, u, g))
    raise AssertionError("unreachable")  # pragma: no cover


# ----------------------------------------------------------------------------- cross-entropy IS

def _log_phi(u: np.ndarray) -> np.ndarray:
    return -0.5 * (u * u).sum(axis=1) - 0.5 * u.shape[1] * math.log(2 * math.pi)


def _log_gauss(u: np.ndarray, mean: np.ndarray, chol: np.ndarray) -> np.ndarray:
    z = np.linalg.solve(chol, (u - mean).T).T
    return -0.5 * (z * z).sum(axis=1) - np.log(np.diag(chol)).sum() - 0.5 * u.shape[1] * math.log(2 * math.pi)


def cross_entropy(limit_state: Callable, d: int, n: int, rho: float, seed: int, max_iterations: int = 12,
                  final_samples: int = 2000, start: Optional[np.ndarray] = None, progress=None) -> Estimate:
    """Cross-entropy importance sampling with a Gaussian proposal (full covariance, its
    eigenvalues kept >= 1), its mean started at ``start`` (a failing point of the gradient
    search; the origin if None). No failure under the final proposal gives no estimate and no
    bound (importance sampling supports none): ``probability`` and ``upper_bound`` are None."""
    t0 = time.perf_counter()
    mean = np.zeros(d) if start is None else np.asarray(start, float).copy()
    cov = np.eye(d)
    rollouts, stages, history, samples = 0, [], [], []
    for it in range(max_iterations):
        chol = np.linalg.cholesky(cov)
        u = mean + _rng(seed, "cross_entropy", 0, it).standard_normal((n, d)) @ chol.T
        g = _evaluate(limit_state, u, f"ce-{it}")
        rollouts += n
        samples.append((it, u, g))
        level = max(float(np.quantile(g[np.isfinite(g)], rho)) if np.isfinite(g).any() else 0.0, 0.0)
        elite = g <= level
        log_w = _log_phi(u) - _log_gauss(u, mean, chol)
        w = np.where(elite, np.exp(log_w - log_w[elite].max()), 0.0)
        stages.append({"iteration": it, "threshold": level, "mean": mean.tolist(), "rollouts": rollouts,
                       "elite": int(elite.sum())})
        if progress:
            progress(n, f"cross-entropy iteration {it}, level {level:.4g}")
        mean = (w[:, None] * u).sum(axis=0) / w.sum()
        centred = u - mean
        cov = (w[:, None, None] * centred[:, :, None] * centred[:, None, :]).sum(axis=0) / w.sum()
        # eigenvalues >= 1, the prior's: a proposal narrower than the prior in some direction has
        # lighter tails than it there, and the weights phi / q an infinite variance
        vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
        cov = (vecs * np.maximum(vals, 1.0)) @ vecs.T
        moved = float(np.sqrt(((mean - np.asarray(stages[-1]["mean"])) ** 2).sum()))
        stages[-1]["moved"] = moved
        # at level 0 the elite are the failures: refit until the mean settles (a start far inside
        # the failure region, as the gradient search's can be, needs more than one refit)
        if level == 0.0 and moved < REFIT_TOLERANCE:
            break
    chol = np.linalg.cholesky(cov)
    u = mean + _rng(seed, "cross_entropy", 1, 0).standard_normal((final_samples, d)) @ chol.T
    g = _evaluate(limit_state, u, "ce-final")
    rollouts += final_samples
    samples.append(("final", u, g))
    fails = g <= 0
    w = np.where(fails, np.exp(_log_phi(u) - _log_gauss(u, mean, chol)), 0.0)
    stages.append({"iteration": "final", "threshold": 0.0, "mean": mean.tolist(), "rollouts": rollouts,
                   "covariance": cov.tolist()})
    if progress:
        progress(final_samples, "cross-entropy final stage")
    wall = time.perf_counter() - t0
    failures = int(fails.sum())
    if failures == 0:
        history.append((rollouts, None))
        return Estimate("cross_entropy", None, None, (None, None), rollouts, wall, 0, None, history, stages, samples)
    p = float(w.mean())
    cv = float(w.std(ddof=1) / (math.sqrt(final_samples) * p)) if failures > 1 else 1.0
    history.append((rollouts, p))
    return Estimate("cross_entropy", p, cv, lognormal_interval(p, cv), rollouts, wall, failures, None, history,
                    stages, samples)


def most_probable_point(estimates) -> Optional[tuple]:
    """(u, g) of the failing sample nearest the origin over every batch seen (the design point,
    the most probable failure of the prior), or None."""
    best = None
    for est in estimates:
        for _, u, g in est.samples:
            fails = np.flatnonzero(g <= 0)
            if fails.size:
                k = fails[np.argmin((u[fails] ** 2).sum(axis=1))]
                if best is None or (u[k] ** 2).sum() < (best[0] ** 2).sum():
                    best = (u[k], float(g[k]))
    return best


def plain_mc_rollouts(p: float, cov: float) -> float:
    """Rollouts plain Monte Carlo needs for coefficient of variation ``cov`` at probability p:
    (1 - p) / (p cov^2)."""
    return (1 - p) / (p * cov * cov)
