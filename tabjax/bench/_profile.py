"""``tabjax bench --profile``: where one step of the batched loop spends its time, from XLA's trace.

The bench's program (:func:`tabjax.bench._harness.engine_batch`) runs once under ``jax.profiler``; the
trace holds one event per executed kernel (a fusion, a copy, ...) on each device's thread. Per
step and device this gives the number of kernels, the time inside them and the time between
them (dispatch), and the time by kind of kernel, each kind named with the JAX operation XLA
records for its kernels. XLA's cost analysis of the same program gives the flops and the bytes
its kernels read and write per rollout-step, so the achieved rates say which bound the loop is
near. The records go to ``profile.json`` and ``profile.md``.
"""
from __future__ import annotations

import collections
import gzip
import json
import re
import tempfile
from pathlib import Path

import jax

from tabjax.bench import _harness as harness
from tabjax.sim import _batch as batches


DEFAULT = {"controller": "afsmc", "dtype": "float32", "batch": 4096, "steps": 400}
QUICK = {"controller": "afsmc", "dtype": "float32", "batch": 4096, "steps": 40}
NOT_KERNELS = ("$", "ThunkExecutor", "ThreadpoolListener", "PjitFunction", "CommonPjRt", "while", "TfrtCpu", "PjRt")
_INSTRUCTION = re.compile(r'^\s*%?([\w.\-]+) = .*?metadata=\{op_name="([^"]+)"')


def kernel_kind(name: str) -> str:
    """A kernel's kind: its name less XLA's numbering (``add_select_fusion.25`` -> ``add_select_fusion``)."""
    return re.sub(r"\.\d+$", "", name)


def op_names(hlo_text: str) -> dict:
    """Instruction name -> the JAX operation path XLA recorded for it (its ``op_name`` metadata),
    from a compiled program's HLO text; the loop body's prefix is dropped."""
    out = {}
    for line in hlo_text.splitlines():
        m = _INSTRUCTION.match(line)
        if m:
            path = m.group(2)
            out[m.group(1)] = path.split("while/body/", 1)[-1]
    return out


def _new_time(events) -> list:
    """(event, the time it covers that no earlier-starting event on its thread covers [us]), in
    start order: XLA's CPU runtime nests a kernel's "end: NAME" tail inside NAME's event, so
    summing durations would count the tail twice; summed, these are the thread's busy time."""
    out, end = [], -float("inf")
    for e in sorted(events, key=lambda e: (e["ts"], -e["dur"])):
        start, stop = e["ts"], e["ts"] + e["dur"]
        out.append((e, max(0.0, stop - max(start, end))))
        end = max(end, stop)
    return out


def summarize(events: list, steps: int, threads: int, names: dict | None = None) -> dict:
    """The per-step breakdown of a trace's complete events (``ph == "X"``, ``dur`` in us) of the
    ``threads`` busiest threads (one per device): kernels per step, us per step, the share of the
    span spent inside kernels, and the time by kernel kind (share of in-kernel time, count per
    step, the most common JAX operation of its kernels)."""
    names = names or {}
    kernels = [e for e in events if e.get("ph") == "X" and not e["name"].startswith(NOT_KERNELS)]
    by_thread = collections.Counter((e["pid"], e.get("tid")) for e in kernels)
    chosen = [t for t, _ in by_thread.most_common(threads)]
    per_thread, kinds, counts, ops = [], collections.Counter(), collections.Counter(), collections.defaultdict(collections.Counter)
    for thread in chosen:
        mine = [e for e in kernels if (e["pid"], e.get("tid")) == thread]
        span = max(e["ts"] + e["dur"] for e in mine) - min(e["ts"] for e in mine)
        timed = _new_time(mine)
        # XLA's CPU runtime records a kernel's tail as "end: NAME": its time counts (once), not
        # as a kernel
        started = [e for e in mine if not e["name"].startswith("end: ")]
        per_thread.append({"kernels": len(started), "span_us": span, "in_kernels_us": sum(us for _, us in timed)})
        for e, us in timed:
            kind = kernel_kind(e["name"].removeprefix("end: "))
            kinds[kind] += us
            counts[kind] += not e["name"].startswith("end: ")
            op = names.get(e["name"].removeprefix("end: "))
            if op:
                ops[kind][op] += 1
    if not per_thread:
        return {"unavailable": "the trace holds no kernel events"}
    n = len(per_thread)
    busy = sum(t["in_kernels_us"] for t in per_thread)
    span = sum(t["span_us"] for t in per_thread)
    table = [{"kind": kind, "share": us / busy, "us_per_step": us / n / steps, "per_step": counts[kind] / n / steps,
              "operation": ops[kind].most_common(1)[0][0] if ops[kind] else None}
             for kind, us in kinds.most_common()]
    return {"threads": n, "kernels_per_step": sum(t["kernels"] for t in per_thread) / n / steps,
            "us_per_step": span / n / steps, "in_kernels_share": busy / span,
            "us_per_kernel": busy / sum(t["kernels"] for t in per_thread), "by_kind": table}


def read_trace(directory: Path) -> list:
    """The complete events of the newest ``*.trace.json.gz`` under ``directory`` ([] if none)."""
    found = sorted(Path(directory).rglob("*.trace.json.gz"), key=lambda p: p.stat().st_mtime)
    if not found:
        return []
    with gzip.open(found[-1], "rt") as f:
        return [e for e in json.load(f).get("traceEvents", []) if e.get("ph") == "X"]


def profile(controller: str, dtype: str, batch: int, steps: int, devices: int | None = None) -> dict:
    """Compile the bench's program for ``batch`` rollouts of ``steps`` steps on ``devices``
    devices (default all), time it, trace one run and summarize it (:func:`summarize`), with XLA's
    cost analysis per rollout-step and the rates achieved."""
    devices = devices or len(jax.local_devices())
    cfg, params = harness.problem(controller, dtype, steps)
    amps = harness.amplitudes(batch)
    if batch % devices:
        devices = 1
    # as a sweep runs it: the one-device program compiled for each device
    run, per_device = batches.on_devices(harness.engine_batch(cfg, params), (), (amps,), jax.local_devices()[:devices])
    compiled = per_device[0]
    best = harness.best_time(lambda: run((amps,)), 3)
    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp)
        jax.block_until_ready(run((amps,)))
        jax.profiler.stop_trace()
        events = read_trace(Path(tmp))
    rows = batch // devices
    breakdown = summarize(events, steps, devices, op_names(compiled.as_text()))
    cost = compiled.cost_analysis()
    cost = (cost[0] if isinstance(cost, list) else cost) or {}
    flops, moved = cost.get("flops"), cost.get("bytes accessed")
    rate = batch * steps / best
    per_step = {"flops": flops / rows if flops else None, "bytes": moved / rows if moved else None}
    return {"controller": controller, "dtype": dtype, "batch": batch, "steps": steps, "devices": devices,
            "rows_per_device": rows, "rollout_steps_per_s": rate, "per_rollout_step": per_step,
            "achieved_gflops": per_step["flops"] * rate / 1e9 if flops else None,
            "achieved_kernel_gb_s": per_step["bytes"] * rate / 1e9 if moved else None,
            "flops_per_byte": flops / moved if flops and moved else None, "trace": breakdown,
            "devices_named": [str(d) for d in jax.local_devices()[:devices]]}
