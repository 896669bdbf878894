"""The tuning objective: per-member loss terms over a set of draws and the robust loss over them
(``kind = "metric"``: tabjax.studies.tune's docstring), and the specification as an objective
(``kind = "success"``).

"Success" is a valid rollout within every bound of ``[spec]`` (metric <= bound). Its indicator
has no useful derivative and ties every member that fails it, so the tuner minimises a smooth
surrogate of the failure indicator per rollout i instead:

    S_i = sum_j tau * softplus(r_ij / tau),   r_ij = (m_ij - b_j) / b_j   each bound scaled by itself
    L_i = 1 - exp(-S_i)                                                   in [0, 1)
          + w_invalid * (max|alpha_dot|_i / max_rate)^4                   the rate barrier of every kind

with tau = ``objective.temperature``. Far inside every bound S_i ~ 0 (L_i ~ 0, a draw that
meets the spec, and a little reward for a wider margin); a draw just outside one bound counts its
relative excess (10 % beyond: L_i ~ 0.1); a draw far outside counts ~1, like the failure it is,
so that the mean over draws tracks the rate of draws that miss the spec rather than how far the
worst ones miss it. A rollout that failed outright counts 1 + w_invalid: a miss, and a little
worse than a valid one (w_invalid = 0.1 by default), so that the search does not trade draws that
meet the spec for fewer divergences (:func:`robust_loss`), and the loss
over the draws is their mean, plus ``cvar_weight`` times the CVaR of the worst (1 - cvar_level)
fraction when asked for.
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from tabjax.definitions._tune import TuningProblem
from tabjax.sim import _batch as batch
from tabjax.sim._loop import get_leaf, set_leaf

STATE_FILE = ".tune_state.npz"   # a run's checkpoint (Adam's or the population methods'), in its --out


def initial_theta(problem: TuningProblem) -> dict:
    """Unconstrained parameters at the definition's gains: log for positive leaves."""
    theta = {}
    for leaf in problem.leaves:
        value = np.asarray(get_leaf(problem.params, leaf), float)
        theta[leaf] = np.log(value) if problem.transforms[leaf] == "log" else value
    return theta


def physical(problem: TuningProblem, theta: dict) -> dict:
    """Gains in their own units from unconstrained parameters."""
    return {leaf: (jnp.exp(v) if problem.transforms[leaf] == "log" else v) for leaf, v in theta.items()}


def with_gains(problem: TuningProblem, params, gains: dict):
    for leaf, value in gains.items():
        original = get_leaf(problem.params, leaf)
        params = set_leaf(params, leaf, tuple(value[i] for i in range(len(original)))
                          if isinstance(original, tuple) else value)
    return params


@functools.cache
def _finite_tangents():
    @jax.custom_jvp
    def finite_tangents(x):
        """x; in forward mode, its tangent with every non-finite entry replaced by 0."""
        return x

    @finite_tangents.defjvp
    def _(primals, tangents):
        return primals[0], jnp.where(jnp.isfinite(tangents[0]), tangents[0], 0.0)

    return finite_tangents


def per_member(problem: TuningProblem, gains: dict, assignments: list, finite_tangents: bool = False):
    """Metrics, status and the per-member loss terms over a batch of assignments.
    ``finite_tangents`` (forward mode): a member whose loss term has a non-finite derivative (its
    rollout's tangents overflowed: a loop that chatters at kN) contributes no gradient instead of
    making every gradient NaN; its value still counts."""
    base = with_gains(problem, problem.params, gains)
    paths = tuple(leaf for leaf, _ in assignments)
    values = tuple(v for _, v in assignments)
    m, status, diagnostics = batch.batch(batch.rollout_row(problem.cfg, paths, batch.with_diagnostics))(base, values)
    terms = member_terms(problem, m, diagnostics)
    if finite_tangents:
        return m, status, _finite_tangents()(terms), terms
    return m, status, terms


def member_terms(problem: TuningProblem, m: dict, diagnostics: dict):
    """The per-rollout loss terms L_i of a batch's metrics and diagnostics."""
    peak_rate = diagnostics["max_abs_rate_deg_s"]
    o = problem.objective
    limit = float(np.asarray(problem.params.limits.max_rate_rad_s)) * 180.0 / math.pi
    if o.get("kind") == "success":
        return spec_terms(problem.spec, o["temperature"], m) + o["invalid_weight"] * (peak_rate / limit) ** 4
    terms = m[o["metric"]]
    if o["overshoot_weight"]:
        terms = terms + o["overshoot_weight"] * m["overshoot_deg"]
    if o["effort_weight"]:
        terms = terms + o["effort_weight"] * m["effort"]
    if o["chattering_weight"]:
        terms = terms + o["chattering_weight"] * m["tv_u"]
    return terms + o["invalid_weight"] * (peak_rate / limit) ** 4


def failed_value(problem: TuningProblem, worst_ok):
    """What a failed draw counts (NumPy or JAX): for ``kind = "metric"`` 2 x the worst valid loss
    + the invalid weight, for ``kind = "success"`` 1 + the invalid weight."""
    w = problem.objective["invalid_weight"]
    return 1.0 + w if problem.objective.get("kind") == "success" else 2.0 * worst_ok + w


