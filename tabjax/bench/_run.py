"""``python -m tabjax.bench``: throughput of the rollout engine against its baselines, in one run.

Measures rollout-steps per second of the proposed controller's loop (and each comparator's)
over batch sizes and two horizons, float32 and float64, on one and on all local devices, against
three baselines over the same rows (docs/performance.md, "Baselines"): the NumPy implementation
of the same loop vectorised over the batch (tabjax/bench/_numpy_loop.py), timed uninstrumented in
float32 and float64, the ratio taken to its faster dtype; plain ``jax.jit(jax.vmap(rollout))`` of
the same step; and, for the comparators, diffrax's implicit adaptive solver on the same closed
loop (tabjax/bench/_baselines.py; the ``bench`` extra, skipped without it). Also: peak memory of
each compiled program (and of the NumPy loop, in a separate traced run); the cost of each
input-channel stage against the loop without it; the cost of the tuning objective's
value and gradient relative to its value alone; compile times of every shipped sweep; and an
estimate of the machine's arithmetic limit for this loop with the fraction of it reached.
Writes results/bench/bench.json (or --out DIR) and prints a table.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np

import tabjax
from tabjax import cli
from tabjax.report import _bench_report as bench_report
from tabjax._util import files
from tabjax._util import progress as report_progress
from tabjax.bench import _baselines as baselines, _harness as harness
from tabjax.bench._mixture import mixture_split
from tabjax.definitions import _sweep as sweepdef
from tabjax.sim import _batch as batch, _channel_presets as channel_presets
from tabjax.sim._batch import default_block_rows
from tabjax.studies import tune
from tabjax.studies import _chunks as chunks
from tabjax.bench import _profile as profile

DEFAULT_OUT = Path("results") / "bench"


def default_out(platform_name: str) -> Path:
    """Where the records go without --out: results/bench on the CPU, results/bench-<platform>
    (results/bench-gpu) elsewhere, so that a GPU's run never replaces the CPU's; the card is
    named in the records' ``machine.device_kind``."""
    return DEFAULT_OUT if platform_name == "cpu" else DEFAULT_OUT.with_name(f"bench-{platform_name}")


FULL = {"afsmc_batches": [1, 16, 256, 1024, 4096, 16384, 65536], "comparator_batches": [1, 1024, 16384],
        "steps": [1000, 4000], "numpy_steps": 100, "numpy_max_batch": 65536, "repeats": 3,
        "diffrax_controllers": ["pid", "smpi", "lqr"], "one_device": True, "short_horizon": None}
# --quick: the same measurements, fewer of them, on all devices only (no one-device records), and
# the shorter horizon only for the configuration whose memory it compares with the longer one
QUICK = {"afsmc_batches": [1, 64, 1024], "comparator_batches": [256], "steps": [200, 800], "numpy_steps": 50,
         "numpy_max_batch": 1024, "repeats": 1, "diffrax_controllers": ["pid"], "one_device": False,
         "short_horizon": [("afsmc", "float32", 64)]}
def measure_tabjax(controller: str, dtype: str, batch_size: int, steps: int, devices: int, repeats: int,
                   channel=None) -> dict:
    """Compile and time engine_batch over ``batch_size`` friction amplitudes."""
    cfg, params = harness.problem(controller, dtype, steps, channel)
    amps = harness.amplitudes(batch_size)
    if devices > 1 and batch_size % devices == 0:   # as a sweep runs it: the one-device program on each device
        t0 = time.perf_counter()
        run, per_device = batch.on_devices(harness.engine_batch(cfg, params), (), (amps,), jax.local_devices()[:devices])
        compile_s = time.perf_counter() - t0
        best = harness.best_time(lambda: run((amps,)), repeats)
        compiled = per_device[0]
    else:
        devices = 1
        compiled, compile_s, best = harness.compile_and_time(harness.engine_batch(cfg, params), ((), (amps,)), repeats)
    flops, transcendentals = harness.flops(compiled)
    return {"engine": "tabjax", "controller": controller, "dtype": dtype, "batch": batch_size, "steps": steps,
            "devices": devices, "block_rows": default_block_rows(), "rollout_steps_per_s": batch_size * steps / best, "compile_s": compile_s,
            "peak_memory_mb": harness.memory_mb(compiled), "wall_s": best, "program_flops": flops,
            "program_transcendentals": transcendentals}


