"""The least-squares fit of ``tabjax identify``: multiple shooting through the replay
(:mod:`tabjax.sim._replay`), optimistix's Levenberg-Marquardt, the delay profiled over its
integer range, several starts as one vmapped batch, and the Gauss-Newton covariance.

The unknowns z are the fitted leaves (the logarithm of each positive one) followed by each
segment's initial state (its angle [deg] and its rate [deg/s] / 100, scaled to be of the order
of the other unknowns) and, behind a sheath stage, the memory of the stages after it there (in
units of 10 mN). The residuals, in degrees, are the measured
minus the predicted angle at every sample, then the continuity terms: at each boundary between
segments, ``weight`` times the jump in angle [deg], in rate [deg/s] times the segment's duration
[s] and in those stages' memory [10 mN], between what the earlier segment reaches and the
later one's own start.

The channel's memory is otherwise a function of the leaves: the stages run on the delayed
command alone. A stage after the sheath sees the capstan's gain, which reads the tip's rate;
from the log's noisy rate its memory would be biased, so it is fitted like the segments' states.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from tabjax.sim import _replay as replay_mod
from tabjax.sim._params import LoopConfig, Params, set_leaf
from tabjax._util.units import DEG
from tabjax.sim import _channel as channel

RATE_SCALE = 100.0   # a segment's initial rate is fitted in units of 100 deg/s
MEMORY_SCALE = 100.0  # a fitted channel memory in units of 10 mN (a force in N times 100)


@dataclasses.dataclass(frozen=True)
class Problem:
    """What one fit needs. ``leaves``: the continuous leaves fitted; ``log_space``: which are
    fitted in log space (the positive ones); ``initial``, ``lower``, ``upper``: their initial
    values and the bounds starts are drawn in; ``delays``: the delay range profiled (one value:
    the delay is fixed); ``command`` [N] and ``angle_deg`` per sample."""

    cfg: LoopConfig
    params: Params
    leaves: tuple
    log_space: tuple
    initial: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    delays: tuple
    command: np.ndarray
    angle_deg: np.ndarray
    period_s: float
    segment_samples: int
    weight: float = 1.0

    @property
    def segments(self) -> int:
        return replay_mod.segment_count(len(self.command), self.segment_samples)

    @property
    def n_theta(self) -> int:
        return len(self.leaves)

    @functools.cached_property
    def free_memory(self) -> np.ndarray:
        """Indices of the channel memory's scalars that are fitted: those of the stages after a
        sheath stage (the capstan reads the tip's rate)."""
        return free_memory_indices(self.cfg, self.params)

    @property
    def start_width(self) -> int:
        """The unknowns of each segment's start: angle, rate and the fitted memory."""
        return 2 + len(self.free_memory)

    @property
    def n_unknowns(self) -> int:
        return self.n_theta + self.start_width * self.segments


def free_memory_indices(cfg: LoopConfig, params: Params) -> np.ndarray:
    """The flat memory's scalars (:meth:`_Pieces.memory`'s columns) of the stages after a sheath."""

    force_path = channel.path(cfg)
    if not force_path.stages:
        return np.zeros(0, int)
    states = channel.init(force_path, params, jnp.zeros(()), channel.StageContext(*(jnp.zeros(()),) * 4))
    out, k, after = [], 0, False
    for (kind, _), state in zip(force_path.stages, states):
        count = len(jax.tree_util.tree_leaves(state))
        if after:
            out.extend(range(k, k + count))
        k += count
        after = after or kind == "sheath"
    return np.asarray(out, int)


def to_z(problem: Problem, theta) -> np.ndarray:
    """Physical leaf values -> the fitted coordinates (log for the positive leaves)."""
    theta = np.asarray(theta, float)
    return np.where(problem.log_space, np.log(np.where(problem.log_space, theta, 1.0)), theta)


def to_theta(problem: Problem, z):
    """The fitted coordinates -> physical values (works on JAX and NumPy arrays)."""
    log = jnp.asarray(problem.log_space)
    return jnp.where(log, jnp.exp(z), z)


def rate_estimate(angle_deg, period_s: float, half: int = 5):
    """The rate [deg/s] at each sample: the slope of the least-squares line through the 2 half + 1
    samples around it (the window cut at the log's ends, as numpy.polyfit would see it). Linear in
    the angle and traceable (the capstan's context reads it from a bootstrap replicate too)."""
    x = jnp.asarray(angle_deg)
    n = x.shape[0]
    width = 2 * half + 1

    def window_weights(lo, hi, at, size):
        t = np.arange(lo, hi) * period_s
        w = np.zeros(size)
        if hi - lo > 1:
            w[lo - at: hi - at] = (t - t.mean()) / np.sum((t - t.mean()) ** 2)
        return w

    if n <= 2 * width:           # a short log: one small matrix of every sample's weights
        dense = np.stack([window_weights(max(0, k - half), min(n, k + half + 1), 0, n) for k in range(n)])
        return jnp.asarray(dense) @ x
    # row k: the weights over the window's 2 half + 1 samples
    head = np.stack([window_weights(0, k + half + 1, 0, width) for k in range(half)])
    tail = np.stack([window_weights(k - half, n, n - width, width) for k in range(n - half, n)])
    offsets = np.arange(-half, half + 1)
    kernel = offsets / np.sum(offsets**2) / period_s
    interior = jnp.convolve(x, jnp.asarray(kernel[::-1]), mode="valid")           # samples half .. n - half - 1
    return jnp.concatenate([jnp.asarray(head) @ x[:width], interior, jnp.asarray(tail) @ x[n - width:]])


def initial_starts(problem: Problem) -> np.ndarray:
    """Each segment's initial state from the log (angle, rate estimate) and, behind a sheath,
    the memory of the stages after it (run on the log's rate at the initial leaves and the
    first delay of the range), in z's units: (segments * start_width,)."""
    idx = np.arange(problem.segments) * problem.segment_samples
    rate = np.asarray(rate_estimate(problem.angle_deg, problem.period_s))[idx]
    columns = [problem.angle_deg[idx], rate / RATE_SCALE]
    free = problem.free_memory
    if free.size:
        pieces = _Pieces(problem, jnp.asarray(problem.angle_deg), jnp.asarray(problem.command))
        mem, _ = pieces.memory(jnp.asarray(to_z(problem, problem.initial)), int(problem.delays[0]))
        columns += list(np.asarray(mem)[:, free].T * MEMORY_SCALE)
    return np.stack(columns, axis=1).reshape(-1)


def with_leaves(problem: Problem, params: Params, theta) -> Params:
    """``params`` with the fitted leaves set to ``theta`` (physical values)."""
    for i, leaf in enumerate(problem.leaves):
        params = set_leaf(params, leaf, theta[i])
    return params


class _Pieces:
    """The residual in two parts that the Jacobian follows: the channel's memory at each
    segment's start (a function of the leaves), and each segment (a function of the leaves,
    its own start and that memory)."""

    def __init__(self, problem: Problem, measured, command):
        self.problem = problem
        self.command = command
        # the channel's context (only the sheath's capstan reads it): the logged angle and rate
        self.alpha_log = measured * DEG
        self.rate_log = rate_estimate(measured, problem.period_s) * DEG
        self.p = problem.n_theta
        self.seg_dur = problem.segment_samples * problem.period_s

    def params(self, z_theta):
        return replay_mod.prepared(self.problem.cfg, with_leaves(self.problem, self.problem.params,
                                                                 to_theta(self.problem, z_theta)))

    def memory(self, z_theta, delay):
        """(segments, m): the memory's scalars at each segment's start, and its tree structure."""
        mem = replay_mod.channel_memory(self.problem.cfg, self.params(z_theta), self.command, delay,
                                        self.alpha_log, self.rate_log, self.problem.segment_samples)
        leaves, tree = jax.tree_util.tree_flatten(mem)
        flat = jnp.stack(leaves, axis=1) if leaves else jnp.zeros((self.problem.segments, 0))
        return flat, tree

    def segment(self, z_theta, z_start, mem_flat, j, delay, tree):
        """(angle [deg] at the segment's samples, end state in the starts' units: angle, rate and
        the fitted memory, which replaces those scalars of ``mem_flat``)."""
        start = jnp.stack([z_start[0] * DEG, z_start[1] * RATE_SCALE * DEG])
        free = self.problem.free_memory
        if free.size:
            mem_flat = mem_flat.at[free].set(z_start[2:] / MEMORY_SCALE)
        mem = jax.tree_util.tree_unflatten(tree, list(mem_flat))
        alpha, end, mem_end = replay_mod.segment(self.problem.cfg, self.params(z_theta), self.command, delay, start,
                                                 mem, j, self.problem.segment_samples)
        end_mem = jnp.stack(jax.tree_util.tree_leaves(mem_end))[free] * MEMORY_SCALE if free.size else jnp.zeros(0)
        return alpha / DEG, jnp.concatenate([jnp.stack([end[0] / DEG, end[1] / DEG / RATE_SCALE]), end_mem])

    def jump_scales(self):
        """The continuity terms' weights per start component: angle, rate times the segment's
        duration, memory."""
        w = self.problem.weight
        return [w, w * RATE_SCALE * self.seg_dur] + [w] * len(self.problem.free_memory)

    def assemble(self, measured, predicted, ends, starts):
        """The residual vector from the segments' predictions and ends."""
        n = measured.shape[0]
        jumps = [scale * (ends[:-1, c] - starts[1:, c]) for c, scale in enumerate(self.jump_scales())]
        return jnp.concatenate([measured - predicted.reshape(-1)[:n]] + jumps)


def residual_fn(problem: Problem):
    """r(z, (delay, measured_deg)): the residual vector (module docstring) against the angle
    ``measured_deg`` (n,) (the log's, or a bootstrap replicate's), whose forward derivative is
    :func:`jacobian`'s (the solver's linearisation costs one pass of the segments with p + 2 + m
    tangents each: the leaves, the segment's own start and the channel's memory)."""
    p = problem.n_theta

    def plain(z, args):
        delay, measured, command = args
        pieces = _Pieces(problem, measured, command)
        starts = z[p:].reshape(-1, problem.start_width)
        mem, tree = pieces.memory(z[:p], delay)
        run = lambda zs, m, j: pieces.segment(z[:p], zs, m, j, delay, tree)
        predicted, ends = jax.vmap(run)(starts, mem, jnp.arange(problem.segments))
        return pieces.assemble(measured, predicted, ends, starts)

    @jax.custom_jvp
    def residual(z, args):
        return plain(z, args)

    @residual.defjvp
    def _jvp(primals, tangents):
        z, args = primals
        value, jac = _value_and_jacobian(problem, z, args)
        return value, jac @ tangents[0]

    residual.plain = plain
    return residual


def _value_and_jacobian(problem: Problem, z, args):
    """(r, dr/dz) with the block structure of multiple shooting: each segment's rows depend on the
    leaves (directly and through the channel's memory) and on its own start; each continuity
    row on the leaves, one segment's start and the next one's."""
    delay, measured, command = args
    pieces = _Pieces(problem, measured, command)
    p, nseg, L, k = problem.n_theta, problem.segments, problem.segment_samples, problem.start_width
    n = measured.shape[0]
    z_theta, starts = z[:p], z[p:].reshape(-1, k)
    mem, tree = pieces.memory(z_theta, delay)
    dmem = jax.jacfwd(lambda zt: pieces.memory(zt, delay)[0])(z_theta)            # (nseg, m, p)

    def one(zs, m, j, dm):
        f = lambda zt, zs_, m_: pieces.segment(zt, zs_, m_, j, delay, tree)
        out = f(z_theta, zs, m)
        (a_t, a_s, a_m), (e_t, e_s, e_m) = jax.jacfwd(f, argnums=(0, 1, 2))(z_theta, zs, m)
        return out, (a_t + a_m @ dm, a_s), (e_t + e_m @ dm, e_s)

    (predicted, ends), (a_theta, a_start), (e_theta, e_start) = jax.vmap(one)(starts, mem, jnp.arange(nseg), dmem)
    value = pieces.assemble(measured, predicted, ends, starts)
    zcols = p + k * nseg
    # measurement rows: -(d predicted); a sample's start columns are its segment's
    rows = jnp.arange(n)
    first = p + k * (rows // L)
    jac_meas = jnp.zeros((n, zcols)).at[:, :p].set(-a_theta.reshape(nseg * L, p)[:n])
    rows_start = -a_start.reshape(nseg * L, k)[:n]
    for c in range(k):
        jac_meas = jac_meas.at[rows, first + c].set(rows_start[:, c])
    # continuity rows: scale (end_j - start_{j+1}), per component of the start
    blocks = []
    j = jnp.arange(nseg - 1)
    for comp, scale in enumerate(pieces.jump_scales()):
        block = jnp.zeros((nseg - 1, zcols)).at[:, :p].set(scale * e_theta[:-1, comp])
        for c in range(k):
            block = block.at[j, p + k * j + c].add(scale * e_start[:-1, comp, c])
        blocks.append(block.at[j, p + k * (j + 1) + comp].add(-scale))
    return value, jnp.concatenate([jac_meas] + blocks, axis=0)


def data_args(problem: Problem, delay, measured=None, command=None) -> tuple:
    """The residual's ``args``: (delay, measured angle [deg], command [N]), the log's by default."""
    return (jnp.asarray(delay, jnp.int32), jnp.asarray(problem.angle_deg if measured is None else measured),
            jnp.asarray(problem.command if command is None else command))


def predicted_deg(problem: Problem, z, delay: int) -> np.ndarray:
    """The fitted model's angle [deg] at every sample (the measured angle minus the residual)."""
    r = jax.jit(residual_fn(problem).plain)(jnp.asarray(z), data_args(problem, delay))
    return problem.angle_deg - np.asarray(r)[: len(problem.angle_deg)]


def jacobian_fn(problem: Problem):
    """A jitted f(z, args) -> (r, dr/dz) for logs of this problem's length and structure."""
    return jax.jit(lambda z, args: _value_and_jacobian(problem, z, args))


def jacobian(problem: Problem, z, delay: int, measured=None, command=None, fn=None) -> tuple[np.ndarray, np.ndarray]:
    """(r, dr/dz) at ``z`` (NumPy), on the log or on ``measured`` and ``command``."""
    value, jac = (fn or jacobian_fn(problem))(jnp.asarray(z), data_args(problem, delay, measured, command))
    return np.asarray(value), np.asarray(jac)


def make_solver(problem: Problem, max_steps: int = 80, rtol: float = 1e-6, scales=None):
    """f(z0s (B, Z), delays (B,), measured (B, n), commands (B, n) or None: the log's) -> (z,
    cost = sum of squared residuals, steps, converged) per row: Levenberg-Marquardt from each row, one vmapped batch, compiled
    once for the problem (the same B serves every call without recompiling)."""
    import lineax as lx
    import optimistix as optx

    plain = residual_fn(problem)
    scale = jnp.ones(problem.n_unknowns) if scales is None else jnp.asarray(scales)
    residual = lambda u, args: plain(u / scale, args)
    # the damped step by the normal equations (Cholesky of an (unknowns)^2 matrix): a QR of the
    # (residuals x unknowns) Jacobian costs several Jacobians on a CPU
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=rtol, linear_solver=lx.Normal(lx.Cholesky()))

    def one(z0, delay, measured, command):
        args = (delay, measured, command)
        sol = optx.least_squares(residual, solver, z0 * scale, args=args, max_steps=max_steps, throw=False)
        z = sol.value / scale
        r = plain(z, args)
        return z, jnp.sum(r**2), sol.stats["num_steps"], sol.result == optx.RESULTS.successful

    batched = jax.jit(jax.vmap(one))

    def run(z0s, delays, measured, commands=None):
        commands = np.repeat(problem.command[None], len(z0s), axis=0) if commands is None else commands
        out = batched(jnp.asarray(z0s), jnp.asarray(delays, jnp.int32), jnp.asarray(measured), jnp.asarray(commands))
        return tuple(np.asarray(x) for x in out)

    return run


def covariance(problem: Problem, z: np.ndarray, delay: int, measured=None, command=None, fn=None) -> dict:
    """The Gauss-Newton covariance at ``z``: s^2 (J^T J)^-1 with s^2 = RSS / (N - P) over every
    residual; the fitted leaves' block, their correlation matrix, and the singular values of
    their column-scaled information (the Schur complement of the segments' initial states)."""
    r, jac = jacobian(problem, z, delay, measured, command, fn)
    n_all, n_z = jac.shape
    s2 = float(r @ r) / max(n_all - n_z, 1)
    info = jac.T @ jac
    cov = s2 * np.linalg.pinv(info, rcond=1e-14, hermitian=True)
    p = problem.n_theta
    block = cov[:p, :p]
    se = np.sqrt(np.maximum(np.diag(block), 0.0))
    corr = block / np.maximum(np.outer(se, se), 1e-300)
    # the information about the leaves once the initial states are profiled out, column-scaled
    schur = info[:p, :p] - info[:p, p:] @ np.linalg.pinv(info[p:, p:], rcond=1e-14, hermitian=True) @ info[p:, :p]
    scale = np.sqrt(np.maximum(np.diag(schur), 1e-150))
    sv, vectors = np.linalg.eigh(schur / np.outer(scale, scale))
    order = np.argsort(sv)[::-1]
    n_meas = len(problem.angle_deg)
    return {"se_z": se, "cov_z": block, "corr": corr, "s2": s2,
            "singular_values": np.sqrt(np.maximum(sv[order], 0.0)), "singular_vectors": vectors[:, order],
            "residual_rms_deg": float(np.sqrt(np.mean(r[:n_meas] ** 2))), "dof": n_all - n_z}
