"""The chunk engine of a sweep: its jobs grouped into compiled programs, vmapped over chunks of
rollouts, run on every local device (the one-device program compiled for each, so a row's
arithmetic does not depend on the device count), and the chunks persisted as they finish so
that a killed run resumes (:mod:`tabjax.studies._run_state`).

Where the chunks run is an executor: an object with ``describe() -> str`` and
``run_chunks(plan, state, chunk, n_devices, progress, share, bar) -> (timing, where)``, which
computes the chunks missing under ``state`` and writes each one there. :class:`Local` computes
them in this process; :class:`tabjax.studies._cluster.Cluster` on the workers of a Dask cluster.
Either way this process then gathers them (:func:`collect`) and writes the same files.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Protocol

import jax
import numpy as np

from tabjax import cli
from tabjax.model.controllers import switch
from tabjax._util import progress as report_progress
from tabjax._util import text
from tabjax.report import _sweep_tables as sweep_tables
from tabjax.sim import _batch as batch
from tabjax.studies import _run_state as run_state
from tabjax.studies._job_units import layout, source_of
from tabjax.studies._run_state import STATE_DIR

WORKER_TIMEOUT_S = 300.0   # s without a finished chunk before a cluster run stops (resumably)
MIN_ROWS_PER_DEVICE = 8
DEVICE_ROWS = 1024     # the most rows of one device's program
DEVICE_BLOCKS = 8      # the largest job spans 8 per-device programs: up to 8 devices all busy
EFFICIENT_ROWS = 32    # fewer rows per device run several times slower per row (docs/performance.md)


class Executor(Protocol):
    """Where a sweep's chunks run (module docstring)."""

    def describe(self) -> str: ...

    def run_chunks(self, plan, state: Path, chunk: int, n_devices, progress: bool = True, share: bool = True,
                   bar: bool | None = None) -> tuple[RunTiming, object]: ...


class Local:
    """The chunks computed in this process, on its local devices (:func:`run_chunks`)."""

    def __init__(self, n_devices: int):
        self.n_devices = n_devices

    def describe(self) -> str:
        return f"{self.n_devices} device(s)"

    def run_chunks(self, plan, state: Path, chunk: int, n_devices, progress: bool = True, share: bool = True,
                   bar: bool | None = None) -> tuple[RunTiming, None]:
        return run_chunks(plan, state, chunk, n_devices, progress, share, bar), None


def rows_per_device(plan) -> int:
    """Rows of every device's compiled program: an eighth of the largest job (DEVICE_BLOCKS),
    rounded up to a multiple of MIN_ROWS_PER_DEVICE, at least EFFICIENT_ROWS and at most
    DEVICE_ROWS (and never more than the largest job rounded up). A job then spans several
    calls, each giving every device a share, so that a job smaller than DEVICE_ROWS times the
    device count still keeps every device busy (a program as large as the job would give the
    other devices only padding). It depends on the plan only, so each rollout sits at the same
    place of the same per-device program whatever the device count and the chunk size: XLA
    vectorises a batch over SIMD lanes with a remainder loop, whose transcendental functions
    round differently, so the place decides the last bit (and batches of fewer than 4 rows
    compile differently again)."""
    largest = max(job.size for job in plan.jobs)
    whole = MIN_ROWS_PER_DEVICE * math.ceil(largest / MIN_ROWS_PER_DEVICE)
    block = MIN_ROWS_PER_DEVICE * math.ceil(largest / (MIN_ROWS_PER_DEVICE * DEVICE_BLOCKS))
    return min(DEVICE_ROWS, whole, max(EFFICIENT_ROWS, block))


def chunk_size_for(plan, requested: int) -> int:
    """Rollouts per persisted chunk: the requested size, capped at the largest job and rounded up
    to a multiple of :func:`rows_per_device`; the device count plays no part, so a run resumes
    on another device count with the same chunks."""
    rows = rows_per_device(plan)
    wanted = min(requested, max(job.size for job in plan.jobs))
    return rows * math.ceil(wanted / rows)


def call_rows(plan, mesh) -> int:
    """Rows of one call of a compiled program: rows_per_device on each device of the mesh."""
    return rows_per_device(plan) * (mesh.size if mesh is not None else 1)