def measure_numpy(controller: str, dtype: str, batch: int, steps: int, repeats: int = 1) -> dict:
    """Time the NumPy loop uninstrumented (best of ``repeats`` runs after a warm one), then
    measure its peak memory in a separate, untimed run (:func:`numpy_peak_memory_mb`)."""
    harness.run_numpy(controller, dtype, batch, steps)
    wall = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        harness.run_numpy(controller, dtype, batch, steps)
        wall = min(wall, time.perf_counter() - t)
    return {"engine": "numpy", "controller": controller, "dtype": dtype, "batch": batch, "steps": steps,
            "devices": 1, "rollout_steps_per_s": batch * steps / wall, "compile_s": 0.0,
            "peak_memory_mb": harness.numpy_peak_memory_mb(controller, dtype, batch, steps),
            "memory_source": "tracemalloc, separate untimed run", "wall_s": wall, "timed_runs": repeats}


def measure_vmap_scan(controller: str, dtype: str, batch_size: int, steps: int, repeats: int) -> dict:
    """Compile and time plain ``jit(vmap(rollout))`` (baselines.vmap_scan_program) over the same
    rows as engine_batch, on the default device."""
    cfg, params = harness.problem(controller, dtype, steps)
    compiled, compile_s, best = harness.compile_and_time(baselines.vmap_scan_program(cfg, params),
                                                  (harness.amplitudes(batch_size),), repeats)
    return {"engine": "vmap_scan", "controller": controller, "dtype": dtype, "batch": batch_size, "steps": steps,
            "devices": 1, "rollout_steps_per_s": batch_size * steps / best, "compile_s": compile_s,
            "peak_memory_mb": harness.memory_mb(compiled), "wall_s": best}


def diffrax_setup() -> dict:
    """The diffrax baseline's settings, or {"skipped": reason} when diffrax is not installed."""
    try:
        import diffrax
    except ImportError as exc:
        return {"skipped": f"{exc.name or 'diffrax'} is not installed: pip install -e \".[bench]\""}
    return {"version": diffrax.__version__, "solver": baselines.SOLVER, "rtol": baselines.DIFFRAX_RTOL,
            "atol": baselines.DIFFRAX_ATOL, "dtype": baselines.DIFFRAX_DTYPE, "max_steps": baselines.DIFFRAX_MAX_STEPS,
            "step_size_controller": "PIDController", "saved": "final state (SaveAt(t1=True))"}


def measure_diffrax(controller: str, batch_size: int, steps: int, repeats: int) -> dict:
    """Compile and time the comparator's closed loop solved by diffrax (baselines.diffrax_program)
    over the same rows, to the time tabjax's ``steps`` samples cover. Its rate is in equivalent
    rollout-steps per second: tabjax's step count times the rows over the time; diffrax's own
    step counts are in the record."""
    dtype = baselines.DIFFRAX_DTYPE
    cfg, params = harness.problem(controller, dtype, steps)
    amps = harness.amplitudes(batch_size)
    compiled, compile_s, best = harness.compile_and_time(baselines.diffrax_program(cfg, params), (amps,), repeats)
    _, stats = compiled(amps)
    accepted = np.asarray(stats["accepted_steps"])
    return {"engine": "diffrax", "controller": controller, "dtype": dtype, "batch": batch_size, "steps": steps,
            "devices": 1, "rollout_steps_per_s": batch_size * steps / best, "compile_s": compile_s,
            "peak_memory_mb": harness.memory_mb(compiled), "wall_s": best, "solver": baselines.SOLVER,
            "rtol": baselines.DIFFRAX_RTOL, "atol": baselines.DIFFRAX_ATOL, "t1_s": baselines.covered_time(cfg, params),
            "accepted_steps_mean": float(accepted.mean()), "accepted_steps_max": int(accepted.max()),
            "rejected_steps_max": int(np.asarray(stats["rejected_steps"]).max()),
            "successful": bool(np.all(np.asarray(stats["successful"])))}


