"""One compiled program for every rollout a tuning run makes: rows of (gain set, draw).

A row is one rollout: search coordinates z (theta = theta_0 + scale * z, tabjax.studies.tune's
unconstrained gains; z = 0 the definition's gains) and one draw of a set (training, validation or
held-out: the values of its axes' leaves). A population's generation, the grid baseline, and the
validation and held-out evaluations are all batches of such rows, cut into chunks of one fixed
size (a short last one rounded up to 64 rows with copies of its first row, whose results are
dropped), so one compiled program serves them all: a new gain set or a new set of draws never
recompiles.
"""
from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from tabjax.report import stats
from tabjax.sim import _batch as batch
from tabjax.sim._loop import rollout
from tabjax.studies import _tune_objective as tune_objective


def coordinates(problem):
    """(theta_0 flat, scale flat, unflatten: flat -> {leaf: array}) of the search coordinates:
    scale 1 for log leaves, the centres' spread for the fuzzy centres, so that one step means the
    same for every leaf."""
    theta0 = tune_objective.initial_theta(problem)
    shapes, flat, scale = {}, [], []
    for leaf in problem.leaves:
        v = np.asarray(theta0[leaf], float)
        shapes[leaf] = v.shape
        flat.append(np.ravel(v))
        spread = float(np.ptp(v)) if v.size > 1 else 0.0
        scale.append(np.full(v.size, 1.0 if problem.transforms[leaf] == "log" else (spread or 1.0)))
    flat, scale = np.concatenate(flat), np.concatenate(scale)

    def unflatten(x):
        out, i = {}, 0
        for leaf in problem.leaves:
            n = int(np.prod(shapes[leaf], dtype=int))
            out[leaf] = x[..., i:i + n].reshape(x.shape[:-1] + shapes[leaf])
            i += n
        return out

    return flat, scale, unflatten


def theta_of(problem, z) -> dict:
    """The tuner's unconstrained parameters of search coordinates z."""
    theta0, scale, unflatten = coordinates(problem)
    return {k: np.asarray(v) for k, v in unflatten(theta0 + scale * np.asarray(z, float)).items()}


def z_of(problem, gains: dict) -> np.ndarray:
    """The search coordinates of physical gains (the inverse of :func:`theta_of` then tune_objective.physical)."""
    theta0, scale, _ = coordinates(problem)
    flat = np.concatenate([np.ravel(np.log(np.asarray(gains[leaf], float)) if problem.transforms[leaf] == "log"
                                    else np.asarray(gains[leaf], float)) for leaf in problem.leaves])
    return (flat - theta0) / scale