def shareable(a, b) -> bool:
    """True when jobs a and b can run on one compiled program: continuous-loop laws that a switch
    can join (see tabjax.model.controllers.switch), the same loop structure otherwise, the same swept
    leaves (none of them a gain) and the same parameters except the gains."""
    if a.cfg.loop != "continuous" or b.cfg.loop != "continuous" or a.controller == b.controller:
        return False
    if dataclasses.replace(a.cfg, controller=b.cfg.controller) != b.cfg:
        return False
    paths = [leaf for leaf, _ in a.assignments]
    if paths != [leaf for leaf, _ in b.assignments] or any(p == "gains" or p.startswith("gains.") for p in paths):
        return False
    try:
        switch.build(f"{a.controller}{switch.SEPARATOR}{b.controller}")
    except ValueError:
        return False
    rest_a, rest_b = (jax.tree_util.tree_flatten(j.params._replace(gains=None)) for j in (a, b))
    return rest_a[1] == rest_b[1] and all(
        np.asarray(x).dtype == np.asarray(y).dtype and np.array_equal(x, y) for x, y in zip(rest_a[0], rest_b[0]))


def programs(plan, share: bool = True) -> list[list]:
    """The sweep's compiled programs, as lists of the jobs each serves (in plan order): jobs that
    are :func:`shareable` with every other job of a group share one program whose law is a leaf,
    which compiles once instead of once per law (monte_carlo: the three comparators). Groups
    depend on the plan only, never on the chunk size, the devices or a resumed run's missing
    chunks, so that every rollout always runs under the same program."""
    groups: list[list] = []
    for job in plan.jobs:
        home = next((g for g in groups if share and all(shareable(other, job) for other in g)), None)
        if home is None:
            groups.append([job])
        else:
            home.append(job)
    return groups


def _controller_name(group) -> str:
    """The controller of a program: its job's, or the switch between its jobs' laws."""
    return switch.SEPARATOR.join(job.controller for job in group)


def program_label(group) -> str:
    """part/controller of a program, e.g. ``all/pid|smpi|lqr``, with the friction family of a
    split plan's unit, e.g. ``all/afsmc[lugre]``."""
    family = group[0].cfg.friction_family
    return f"{group[0].part or 'all'}/{_controller_name(group)}" + (f"[{family}]" if family else "")


def _program_gains(group, job):
    """The gains ``job`` passes to its group's program when laws share one (None otherwise): NumPy
    leaves of fixed dtypes, with the law's index, so that every job of the group calls it with
    the same argument types (see tabjax.model.controllers.switch)."""
    if len(group) == 1:
        return ()
    gains = switch.gains(_controller_name(group), job.controller, job.params.gains)
    return jax.tree_util.tree_map(lambda x: np.asarray(x, np.int32 if isinstance(x, (int, np.integer)) else np.float64),
                                  gains)


def _program_cfg(group):
    job = group[0]
    return job.cfg if len(group) == 1 else dataclasses.replace(job.cfg, controller=_controller_name(group))


def _chunk_values(job, lo: int, hi: int, chunk: int):
    """The swept leaves' values of rollouts lo..hi, padded to ``chunk`` by repeating the last; a
    job without swept leaves (a sweep without axes) gets one placeholder column, which the
    program's rows then count (its per-row function sets only the leaves it has paths for)."""
    idx = np.arange(lo, lo + chunk)
    idx = np.minimum(idx, hi - 1)
    if not job.assignments:
        return (np.zeros(chunk, np.int32),)
    return tuple(jax.tree_util.tree_map(lambda a: np.asarray(a)[idx], values) for _, values in job.assignments)


def device_mesh(n_devices: int):
    try:
        return batch.mesh_of(n_devices)
    except ValueError as exc:
        raise cli.UsageError(f"--devices: {exc}") from None


def chunk_path(state: Path, job_index: int, chunk_index: int) -> Path:
    return state / f"job{job_index:03d}_chunk{chunk_index:05d}.npz"


def _chunks(plan, chunk: int):
    """Every (job, chunk index, lo, hi) in a fixed global order."""
    for job in plan.jobs:
        for c in range(math.ceil(job.size / chunk)):
            yield job, c, c * chunk, min(job.size, (c + 1) * chunk)