CHANNEL_CASES = {  # what each stage costs: the hardware preset's values, stage by stage and all on
    "off": None,
    "delay": channel_presets.ChannelPreset("delay", "", (), channel_presets.HARDWARE.params, delay_steps=1),
    "actuator": ("actuator",),
    "capstan": ("capstan",),
    "play": ("play",),
    "bouc_wen": ("bouc_wen",),
    "sensing": channel_presets.ChannelPreset("sensing", "", ("sensing",), channel_presets.HARDWARE.params),
    "hardware": "hardware",
}


def channel_cost(quick: bool, progress: bool = True) -> list:
    """Throughput of the proposed controller's loop (float32) and of SMPI's (continuous, ROS2)
    through each input-channel stage alone and through the hardware preset's channel, against
    the same loop with every stage off, in this run (the ratio is the stage's cost)."""
    batch_size, steps = (64, 200) if quick else (1024, 1000)
    out = []
    for ctrl in ("afsmc",) if quick else ("afsmc", "smpi"):
        base = None
        for name, spec in CHANNEL_CASES.items():
            if quick and name not in ("off", "hardware"):
                continue
            if ctrl != "afsmc" and name not in ("off", "actuator", "play", "hardware"):
                continue
            r = measure_tabjax(ctrl, "float32", batch_size, steps, 1, 1 if quick else 3, channel=spec)
            base = r["rollout_steps_per_s"] if name == "off" else base
            out.append({"controller": ctrl, "channel": name, "batch": batch_size, "steps": steps,
                        "rollout_steps_per_s": r["rollout_steps_per_s"], "compile_s": r["compile_s"],
                        "relative_to_off": r["rollout_steps_per_s"] / base})
            if progress:
                print(f"channel {ctrl} {name}: {r['rollout_steps_per_s']:.3g} rollout-steps/s "
                      f"({out[-1]['relative_to_off']:.2f} x off)", file=sys.stderr, flush=True)
    return out


def gradient_cost(quick: bool) -> dict:
    """Time of value-and-gradient of the tuning objective (tune_afsmc) as the tuner computes it
    (its automatic gradient mode: forward mode for its 5 gains), and in reverse mode (jax.checkpoint
    every ~sqrt(n) steps), each over the forward pass alone (the plain metric-only scan)."""
    overrides = [("base.final_time_s", 1.0 if quick else 2.0)]
    problem = tune.resolve("afsmc", quick=quick, overrides=overrides)
    reverse = tune.resolve("afsmc", quick=quick, overrides=overrides + [("optimizer.gradient", "reverse")])
    plain = dataclasses.replace(problem, cfg=dataclasses.replace(problem.cfg, checkpoint_every=0))
    theta = tune.initial_theta(problem)
    programs = {
        "forward_s": jax.jit(lambda th: tune.make_loss(plain)(th)[0]).lower(theta).compile(),
        "value_and_grad_s": jax.jit(tune.value_and_grad(problem)).lower(theta).compile(),
        "reverse_value_and_grad_s": jax.jit(tune.value_and_grad(reverse)).lower(theta).compile(),
    }
    times = {}
    for name, fn in programs.items():
        jax.block_until_ready(fn(theta))
        best = math.inf
        for _ in range(2 if quick else 3):
            t = time.perf_counter()
            jax.block_until_ready(fn(theta))
            best = min(best, time.perf_counter() - t)
        times[name] = best
    return {**times, "ratio": times["value_and_grad_s"] / times["forward_s"],
            "ratio_reverse": times["reverse_value_and_grad_s"] / times["forward_s"],
            "gradient_mode": problem.optimizer["gradient"], "tuned_scalars": problem.optimizer["tuned_scalars"],
            "train_count": len(next(iter(problem.train_coords.values()))), "steps": problem.cfg.n_steps,
            "reverse_checkpoint_every": reverse.cfg.checkpoint_every,
            "peak_memory_mb_gradient": harness.memory_mb(programs["value_and_grad_s"]),
            "peak_memory_mb_reverse": harness.memory_mb(programs["reverse_value_and_grad_s"]),
            "peak_memory_mb_forward": harness.memory_mb(programs["forward_s"])}


