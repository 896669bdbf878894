"""The batch runner: every study, and the bench, runs its rollouts through this module.

A batch is a base :class:`~tabjax.sim._loop.Params` (shared by every row) and, for each swept
leaf path, one value per row. The runner sets the leaves on the base, rolls out, keeps what
``outputs`` selects, and batches that over the rows:

- ``jax.vmap`` over the rows, run ``block_rows`` rows at a time (``lax.map`` with
  ``batch_size``) when a device holds more: each block's per-step working set (a few dozen
  arrays of one value per row) then stays in the core's cache for the whole horizon;
- over several devices: :class:`OnDevices` (the sweeps, the bench) runs the one-device program,
  compiled for each device, on each device's share of the rows, so that a row's arithmetic does
  not depend on the device count; :func:`simulate_batch` shards over a mesh (``shard_map``),
  equal to one device to rounding;
- the base is an argument, not a constant, so new values reuse the compiled program.

:func:`batch` builds the (unjitted) batched function of any per-row function, for studies that
differentiate through it (tune, worst); :func:`run_batch` is the jitted rollout batch;
:func:`simulate_batch` is the public face, with input validation.
"""
from __future__ import annotations

import functools
from typing import Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh
from jax.sharding import PartitionSpec

from tabjax.sim import _runtime as runtime
from tabjax.sim._loop import LoopConfig, Params, RolloutResult, rollout, set_leaf
from tabjax.sim._channel import lines_for
from tabjax.sim._validation import validate_params

BLOCK_ROWS = 2048  # CPU: the ~55 carried arrays of 2048 values (AFSMC) fit a core's L2 cache
AXIS = "batch"


def default_block_rows() -> int:
    """BLOCK_ROWS on the CPU; 0 (one vmap) on accelerators, which need wide batches to fill."""
    return BLOCK_ROWS if jax.default_backend() == "cpu" else 0


def _check_block_rows(block_rows) -> int:
    if block_rows is None:
        return default_block_rows()
    if not isinstance(block_rows, int) or isinstance(block_rows, bool) or block_rows < 0:
        raise ValueError(f"block_rows: must be an integer >= 0, got {block_rows!r}")
    return block_rows


def blocked(fn: Callable, block_rows: Optional[int] = None) -> Callable:
    """``jax.vmap(fn)`` over the leading axis of its argument, run ``block_rows`` rows at a time
    when there are more (0 = never block; None = :func:`default_block_rows`)."""
    block_rows = _check_block_rows(block_rows)

    def run(rows):
        n = jax.tree_util.tree_leaves(rows)[0].shape[0]
        if not block_rows or n <= block_rows:
            return jax.vmap(fn)(rows)
        return lax.map(fn, rows, batch_size=block_rows)

    return run


def set_leaves(params: Params, paths: Sequence[str], values: Sequence) -> Params:
    """``params`` with the leaf (or sub-tree) at each dotted path replaced by its value."""
    for path, value in zip(paths, values):
        params = set_leaf(params, path, value)
    return params


def metrics_and_status(result: RolloutResult):
    """Outputs of a batch: (metrics, status)."""
    return result.metrics, result.status


def with_diagnostics(result: RolloutResult):
    """Outputs of a batch: (metrics, status, diagnostics)."""
    return result.metrics, result.status, result.diagnostics


def whole_result(result: RolloutResult):
    """Outputs of a batch: the whole RolloutResult (with its trajectory, if recorded)."""
    return result


def mesh_of(devices: int):
    """A one-axis mesh over the first ``devices`` local devices (ValueError if there are fewer)."""
    local = jax.local_devices()
    if devices > len(local):
        raise ValueError(f"devices: {devices} requested but only {len(local)} local devices ({local[0].platform}); "
                         "on the CPU call tabjax.configure_cpu() before JAX starts, or set "
                         "XLA_FLAGS=--xla_force_host_platform_device_count=N")
    return Mesh(np.array(local[:devices]), (AXIS,))


def batch(row_fn: Callable, block_rows: Optional[int] = None, mesh=None) -> Callable:
    """``run(shared, rows)``: ``row_fn(shared, row)`` for every row of ``rows`` (a pytree whose
    leaves share a leading axis), vmapped and blocked per device, and sharded over ``mesh`` when
    given (the row count must then be a multiple of its size). Not jitted: callers jit it, or
    differentiate through it first."""

    def local(shared, rows):
        return blocked(lambda row: row_fn(shared, row), block_rows)(rows)

    if mesh is None or mesh.size == 1:
        return local

    return jax.shard_map(local, mesh=mesh, in_specs=(PartitionSpec(), PartitionSpec(AXIS)),
                         out_specs=PartitionSpec(AXIS), check_vma=False)


class OnDevices(NamedTuple):
    """One program compiled for each device (``calls[k]`` runs on ``devices[k]``): ``run(rows)``
    gives device k the k-th equal share of the rows, dispatched asynchronously so that the
    devices run side by side, and joins the outputs in row order (NumPy arrays). Every row runs
    the program one device runs, at the same place in it, whatever the device count."""

    calls: tuple
    devices: tuple

    def __call__(self, rows):
        n = len(self.calls)
        size = len(jax.tree_util.tree_leaves(rows)[0]) // n
        outs = [call(jax.device_put(jax.tree_util.tree_map(lambda a: a[k * size:(k + 1) * size], rows), device))
                for k, (call, device) in enumerate(zip(self.calls, self.devices))]
        return jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *outs)