def prepare_state(plan, out_dir: Path, chunk: int, fresh: bool) -> Path:
    """The chunk directory of this run: reused when an interrupted run of the same definition
    and chunk size left it; refused (UsageError) when the definition changed, unless fresh; a
    state.json that is not whole is discarded with its chunks (the run says so)."""
    state = out_dir / STATE_DIR
    marker = state / run_state.STATE_FILE
    if fresh and state.exists():
        shutil.rmtree(state)
    if marker.exists():
        previous = run_state.read_state(marker)
        if previous is None:
            text.say(f"{marker}: corrupt (checksum mismatch or unreadable); discarding its chunks")
            shutil.rmtree(state)
        else:
            _check_state(plan, out_dir, previous, chunk)
            return state
    state.mkdir(parents=True, exist_ok=True)
    run_state.write_state(marker, {"name": plan.name, "digest": plan.digest, "chunk_size": chunk, "layout": layout(plan)})
    return state


def _check_state(plan, out_dir: Path, previous: dict, chunk: int) -> None:
    if previous.get("digest") != plan.digest:
        raise cli.UsageError(f"{out_dir}: holds chunks of a different definition of {plan.name!r} "
                             f"(hash {previous.get('digest')} vs {plan.digest}); rerun with --fresh to discard them")
    if previous.get("layout") != layout(plan):
        raise cli.UsageError(f"{out_dir}: holds chunks of another split of {plan.name!r} into programs (an earlier "
                             f"tabjax, or a run with another split); rerun with --fresh to discard them")
    if previous.get("chunk_size") != chunk:
        raise cli.UsageError(f"{out_dir}: the interrupted run used --chunk-size {previous.get('chunk_size')}; "
                             f"resume with that size or rerun with --fresh")


def _finished(plan, state: Path, job, c: int, lo: int, hi: int) -> bool:
    """True when the chunk's file is whole; a corrupt one is removed (and the run says so)."""
    path = chunk_path(state, job.index, c)
    if not path.exists():
        return False
    data, why = run_state.read_chunk(path, hi - lo, keys=("status",))
    if data is None:
        text.say(f"{path.name}: {why}; recomputing it")
        path.unlink(missing_ok=True)
        return False
    return True


def compile_jobs(plan, mesh, indices=None, progress: bool = False, share: bool = True, bar: bool = False):
    """Compile the programs (see :func:`programs`) that serve the jobs in ``indices`` (default:
    all) for chunks of ``chunk`` rows, concurrently: XLA compiles one program on one thread and
    releases the GIL, so the programs compile side by side on the cores, and each compiles while
    the next is traced and lowered (on this thread). Returns ({job index: callable(values) ->
    (metrics, status)}, {"per_program_s": {label: s}, "wall_s", "programs": [label, ...]}).
    ``bar``: a progress bar over the programs while they compile (then the one line)."""

    groups = [g for g in programs(plan, share) if indices is None or any(job.index in indices for job in g)]
    start = time.perf_counter()

    def build(group, low):
        t = time.perf_counter()
        return group, low.compile(), time.perf_counter() - t

    compiled, per_program = {}, {}
    workers = max(1, min(len(groups), os.cpu_count() or 1))
    shown = report_progress.Progress(len(groups), unit="program", desc=f"{plan.name}: compiling",
                                     enabled=bar and bool(groups), leave=False)
    with concurrent.futures.ThreadPoolExecutor(max_workers=workers) as pool, shown:
        futures = []
        devices = list(mesh.devices.flat) if mesh is not None else jax.local_devices()[:1]
        for group in groups:  # each program compiles while the next one is traced and lowered
            job = group[0]
            rows = rows_per_device(plan)
            values = _chunk_values(job, 0, min(job.size, rows), rows)
            run = batch.program(_program_cfg(group), tuple(leaf for leaf, _ in job.assignments),
                                fixed=job.params, shared_field="gains" if len(group) > 1 else None)
            # the one-device program, compiled for each device (the same HLO, so the same code):
            # a row runs the same arithmetic whatever the device count, which a program sharded
            # over the devices does not guarantee (XLA simplifies it differently)
            lows = batch.lower_on_devices(run, _program_gains(group, job), values, devices)
            futures.append([pool.submit(build, group, low) for low in lows])
        for per_device in futures:
            built = [f.result() for f in per_device]
            group = built[0][0]
            for job in group:
                compiled[job.index] = batch.bound_on_devices([exe for _, exe, _ in built], _program_gains(group, job),
                                                             devices)
            per_program[program_label(group)] = max(seconds for _, _, seconds in built)
            shown.update(1)
    wall = time.perf_counter() - start
    if progress and groups:
        print(f"{plan.name}: compiled {len(groups)} program(s) for {sum(len(g) for g in groups)} job(s) in {wall:.1f} s "
              f"on {workers} thread(s)", file=sys.stderr, flush=True)
    return compiled, {"per_program_s": per_program, "wall_s": wall, "programs": list(per_program)}