def sweep_compile_times(quick: bool) -> dict:
    """Compile time of every shipped sweep as ``python -m tabjax.sweep`` compiles it (every job's
    program at a real run's chunk shape, concurrently: chunks.compile_jobs), each in a fresh
    Python process as a user's run starts (in this process, after the benchmark's hundred other
    programs, the same compilations take up to 30 % longer): the wall time, and the sum of the
    per-program times (what one thread would take); --quick measures the main job's sweep only."""
    out = {}
    for name in (["friction_grid"] if quick else sweepdef.shipped()):
        code = ("import json; from tabjax.cli import configure_process; configure_process(); "  # as a command starts
                f"from tabjax.bench import _run as run; print(json.dumps(run.compile_sweep({name!r}, {quick!r})))")
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"compiling sweep {name} in a fresh process failed:\n{proc.stderr[-2000:]}")
        out[name] = json.loads(proc.stdout.strip().splitlines()[-1])
    return out


def compile_sweep(name: str, quick: bool) -> dict:
    """Compile the programs of one shipped sweep as ``python -m tabjax.sweep`` does (see
    :func:`sweep_compile_times`)."""
    plan = sweepdef.resolve(name, quick=quick)
    devices = len(jax.local_devices())
    mesh = batch.mesh_of(devices) if devices > 1 else None
    _, timing = chunks.compile_jobs(plan, mesh)
    return {"compile_s": timing["wall_s"], "sum_per_program_s": sum(timing["per_program_s"].values()),
            "per_program_s": timing["per_program_s"], "jobs": len(plan.jobs), "programs": len(timing["programs"])}


XLA_VECTOR_LANES_FLOAT32 = 8   # float32 lanes of the 256-bit vectors XLA's CPU backend emits


def machine_peak() -> dict:
    """Peak arithmetic rate of this machine from what it reports: CPU cores x clock x SIMD lanes
    x 2 (FMA) x 2 (FMA ports); a table for known GPUs."""
    device = jax.devices()[0]
    info = {"platform": device.platform, "device_kind": device.device_kind}
    if device.platform == "cpu":
        flags, mhz, model = set(), None, platform.processor()
        try:
            text = Path("/proc/cpuinfo").read_text()
            for line in text.splitlines():
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                elif line.startswith("cpu MHz") and mhz is None:
                    mhz = float(line.split(":", 1)[1])
                elif line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
        except OSError:
            pass
        lanes32 = 16 if "avx512f" in flags else 8 if "avx2" in flags else 4
        fma = 2 if "fma" in flags or "avx512f" in flags else 1
        cores = os.cpu_count() or 1
        ghz = (mhz or 2000.0) / 1000.0
        peak32 = cores * ghz * lanes32 * fma * 2
        # XLA's CPU backend emits 256-bit vectors (its preferred width) even where the cores have
        # 512-bit registers, so its code can reach at most the peak of 8 float32 lanes
        xla_lanes32 = min(lanes32, XLA_VECTOR_LANES_FLOAT32)
        xla_peak32 = peak32 * xla_lanes32 / lanes32
        info.update({"model": model, "cores": cores, "ghz": ghz, "simd_lanes_float32": lanes32,
                     "peak_gflops_float32": peak32, "peak_gflops_float64": peak32 / 2,
                     "xla_vector_lanes_float32": xla_lanes32,
                     "xla_vector_peak_gflops_float32": xla_peak32, "xla_vector_peak_gflops_float64": xla_peak32 / 2,
                     "assumption": "2 FMA ports per core, every lane busy"})
    else:
        table = {"H100": (67e3, 34e3), "H200": (67e3, 34e3), "A100": (19.5e3, 9.7e3)}
        for key, (f32, f64) in table.items():
            if key in device.device_kind:
                info.update({"peak_gflops_float32": f32, "peak_gflops_float64": f64, "assumption": "vendor non-tensor peak"})
    return info


