"""The bench's problem and timing harness, shared by the throughput run (:mod:`tabjax.bench._run`)
and the profile (:mod:`tabjax.bench._profile`): the sweeps' converged settings per controller, the
step experiment over an exact number of samples, the program a sweep runs over friction
amplitudes, the NumPy loop over the same rows, compile-and-time, and what XLA says a compiled
program costs.
"""
from __future__ import annotations

import dataclasses
import math
import time
import tracemalloc

import jax
import numpy as np

import tabjax
from tabjax.bench import _numpy_loop as numpy_loop
from tabjax.sim import _batch as batch, _channel_presets as channel_presets
from tabjax.sim._loop import startup_duration

SETTINGS = {  # the sweeps' converged settings (sweeps/friction_grid.toml)
    "afsmc": dict(control_period_s=2e-5, plant_step_s=2e-5),
    "pid": dict(control_period_s=2e-4, plant_step_s=2e-4, startup_steps=400, startup_growth=1.01),
    "smpi": dict(control_period_s=2e-4, plant_step_s=2e-4, startup_steps=400, startup_growth=1.01),
    "lqr": dict(control_period_s=2e-4, plant_step_s=2e-4, startup_steps=400, startup_growth=1.01),
}
NUMPY_DTYPES = {"float32": np.float32, "float64": np.float64}


def settings_of(controller: str, dtype: str):
    base = tabjax.PAPER_SETTINGS[controller]
    return dataclasses.replace(base, dtype=dtype, **SETTINGS[controller])


def problem(controller: str, dtype: str, steps: int, channel=None):
    """The step experiment over exactly ``steps`` samples (tf = steps T, after any graded start),
    through the input ``channel`` (tabjax.build's argument; its control rate is not applied: the
    settings are the sweeps')."""

    settings = settings_of(controller, dtype)
    T, K = settings.control_period_s, settings.startup_steps
    tf = float(startup_duration(K, settings.startup_growth, T)) + (steps - K) * T if K and steps > K else steps * T
    if channel is not None:
        channel = dataclasses.replace(channel_presets.resolve(channel), control_period_s=None)
    cfg, params = tabjax.build("tracking_step", controller, settings, final_time_s=tf, channel=channel)
    return dataclasses.replace(cfg, n_steps=steps), params


def amplitudes(batch: int):
    return np.linspace(0.0, 3.0, batch)


def memory_mb(compiled) -> float | None:
    m = compiled.memory_analysis()
    if m is None:
        return None
    return (m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes) / 1e6


def flops(compiled) -> tuple[float | None, float | None]:
    try:
        cost = compiled.cost_analysis()
        if isinstance(cost, list):
            cost = cost[0]
        return float(cost.get("flops", float("nan"))), float(cost.get("transcendentals", float("nan")))
    except Exception:  # noqa: BLE001 - cost analysis is optional per backend
        return None, None


def engine_batch(cfg, params, block_rows=None):
    """The program the benchmark times, built as a sweep builds its jobs' programs
    (tabjax.sim._batch.program: the base folded in, vmapped and blocked; a sweep compiles it for
    each device, tabjax.sim._batch.on_devices): ``run((), (amplitudes,))`` -> (metrics, status)
    over friction amplitudes. Every
    metric and the status are returned, what the NumPy loop computes (a program that returned
    one metric would let XLA drop the others' accumulation)."""
    return batch.program(cfg, ("friction.amplitude",), batch.metrics_and_status, fixed=params,
                         block_rows=block_rows)


def compile_and_time(program, args: tuple, repeats: int):
    """(compiled program, compile time [s], best wall time [s] of ``repeats`` calls after a warm one)."""
    t0 = time.perf_counter()
    compiled = program.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    return compiled, compile_s, best_time(lambda: compiled(*args), repeats)


def best_time(call, repeats: int) -> float:
    """The best wall time [s] of ``repeats`` calls of ``call`` after a warm one."""
    jax.block_until_ready(call())
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(call())
        best = min(best, time.perf_counter() - t)
    return best


def run_numpy(controller: str, dtype: str, batch: int, steps: int):
    """One run of the NumPy loop (the same algorithm) over the bench's rows: (metrics, status)."""
    settings = SETTINGS[controller]
    if controller == "afsmc":
        return numpy_loop.afsmc(amplitudes(batch), settings["control_period_s"], steps, NUMPY_DTYPES[dtype])
    return numpy_loop.continuous(controller, amplitudes(batch), settings["control_period_s"], steps,
                                 settings["startup_steps"], settings["startup_growth"], NUMPY_DTYPES[dtype])


def numpy_peak_memory_mb(controller: str, dtype: str, batch: int, steps: int) -> float:
    """Peak memory [MB] the NumPy loop allocates in one run, from ``tracemalloc`` (NumPy reports
    its arrays' buffers to it). Never timed: tracing every temporary slows the loop."""
    tracemalloc.start()
    try:
        run_numpy(controller, dtype, batch, steps)
        return tracemalloc.get_traced_memory()[1] / 1e6
    finally:
        tracemalloc.stop()