def lower_on_devices(run: Callable, shared, share, devices) -> list:
    """``run`` (a jitted ``run(shared, rows)``, not sharded) lowered for each of ``devices`` with
    one device's ``share`` of the rows (the same program for each: compile them side by side)."""
    return [run.lower(jax.device_put(shared, d), jax.device_put(share, d)) for d in devices]


def bound_on_devices(compiled: Sequence, shared, devices) -> OnDevices:
    """An :class:`OnDevices` of the programs ``compiled`` (one per device) with ``shared`` bound."""
    return OnDevices(tuple(functools.partial(exe, jax.device_put(shared, d)) for exe, d in zip(compiled, devices)),
                     tuple(devices))


def on_devices(run: Callable, shared, rows, devices) -> tuple:
    """``run`` compiled for each of ``devices`` for its equal share of ``rows``: (an
    :class:`OnDevices` over ``rows`` with ``shared`` bound, the compiled programs)."""
    size = len(jax.tree_util.tree_leaves(rows)[0]) // len(devices)
    share = jax.tree_util.tree_map(lambda a: np.asarray(a)[:size], rows)
    compiled = [low.compile() for low in lower_on_devices(run, shared, share, devices)]
    return bound_on_devices(compiled, shared, devices), compiled


def rollout_row(cfg: LoopConfig, paths: tuple, outputs: Callable = metrics_and_status, fixed: Optional[Params] = None,
                shared_field: Optional[str] = None) -> Callable:
    """The per-row function of a rollout batch, ``(shared, values) -> outputs(rollout)``.

    Without ``fixed``, ``shared`` is the base Params (an argument: new values reuse the program).
    With ``fixed``, the base is those Params, folded into the program as constants (a sweep job's
    program serves one base), and ``shared`` replaces its field ``shared_field`` when one is named
    (the gains of the laws that share a program: tabjax.model.controllers.switch)."""

    def row(shared, values):
        if fixed is None:
            base = shared
        elif shared_field is None:
            base = fixed
        else:
            base = fixed._replace(**{shared_field: shared})
        return outputs(rollout(cfg, set_leaves(base, paths, values)))

    return row


def program(cfg: LoopConfig, paths: tuple, outputs: Callable = metrics_and_status, *, fixed: Optional[Params] = None,
            shared_field: Optional[str] = None, block_rows: Optional[int] = None) -> Callable:
    """``jit(run)`` with ``run(shared, rows)`` the :func:`batch` of :func:`rollout_row`: one
    compiled program per call of this function (callers keep it, or use :func:`run_batch`); over
    several devices, :func:`on_devices` compiles it for each."""
    return jax.jit(batch(rollout_row(cfg, tuple(paths), outputs, fixed, shared_field), block_rows))


@functools.partial(jax.jit, static_argnames=("cfg", "paths", "outputs", "block_rows", "mesh"))
def run_batch(base: Params, rows, *, cfg: LoopConfig, paths: tuple, outputs: Callable = metrics_and_status,
              block_rows: Optional[int] = None, mesh=None):
    """Jitted rollout batch with the base Params as an argument: ``rows`` holds one array (or
    pytree) per path in ``paths``, each with one entry per row. Compiled once per (cfg, paths,
    outputs, block_rows, mesh) and argument shapes, in JAX's own cache: new values of the base
    or the rows never recompile. ``outputs`` must be a module-level function (it is part of the
    cache key)."""
    return batch(rollout_row(cfg, paths, outputs), block_rows, mesh)(base, tuple(rows))


def simulate_batch(cfg: LoopConfig, params: Params, batched: dict, block_rows: Optional[int] = None,
                   devices: int = 1) -> RolloutResult:
    """Rollouts over a batch, every value validated first; a float64 config runs in 64-bit mode
    whatever the global setting. The delay and latency lines are sized from the values (the
    batch's largest ``actuator.delay_steps`` and ``channel.sensing.latency_samples``), never
    shorter than ``cfg``'s.

    Args:
        cfg: the static configuration (:func:`tabjax.build`).
        params: the parameters every rollout shares but the batched leaves.
        batched: dotted leaf paths (``"plant.m"``, ``"gains.a"``) to arrays of equal length, one
            value per rollout.
        block_rows: rows per block of the scan (default: the runner's); the results do not
            depend on it (see :func:`blocked`).
        devices: shard the rows over this many local devices (their count must divide the batch).

    Returns:
        A RolloutResult whose arrays have a leading batch axis.

    Raises:
        ValueError: one line naming the invalid field and its range."""
    sizes = {path: len(values) for path, values in batched.items()}
    if len(set(sizes.values())) > 1:
        raise ValueError(f"batched: all arrays must have the same length, got {sizes}")
    if not isinstance(devices, int) or devices < 1:
        raise ValueError(f"devices: must be an integer >= 1, got {devices!r}")
    n = next(iter(sizes.values()), 0)
    if devices > 1 and n % devices:
        raise ValueError(f"devices: {devices} must divide the batch size {n}")
    mesh = mesh_of(devices) if devices > 1 else None
    block_rows = _check_block_rows(block_rows)
    with runtime.float64_scope(cfg.dtype):
        values = {path: jnp.asarray(v) for path, v in batched.items()}
        every = set_leaves(params, list(values), list(values.values()))
        cfg = lines_for(cfg, every)
        validate_params(every, cfg)
        return run_batch(params, tuple(values.values()), cfg=cfg, paths=tuple(values), outputs=whole_result,
                         block_rows=block_rows, mesh=mesh)