def arithmetic_fraction(records: list, peak: dict) -> dict:
    """Flops per rollout-step from the compiled program (XLA counts a while loop's body once;
    a program sharded over d devices is costed per device, for batch / d rows), times the best
    measured rate, over the peak."""
    out = {}
    for r in records:
        if r["engine"] != "tabjax" or not r.get("program_flops") or r["batch"] < 1024:
            continue
        per_step = r["program_flops"] / (r["batch"] / r["devices"])
        key = f"{r['controller']}/{r['dtype']}"
        rate = per_step * r["rollout_steps_per_s"] / 1e9
        peak_g = peak.get(f"peak_gflops_{r['dtype']}")
        xla_g = peak.get(f"xla_vector_peak_gflops_{r['dtype']}")
        if key not in out or rate > out[key]["achieved_gflops"]:
            out[key] = {"flops_per_rollout_step": per_step, "achieved_gflops": rate, "batch": r["batch"],
                        "devices": r["devices"], "fraction_of_peak": rate / peak_g if peak_g else None,
                        "fraction_of_xla_vector_peak": rate / xla_g if xla_g else None}
    return out


def _quotient(rate, baseline):
    return rate / baseline if baseline else None


def ratios(records: list) -> list:
    """One row per tabjax (controller, dtype, batch): the best rate of tabjax and of each baseline
    over horizons and devices, and tabjax's ratio to each: NumPy's in float32 and float64 and the
    ratio to the faster of the two; plain vmap(scan)'s in the same dtype; diffrax's in its own
    (equivalent rollout-steps/s; baselines.DIFFRAX_DTYPE). None where a baseline was not measured
    (a diffrax solve that did not succeed on every row is no measurement)."""
    best = {}
    for r in records:
        if r.get("successful") is False:
            continue
        key = (r["engine"], r["controller"], r["dtype"], r["batch"])
        best[key] = max(best.get(key, 0.0), r["rollout_steps_per_s"])
    out = []
    for (engine, ctrl, dtype, rows), rate in sorted(best.items()):
        if engine != "tabjax":
            continue
        numpy_rates = {d: best.get(("numpy", ctrl, d, rows)) for d in harness.NUMPY_DTYPES}
        faster = max((d for d in numpy_rates if numpy_rates[d]), key=numpy_rates.get, default=None)
        vmap_scan = best.get(("vmap_scan", ctrl, dtype, rows))
        diffrax = {d: v for (e, c, d, b), v in best.items() if (e, c, b) == ("diffrax", ctrl, rows)}
        diffrax_dtype = max(diffrax, key=diffrax.get, default=None)
        out.append({
            "controller": ctrl, "dtype": dtype, "batch": rows, "tabjax_rollout_steps_per_s": rate,
            "numpy_float32_rollout_steps_per_s": numpy_rates["float32"],
            "numpy_float64_rollout_steps_per_s": numpy_rates["float64"], "numpy_faster_dtype": faster,
            "numpy_rollout_steps_per_s": numpy_rates[faster] if faster else None,
            "ratio": _quotient(rate, numpy_rates[faster] if faster else None),
            "vmap_scan_rollout_steps_per_s": vmap_scan, "ratio_vmap_scan": _quotient(rate, vmap_scan),
            "diffrax_rollout_steps_per_s": diffrax.get(diffrax_dtype), "diffrax_dtype": diffrax_dtype,
            "ratio_diffrax": _quotient(rate, diffrax.get(diffrax_dtype)),
        })
    return out


def throughput_plan(cfg: dict, all_devices: int, quick: bool) -> list:
    """The tabjax measurements, (controller, dtype, batch, steps, devices) each: the AFSMC over
    every batch size on all devices in float32, a batch of 1024 (64 quick) otherwise; the
    comparators in float32."""
    longest = max(cfg["steps"])
    plan = []
    for dtype in ("float32", "float64"):
        for devices in sorted({1, all_devices}) if cfg["one_device"] else [all_devices]:
            for steps in cfg["steps"]:
                batches = cfg["afsmc_batches"] if (dtype == "float32" and devices == all_devices) else [1024 if not quick else 64]
                for b in batches:
                    plan.append(("afsmc", dtype, b, steps, devices))
                if dtype == "float32":
                    for ctrl in ("pid", "smpi", "lqr"):
                        for b in cfg["comparator_batches"] if devices == all_devices else cfg["comparator_batches"][-1:]:
                            plan.append((ctrl, dtype, b, steps, devices))
    if cfg["short_horizon"] is not None:
        plan = [m for m in plan if m[3] == longest or m[:3] in cfg["short_horizon"]]
    return plan