class Rows:
    """Rollouts of (z, draw) rows through one compiled program of ``size`` rows per call."""

    def __init__(self, problem, size: int):
        self.problem, self.size = problem, int(size)
        self.theta0, self.scale, self.unflatten = coordinates(problem)
        self.compiled, self.compile_s, self.peak_memory_mb = {}, 0.0, None

    def _program(self, paths: tuple):
        problem, cfg = self.problem, self.problem.cfg
        theta0, scale, unflatten = jnp.asarray(self.theta0), jnp.asarray(self.scale), self.unflatten

        def row(base, r):
            z, values = r
            p = tune_objective.with_gains(problem, batch.set_leaves(base, paths, values), tune_objective.physical(problem, unflatten(theta0 + scale * z)))
            return batch.with_diagnostics(rollout(cfg, p))

        def run(z, values):
            m, status, diagnostics = batch.batch(row)(problem.params, (z, values))
            return m, status, tune_objective.member_terms(problem, m, diagnostics)

        return jax.jit(run)

    def _compiled_for(self, paths, z, values):
        key = (paths, len(z))
        if key not in self.compiled:
            t0 = time.perf_counter()
            compiled = self._program(paths).lower(z, values).compile()
            self.compile_s += time.perf_counter() - t0
            memory = compiled.memory_analysis()
            if memory is not None:
                self.peak_memory_mb = (memory.temp_size_in_bytes + memory.argument_size_in_bytes
                                       + memory.output_size_in_bytes) / 1e6
            self.compiled[key] = compiled
        return self.compiled[key]

    def _chunk(self, z, values, draws, padded):
        zc = np.asarray(z, float)[padded].astype(np.dtype(self.problem.cfg.dtype))
        return zc, jax.tree_util.tree_map(lambda a: np.asarray(a)[np.asarray(draws)[padded]], values)

    def prepare(self, assignments: list) -> None:
        """Compile the program for a set's leaves (a no-op once compiled), running nothing."""
        paths = tuple(leaf for leaf, _ in assignments)
        values = tuple(v for _, v in assignments)
        zc, vc = self._chunk(np.zeros((1, self.theta0.size)), values, [0], np.zeros(self.size, int))
        self._compiled_for(paths, zc, vc)

    def run(self, z, assignments: list, draws) -> tuple[dict, np.ndarray, np.ndarray]:
        """(metrics, status, loss terms) of rows ``z[i]`` x draw ``draws[i]`` of ``assignments``."""
        z = np.asarray(z, float).reshape(len(draws), -1)
        draws = np.asarray(draws, int)
        paths = tuple(leaf for leaf, _ in assignments)
        values = tuple(v for _, v in assignments)
        pieces = []
        for start in range(0, len(draws), self.size):
            index = np.arange(start, min(start + self.size, len(draws)))
            # a short last chunk runs through a program of its own length, to 64 rows
            length = self.size if index.size == self.size else min(self.size, -(-index.size // 64) * 64)
            padded = np.concatenate([index, np.full(length - index.size, index[0])])
            zc, vc = self._chunk(z, values, draws, padded)
            m, status, terms = self._compiled_for(paths, zc, vc)(zc, vc)
            keep = slice(0, index.size)
            pieces.append(({k: np.asarray(v, float)[keep] for k, v in m.items()}, np.asarray(status)[keep],
                           np.asarray(terms, float)[keep]))
        metrics = {k: np.concatenate([p[0][k] for p in pieces]) for k in pieces[0][0]}
        return metrics, np.concatenate([p[1] for p in pieces]), np.concatenate([p[2] for p in pieces])

    def candidates(self, zs, assignments: list) -> list:
        """Per gain set of ``zs`` (candidates x scalars): (metrics, status, terms) over every draw."""
        zs = np.atleast_2d(np.asarray(zs, float))
        draws = tune_objective.set_size(assignments)
        metrics, status, terms = self.run(np.repeat(zs, draws, axis=0), assignments, np.tile(np.arange(draws), len(zs)))
        cut = lambda a, k: a[k * draws:(k + 1) * draws]
        return [({n: cut(v, k) for n, v in metrics.items()}, cut(status, k), cut(terms, k)) for k in range(len(zs))]

    def losses(self, zs, assignments: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(training loss, failed, ok draws) per gain set of ``zs``: tune_objective.robust_loss over the draws;
        failed: every draw failed, or the loss is not finite."""
        loss, failed, ok = [], [], []
        for _, status, terms in self.candidates(zs, assignments):
            value = float(tune_objective.robust_loss(self.problem, terms, status)[0])
            n_ok = int(np.count_nonzero(status == 0))
            loss.append(value), ok.append(n_ok), failed.append(n_ok == 0 or not np.isfinite(value))
        return np.asarray(loss), np.asarray(failed), np.asarray(ok)


def success_record(problem, metrics: dict, status: np.ndarray) -> dict:
    """valid and (with a spec) meets-spec counts of one gain set over a set, with Wilson intervals."""
    n, valid = int(status.size), int(np.count_nonzero(status == 0))
    record = {"count": n, "valid": valid, "valid_ci95": list(stats.wilson_interval(valid, n))}
    if problem.spec:
        good = int(np.count_nonzero(stats.meets_spec(status == 0, metrics, problem.spec)))
        record.update(meets_spec=good, meets_spec_ci95=list(stats.wilson_interval(good, n)))
    return record
