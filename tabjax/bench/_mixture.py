"""The bench's mixture section: ``monte_carlo`` (every friction family, four controllers) run
three ways in one run, each timed by the sweep itself (its manifest's per-program rates):

- ``one_program``: one program per law that evaluates every family at every step (split=False);
- ``split``: one program per law and family (the sweeps' default, tabjax.studies.sweep.split_plan);
- ``single_family``: the split's rows as sweeps of one plain friction family each
  (``friction = "<family>"``, not the mixture), the programs a user who studied one family
  would run: the rate each family has alone, against which the split mixture is measured.
"""
from __future__ import annotations

import dataclasses
import sys
import tempfile
from pathlib import Path

from tabjax.definitions import _sweep as sweepdef
from tabjax.studies import _job_units as job_units
from tabjax.studies import sweep


def single_family_plan(plan):
    """Each unit of a split plan (``plan``: :func:`tabjax.studies.sweep.split_plan`'s output) as a
    job of its own friction family: the same rows of every other swept leaf, the family's own
    leaves under ``friction.`` (e.g. ``friction.random_smooth.key`` -> ``friction.key``), and the
    mixture's ``family`` and ``scale`` dropped (a fixed-step rollout costs the same whatever
    the force's size). Each job's part is its family, so that every program has its own name
    (``dahl/afsmc``); units that are not of one family are left out."""
    prefix = "friction."
    jobs = []
    for unit in plan.jobs:
        family = unit.cfg.friction_family
        if not family:
            continue
        own = f"{prefix}{family}."
        assignments = [((prefix + leaf[len(own):]) if leaf.startswith(own) else leaf, values)
                       for leaf, values in unit.assignments
                       if leaf.startswith(own) or not leaf.startswith(prefix)]
        jobs.append(job_units.job_of(
            unit, index=len(jobs), part=family, cfg=dataclasses.replace(unit.cfg, friction=family, friction_family=""),
            params=unit.params._replace(friction=getattr(unit.params.friction, family)),
            assignments=assignments))
    return dataclasses.replace(plan, jobs=jobs)


def law_of(program: str) -> str:
    """The law of a program's label: ``all/afsmc[dahl]`` and ``dahl/afsmc`` -> ``afsmc``."""
    return program.split("[")[0].split("/")[-1]


def family_of(program: str) -> str:
    """The family of a split unit's or a single-family program's label."""
    return program.split("[")[1].rstrip("]") if "[" in program else program.split("/")[0]


def per_law(out: dict) -> dict:
    """For each law: the split mixture's rate (all its families' rollout-steps over their run
    time), its slowest unit, the one program's rate, each family's rate alone, the slowest of
    those and the quotient ``slowest_single_family / split`` (the goal: at most 1.5)."""
    laws = {}
    for law in dict.fromkeys(law_of(p["program"]) for p in out["split"]["programs"]):
        mine = [p for p in out["split"]["programs"] if law_of(p["program"]) == law and p["run_s"]]
        steps = sum(p["rollout_steps_per_s"] * p["run_s"] for p in mine)
        split = steps / sum(p["run_s"] for p in mine)
        slowest = min(mine, key=lambda p: p["rollout_steps_per_s"])
        whole = next((p["rollout_steps_per_s"] for p in out["one_program"]["programs"] if law_of(p["program"]) == law), None)
        alone = {family_of(p["program"]): p["rollout_steps_per_s"]
                 for p in out.get("single_family", {}).get("programs", []) if law_of(p["program"]) == law}
        entry = {"split_rollout_steps_per_s": split, "slowest_family": slowest["program"],
                 "slowest_family_rollout_steps_per_s": slowest["rollout_steps_per_s"],
                 "one_program_rollout_steps_per_s": whole, "single_family_rollout_steps_per_s": alone}
        if alone:
            name = min(alone, key=alone.get)
            entry.update(slowest_single_family=name, slowest_single_family_rollout_steps_per_s=alone[name],
                         slowest_single_family_over_split=alone[name] / split)
        laws[law] = entry
    return laws


def mixture_split(quick: bool, progress: bool = True) -> dict:
    """``monte_carlo`` one program per law, split by family, and each family alone (module
    docstring), with the rate of each program; its horizon is shortened (rollout-steps/s does not
    depend on it) and quick runs split their small jobs too (below 512 rows a sweep would not)."""

    overrides = [("base.final_time_s", 0.5 if quick else 5.0)]
    if quick:  # two families, one law: the same code at a fraction of the compile time
        overrides += [("count", 64), ("controllers", ["pid"]), ("axis.friction.family.choice", ["sinusoid", "dahl"])]
    plan = sweepdef.resolve("monte_carlo", overrides=overrides)
    min_rows = 1 if quick else sweep.SPLIT_MIN_ROWS
    out = {"sweep": "monte_carlo", "final_time_s": overrides[0][1], "rollouts": plan.total}
    runs = (("one_program", plan, dict(split=False)), ("split", plan, dict(split_min_rows=min_rows)),
            ("single_family", single_family_plan(sweep.split_plan(plan, min_rows=min_rows)), {}))
    with tempfile.TemporaryDirectory(prefix="tabjax-bench-") as tmp:
        for name, which, kw in runs:
            info = sweep.run(which, Path(tmp) / name, progress=False, **kw)
            out[name] = {"rollout_steps_per_s": info["rollout_steps_per_s"], "run_time_s": info["run_time_s"],
                         "compile_time_s": info["compile_time_s"], "programs": info["programs"]}
            if progress:
                print(f"monte_carlo {name}: {info['rollout_steps_per_s']:.3g} rollout-steps/s, run {info['run_time_s']:.1f} s, "
                      f"compile {info['compile_time_s']:.1f} s", file=sys.stderr, flush=True)
    out["speedup"] = out["split"]["rollout_steps_per_s"] / out["one_program"]["rollout_steps_per_s"]
    out["speedup_wall"] = ((out["one_program"]["run_time_s"] + out["one_program"]["compile_time_s"])
                           / (out["split"]["run_time_s"] + out["split"]["compile_time_s"]))
    out["per_law"] = per_law(out)
    return out