def baseline_plans(cfg: dict, plan: list) -> tuple[dict, set]:
    """The baselines, each measured right after the first tabjax record it is compared with (a
    shared machine's speed drifts): NumPy in both dtypes per (controller, batch) ({key: its
    steps}), and plain vmap(scan) per (controller, dtype, batch) at the longest horizon."""
    numpy_plan = {}
    for ctrl in ("afsmc", "pid", "smpi", "lqr"):
        for b in cfg["afsmc_batches"] if ctrl == "afsmc" else cfg["comparator_batches"]:
            if b <= cfg["numpy_max_batch"]:
                numpy_plan[(ctrl, b)] = cfg["numpy_steps"] if b <= 16384 else max(10, cfg["numpy_steps"] // 5)
    return numpy_plan, {(ctrl, dtype, b) for ctrl, dtype, b, _, _ in plan}


def run(quick: bool, progress: bool = True, bar: bool | None = None) -> dict:
    """Every measurement of the benchmark; ``bar``: a progress bar over the throughput
    measurements (None: when stderr is a terminal) in place of a line per measurement."""
    cfg = QUICK if quick else FULL
    all_devices = len(jax.local_devices())
    longest = max(cfg["steps"])
    plan = throughput_plan(cfg, all_devices, quick)
    numpy_plan, vmap_plan = baseline_plans(cfg, plan)
    diffrax = diffrax_setup()
    diffrax_plan = set() if "skipped" in diffrax else {
        (ctrl, b) for ctrl, dtype, b, _, _ in plan if ctrl in cfg["diffrax_controllers"]}
    if progress and "skipped" in diffrax:
        print(f"diffrax baseline skipped: {diffrax['skipped']}", file=sys.stderr, flush=True)
    records = []

    def report(r):
        records.append(r)
        if progress and not report_progress.enabled(bar):
            print(f"{r['engine']} {r['controller']} {r['dtype']} batch {r['batch']} steps {r['steps']}: "
                  f"{r['rollout_steps_per_s']:.3g} rollout-steps/s", file=sys.stderr, flush=True)

    def baselines_after(ctrl, dtype, b, steps):
        if (ctrl, b) in numpy_plan:
            numpy_steps = numpy_plan.pop((ctrl, b))
            for numpy_dtype in harness.NUMPY_DTYPES:
                report(measure_numpy(ctrl, numpy_dtype, b, numpy_steps, cfg["repeats"]))
        if steps == longest and (ctrl, dtype, b) in vmap_plan:
            vmap_plan.discard((ctrl, dtype, b))
            report(measure_vmap_scan(ctrl, dtype, b, steps, cfg["repeats"]))
        if steps == longest and (ctrl, b) in diffrax_plan:
            diffrax_plan.discard((ctrl, b))
            report(measure_diffrax(ctrl, b, steps, cfg["repeats"]))

    start = time.perf_counter()
    shown = report_progress.Progress(len(plan), unit="measurement", desc="bench",
                                     enabled=progress and report_progress.enabled(bar))
    with shown:
        for i, (ctrl, dtype, b, steps, devices) in enumerate(plan, 1):
            shown.set_postfix_str(f"{ctrl} {dtype} batch {b} steps {steps}")
            r = measure_tabjax(ctrl, dtype, b, steps, devices, cfg["repeats"])
            records.append(r)
            if progress and not shown.on:
                print(f"[{i}/{len(plan)}] tabjax {ctrl} {dtype} batch {b} steps {steps} devices {r['devices']}: "
                      f"{r['rollout_steps_per_s']:.3g} rollout-steps/s (compile {r['compile_s']:.1f} s)",
                      file=sys.stderr, flush=True)
            if devices == all_devices:
                baselines_after(ctrl, dtype, b, steps)
            shown.update(1)
    for ctrl, dtype, b, steps, _ in plan:  # any left (none when every pair has an all-device record)
        baselines_after(ctrl, dtype, b, longest)
    peak = machine_peak()
    result = {
        "records": records,
        "ratios": ratios(records),
        "baselines": {"numpy": {"dtypes": list(harness.NUMPY_DTYPES), "ratio_to": "the faster dtype",
                                "memory": "tracemalloc, in a separate untimed run"},
                      "vmap_scan": {"program": "jax.jit(jax.vmap(tabjax.rollout)) over the same rows", "devices": 1},
                      "diffrax": diffrax},
        "memory_vs_horizon": memory_vs_horizon(records),
        "gradient": gradient_cost(quick),
        "channel": channel_cost(quick, progress),
        "mixture_split": mixture_split(quick, progress),
        "sweep_compile": sweep_compile_times(quick),
        "machine": peak,
        "arithmetic": arithmetic_fraction(records, peak),
        "versions": {"tabjax": tabjax.__version__, "jax": jax.__version__, "numpy": np.__version__,
                     "diffrax": diffrax.get("version")},
        "devices": [str(d) for d in jax.local_devices()],
        "quick": quick,
        "wall_s": time.perf_counter() - start,
    }
    return result


def memory_vs_horizon(records: list) -> list:
    """Peak memory of metric-only runs at the two horizons, same everything else."""
    groups = {}
    for r in records:
        if r["engine"] == "tabjax":
            groups.setdefault((r["controller"], r["dtype"], r["batch"], r["devices"]), {})[r["steps"]] = r["peak_memory_mb"]
    return [{"controller": c, "dtype": d, "batch": b, "devices": n, "peak_memory_mb_by_steps": v,
             "independent_of_horizon": len(set(v.values())) == 1}
            for (c, d, b, n), v in sorted(groups.items()) if len(v) > 1]


def main(argv=None):
    """Entry point of ``python -m tabjax.bench``."""
    parser = argparse.ArgumentParser(prog=cli.prog("bench"), description=__doc__.splitlines()[0])
    cli.add_common(parser, f"{DEFAULT_OUT} on the CPU, {default_out('gpu')} on a GPU")
    cli.add_progress(parser)
    parser.add_argument("--profile", action="store_true",
                        help="only trace the AFSMC's batched loop (4096 rollouts, float32) and write profile.json and "
                             "profile.md: kernels per step, time by kind, flops and bytes per rollout-step")

    def usage_error(message):  # one line, like every other bad input (argparse would add its usage)
        raise cli.UsageError(f"{message} (see {cli.prog('bench')} --help)")

    parser.error = usage_error
    args = parser.parse_args(argv)
    if args.out is not None and (not args.out or "\0" in args.out):
        raise cli.UsageError(f"--out: must be a directory path, got {args.out!r}")
    quick = args.quick or cli.quick_from_env()
    if args.out is None:
        out_dir = default_out(jax.default_backend())
    else:
        out_dir = Path(args.out)
    files.check_writable(out_dir)
    if args.profile:

        found = profile.profile(**(profile.QUICK if quick else profile.DEFAULT))
        with files.staged_output(out_dir) as stage:
            files.write_json(stage / "profile.json", found)
            files.write_text(stage / "profile.md", bench_report.profile_markdown(found))
        print(bench_report.profile_markdown(found))
        print(f"wrote {out_dir}/profile.json, profile.md")
        return
    result = run(quick, bar=args.progress)
    with files.staged_output(out_dir) as stage:
        files.write_json(stage / "bench.json", result)
    print(bench_report.table(result))
    print(f"wrote {out_dir}/bench.json in {result['wall_s']:.0f} s")


if __name__ == "__main__":   # the same as `tabjax bench`: the process configured first
    sys.exit(cli.run_command("bench", sys.argv[1:]))