def robust_loss(problem: TuningProblem, terms, status):
    """mean + lambda CVaR_beta of the member losses; failed members count as a constant: for
    ``kind = "metric"`` 2 x the worst valid loss + the invalid weight, for ``kind = "success"``
    1 + the invalid weight (a miss, and a little worse than a valid one)."""
    ok = status == 0
    worst_ok = jax.lax.stop_gradient(jnp.max(jnp.where(ok, terms, -jnp.inf)))
    worst_ok = jnp.where(jnp.isfinite(worst_ok), worst_ok, 0.0)
    losses = jnp.where(ok, terms, jax.lax.stop_gradient(failed_value(problem, worst_ok)))
    n = losses.shape[0]
    k = max(1, int(math.ceil((1.0 - problem.objective["cvar_level"]) * n - 1e-9)))
    tail = jnp.mean(jnp.sort(losses)[-k:])
    return jnp.mean(losses) + problem.objective["cvar_weight"] * tail, losses


def make_loss(problem: TuningProblem, assignments=None):
    """loss(theta) -> (loss, aux) over the training set (or ``assignments``)."""
    assignments = problem.train if assignments is None else assignments

    forward = problem.optimizer["gradient"] == "forward"

    def loss(theta):
        out = per_member(problem, physical(problem, theta), assignments, finite_tangents=forward)
        m, status, terms = out[:3]
        value, losses = robust_loss(problem, terms, status)
        aux = {"losses": losses, "status": status, "metric": m[problem.objective["metric"]]}
        return value, ({**aux, "raw_terms": out[3]} if forward else aux)

    return loss


def forward_value_and_grad(f):
    """Like ``jax.value_and_grad(f, has_aux=True)`` for a scalar f of a small pytree, by forward
    mode: one Jacobian-vector product per input scalar, vmapped over the unit tangents (the
    primal and aux do not depend on the tangent, so they are computed once). Memory does not
    grow with the scan length."""
    def value_and_grad(theta):
        flat, unravel = ravel_pytree(theta)

        def directional(tangent):
            (value, aux), (derivative, aux_tangent) = jax.jvp(lambda x: f(unravel(x)), (flat,), (tangent,))
            raw = aux_tangent.get("raw_terms") if isinstance(aux_tangent, dict) else None
            dropped = jnp.sum(~jnp.isfinite(raw)) if raw is not None else jnp.zeros((), jnp.int32)
            return value, aux, derivative, dropped, (raw if raw is not None else jnp.zeros(0, flat.dtype))

        value, aux, derivatives, dropped, members = jax.vmap(directional, out_axes=(None, None, 0, 0, 1))(
            jnp.eye(flat.size, dtype=flat.dtype))
        if isinstance(aux, dict) and "raw_terms" in aux:  # members whose gradient was non-finite
            # members: each training member's own derivative (members x scalars), for the diagnostics
            aux = {**{k: v for k, v in aux.items() if k != "raw_terms"}, "dropped": jnp.max(dropped),
                   "member_gradients": members}
        return (value, aux), unravel(derivatives)

    return value_and_grad


def value_and_grad(problem: TuningProblem, assignments=None):
    """theta -> ((loss, aux), gradient) of :func:`make_loss` in the problem's gradient mode
    (``optimizer.gradient``: forward or reverse)."""
    loss = make_loss(problem, assignments)
    if problem.optimizer["gradient"] == "forward":
        return forward_value_and_grad(loss)
    return jax.value_and_grad(loss, has_aux=True)


def physical_numpy(problem: TuningProblem, theta: dict) -> dict:
    """:func:`physical` in NumPy (no JAX array for values that only go back to NumPy)."""
    return {leaf: (np.exp(np.asarray(v, float)) if problem.transforms[leaf] == "log" else np.asarray(v, float))
            for leaf, v in theta.items()}


def set_size(assignments: list) -> int:
    """Rollouts of a training or held-out set (its assignments' batch axis)."""
    leaves = [leaf for _, values in assignments for leaf in jax.tree_util.tree_leaves(values)]
    return int(np.shape(leaves[0])[0]) if leaves else 1


def history_row(problem: TuningProblem, step: int, loss: float, grad_norm: float, theta) -> dict:
    gains = {leaf: np.asarray(v) for leaf, v in physical(problem, theta).items()}
    row = {"step": step, "loss": loss, "grad_norm": grad_norm}
    for leaf, value in gains.items():
        flat = np.atleast_1d(value)
        if flat.size == 1:
            row[leaf] = float(flat[0])
        else:
            for i, v in enumerate(flat):
                row[f"{leaf}[{i}]"] = float(v)
    return row


def spec_terms(spec: dict, temperature: float, m: dict):
    """The surrogate 1 - exp(-S_i) of a batch's metrics (an array over rollouts)."""
    total = 0.0
    for name, bound in spec.items():
        margin = (m[name] - bound) / (bound * temperature)
        total = total + temperature * jax.nn.softplus(margin)
    return 1.0 - jnp.exp(-jnp.asarray(total))