def job_name(job, family: bool = False) -> str:
    """A job's name: part/controller (controller without parts), with ``family`` the friction
    family of a split plan's unit, e.g. ``afsmc[lugre]``."""
    name = f"{job.part + '/' if job.part else ''}{job.controller}"
    return name + (f"[{job.cfg.friction_family}]" if family and job.cfg.friction_family else "")


def chunk_label(job) -> str:
    """A job's name in progress lines: part/controller[family]."""
    return job_name(job, family=True)


def compute_chunk(run, job, lo: int, hi: int, rows: int, shown=None, label: str = "", where: str = "") -> dict:
    """Rows lo..hi of ``job`` by ``run`` (a compiled program of :func:`compile_jobs`): one call
    per ``rows`` rows (the per-device program's rows on each device), the last padded; returns
    its metrics and status (columns -> arrays of hi - lo rows). ``shown``: a progress bar told
    of each call (``label``: the program, ``where``: the chunk's words)."""
    values = _chunk_values(job, lo, hi, rows * math.ceil((hi - lo) / rows))
    pieces, calls = [], math.ceil((hi - lo) / rows)
    for first in range(0, hi - lo, rows):
        piece = tuple(jax.tree_util.tree_map(lambda a: a[first:first + rows], v) for v in values)
        if shown is not None:
            call = f" call {first // rows + 1}/{calls}" if calls > 1 else ""
            shown.begin(rows * job.cfg.n_steps, label, f"{where}{call}")
        pieces.append(run(piece))
        if shown is not None:
            if shown.on:
                jax.block_until_ready(pieces[-1])
            shown.end(min(rows, hi - lo - first))
    out = {name: np.concatenate([np.asarray(m[name]) for m, _ in pieces])[: hi - lo] for name in pieces[0][0]}
    out["status"] = np.concatenate([np.asarray(st) for _, st in pieces])[: hi - lo]
    return out


@dataclasses.dataclass
class RunTiming:
    """What a run's executor measured: compile time per program [s] and the wall time the
    compilation took, the run time [s] of the chunks it computed, the rollouts and rollout-steps
    in them, chunks computed and reused, and per program {rollouts, rollout_steps, run_s}."""

    compile_s: dict = dataclasses.field(default_factory=dict)
    compile_wall_s: float = 0.0
    run_s: float = 0.0
    rollouts: int = 0
    rollout_steps: int = 0
    chunks_run: int = 0
    chunks_reused: int = 0
    per_program: dict = dataclasses.field(default_factory=dict)

    def count(self, program: str, job, rows: int, seconds: float) -> None:
        """Add one computed chunk of ``rows`` rollouts of ``job`` (program ``program``)."""
        self.rollouts += rows
        self.rollout_steps += rows * job.cfg.n_steps
        self.chunks_run += 1
        counted = self.per_program.setdefault(program, {"rollouts": 0, "rollout_steps": 0, "run_s": 0.0})
        counted["rollouts"] += rows
        counted["rollout_steps"] += rows * job.cfg.n_steps
        counted["run_s"] += seconds


def chunk_line(n_done: int, n_todo: int, plan, job, lo: int, hi: int, elapsed: float, fails: int, where: str = "") -> str:
    """The line a chunk prints when no progress bar is drawn."""
    return (f"[{n_done}/{n_todo}] {plan.name} {chunk_label(job)} rollouts {lo}-{hi - 1} of {job.size}{where}: "
            f"{elapsed:.1f} s, {(hi - lo) / elapsed:.0f} rollouts/s, "
            f"{(hi - lo) * job.cfg.n_steps / elapsed:.3g} rollout-steps/s" + (f", {fails} failed" if fails else ""))


def missing_chunks(plan, state: Path, chunk: int) -> tuple[list, int]:
    """([(job, chunk index, lo, hi), ...] not yet whole in ``state``, number of chunks reused)."""
    every = list(_chunks(plan, chunk))
    todo = [(job, c, lo, hi) for job, c, lo, hi in every if not _finished(plan, state, job, c, lo, hi)]
    return todo, len(every) - len(todo)


def run_chunks(plan, state: Path, chunk: int, n_devices: int, progress: bool = True, share: bool = True,
               bar: bool | None = None) -> RunTiming:
    """Compute the missing chunks on this process; returns what it measured.
    With ``progress``, a progress bar (``bar``: tabjax._util.progress.enabled) counts the rollouts
    after every compiled call; without a bar, one line per chunk."""
    mesh = device_mesh(n_devices) if n_devices > 1 else None
    timing = RunTiming()
    label_of = {job.index: program_label(g) for g in programs(plan, share) for job in g}
    todo, timing.chunks_reused = missing_chunks(plan, state, chunk)
    on = progress and bool(todo) and report_progress.enabled(bar)
    compiled, compile_timing = compile_jobs(plan, mesh, {job.index for job, *_ in todo}, progress, share, on)
    rows = call_rows(plan, mesh)
    timing.compile_s, timing.compile_wall_s = compile_timing["per_program_s"], compile_timing["wall_s"]
    total = plan.total
    missing = sum(hi - lo for _, _, lo, hi in todo)
    with report_progress.Progress(total, desc=plan.name, enabled=on, initial=total - missing) as shown:
        failed = 0
        for n_done, (job, c, lo, hi) in enumerate(todo, start=1):
            start = time.perf_counter()
            out = compute_chunk(compiled[job.index], job, lo, hi, rows, shown, label_of[job.index],
                                f"{chunk_label(job)} chunk {n_done}/{len(todo)}")
            elapsed = time.perf_counter() - start
            run_state.write_chunk(chunk_path(state, job.index, c), out)
            timing.run_s += elapsed
            timing.count(label_of[job.index], job, hi - lo, elapsed)
            fails = int(np.count_nonzero(out["status"]))
            failed += fails
            if shown.on:
                shown.set_postfix_str(f"{failed} failed" if failed else "")
            elif progress:
                print(chunk_line(n_done, len(todo), plan, job, lo, hi, elapsed, fails), file=sys.stderr, flush=True)
    return timing


def collect(plan, state: Path, chunk: int, executed=None) -> dict:
    """All rows of the sweep from the chunk files: columns -> arrays (in plan order). With
    ``executed`` (the :func:`tabjax.studies.sweep.split_plan` that ran), each job's rows are gathered from its units."""
    executed = executed or plan
    per_unit = []
    for job in executed.jobs:
        pieces = []
        for c in range(math.ceil(job.size / chunk)):
            path = chunk_path(state, job.index, c)
            data, why = run_state.read_chunk(path, min(chunk, job.size - c * chunk), keys=("status",))
            if data is None:
                raise cli.UsageError(f"{path}: {why}; rerun to recompute it")
            pieces.append(data)
        per_unit.append({key: np.concatenate([p[key] for p in pieces]) for key in pieces[0]})
    per_job = []
    for job in plan.jobs:
        units = [(u, data) for u, data in zip(executed.jobs, per_unit) if source_of(u)[0] == job.index]
        if len(units) == 1 and source_of(units[0][0])[1] is None:
            per_job.append(units[0][1])
            continue
        merged = {key: np.empty((job.size,), units[0][1][key].dtype) for key in units[0][1]}
        for unit, data in units:
            for key, values in data.items():
                merged[key][source_of(unit)[1]] = values
        per_job.append(merged)
    return sweep_tables.columns(plan, per_job)


def program_rates(plan, timing: RunTiming, share: bool = True) -> list:
    """Per compiled program of this run: its label, the rollouts and rollout-steps it computed
    (this run's chunks, not reused ones), its run time and its rate."""
    out = []
    for group in programs(plan, share):
        label = program_label(group)
        done = timing.per_program.get(label, {"rollouts": 0, "rollout_steps": 0, "run_s": 0.0})
        out.append({"program": label, "jobs": [job_name(j) for j in group],
                    "rollouts": sum(j.size for j in group), "rollouts_run": done["rollouts"], "run_s": done["run_s"],
                    "compile_s": timing.compile_s.get(label),
                    "rollout_steps_per_s": done["rollout_steps"] / done["run_s"] if done["run_s"] else None})
    return out
