"""``python -m tabjax.paper``: the paper's section-5 experiments for the four controllers.

Writes metrics.json, the figures fig4..fig8 and claims.md into results/paper/ (or --out DIR).
Each controller runs at its converged settings (tabjax.sim.experiments.PAPER_SETTINGS).
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np

from tabjax.report import claims as claims_mod, files
from tabjax import cli
from tabjax.sim import experiments, metrics
from tabjax.report import figures
from tabjax.model.controllers import PAPER_ORDER
from tabjax.sim import batch

RAD_TO_DEG = 180.0 / math.pi
TRAJECTORY_POINTS = 2000
QUICK_FINAL_TIME_S = 4.0


def _settings_info(controller: str, gains) -> dict:
    info = experiments.PAPER_SETTINGS[controller].as_dict()
    return {
        "control_period_s": info["control_period_s"],
        "plant_step_s": info["plant_step_s"],
        "integrator": info["integrator"],
        "dtype": info["dtype"],
        "accel_measurement": info["accel_measurement"] if controller == "afsmc" else None,
        "boundary_layer": float(gains.boundary_layer) if hasattr(gains, "boundary_layer") else None,
        "loop": info["loop"],
        "startup_steps": info["startup_steps"],
        "startup_growth": info["startup_growth"],
    }


def groups(names) -> list[list[str]]:
    """Experiments that can share a friction family (experiments.common_friction) run side by
    side in one compiled program."""
    if experiments.common_friction(names) != "mixture":
        return [list(names)]
    by_family = {}
    for name in names:
        by_family.setdefault(experiments.get(name).friction, []).append(name)
    return list(by_family.values())


def run_group(names: list, controller: str, final_time_s=None):
    """The experiments ``names`` for one controller in one vmapped rollout with decimated
    trajectories: {experiment: (metrics, status name, trajectory [deg], settings)}."""
    import jax

    structure = experiments.batch_structure(names)
    cfg, params = experiments.build(structure, controller, final_time_s=final_time_s)
    cfg = dataclasses.replace(cfg, record_every=max(1, cfg.n_steps // TRAJECTORY_POINTS))
    rows = experiments.batch_rows(names, structure, controller)

    paths = tuple(sorted(rows))
    result = batch.program(cfg, paths, batch.whole_result, fixed=params)((), tuple(rows[k] for k in paths))
    out = {}
    for i, name in enumerate(names):
        applicable = experiments.build(name, controller, final_time_s=final_time_s)[0].metric_names
        values = {k: float(result.metrics[k][i]) for k in applicable}
        tr = jax.tree_util.tree_map(lambda a: np.asarray(a[i]), result.trajectory)
        traj = {
            "t": tr.t,
            "alpha_deg": tr.alpha * RAD_TO_DEG,
            "alpha_ref_deg": tr.alpha_ref * RAD_TO_DEG,
            "error_deg": (tr.alpha_ref - tr.alpha) * RAD_TO_DEG,
            "mu": tr.mu,
        }
        out[name] = (values, metrics.STATUS_NAMES[int(result.status[i])], traj, _settings_info(controller, params.gains))
    return out


def run_all(final_time_s=None, progress=True):
    """All experiments x controllers: (metrics, settings, trajectories) nested dicts."""
    names = list(experiments.EXPERIMENTS)
    batches = groups(names)
    bar = cli.Progress(len(batches) * len(PAPER_ORDER), "paper: ") if progress else None
    all_metrics = {n: {} for n in names}
    all_settings = {n: {} for n in names}
    all_traj = {n: {} for n in names}
    for ctrl in PAPER_ORDER:
        for group in batches:
            for name, (values, status, traj, info) in run_group(group, ctrl, final_time_s).items():
                values["status"] = status
                all_metrics[name][ctrl], all_settings[name][ctrl], all_traj[name][ctrl] = values, info, traj
            if bar:
                bar.step(f"{ctrl}: {', '.join(group)}")
    # experiments in the paper's order, controllers in PAPER_ORDER
    order = lambda table: {n: {c: table[n][c] for c in PAPER_ORDER} for n in names}
    return order(all_metrics), order(all_settings), order(all_traj)


def write_outputs(out_dir: Path, all_metrics, all_settings, all_traj, final_time_s, quick, wall_s):
    """metrics.json, figures and claims.md (staged, then moved into out_dir)."""
    with files.staged_output(out_dir) as stage:
        files.write_json(stage / "metrics.json", {"experiments": all_metrics, "settings": all_settings,
                                                 "final_time_s": final_time_s, "quick": quick})
        for name, exp in experiments.EXPERIMENTS.items():
            events = {"varying_friction": claims_mod.SWITCH_TIMES_S, "disturbance": (10.0, 11.0)}.get(name, ())
            figures.response_figure(stage / exp.figure, f"{name}: {exp.description}", all_traj[name],
                                  events=[e for e in events if e < final_time_s])
        judged = claims_mod.evaluate(all_metrics, all_traj, final_time_s)
        header = (f"Measured by `python -m tabjax.paper` in {wall_s:.0f} s (tf = {final_time_s:g} s"
                  + (", quick run" if quick else "") + "). Settings per controller are in metrics.json.")
        files.write_text(stage / "claims.md", claims_mod.to_markdown(judged, header))
    return judged


def main(argv=None):
    """Entry point of ``python -m tabjax.paper``."""
    parser = argparse.ArgumentParser(prog=cli.prog("paper"), description=__doc__.splitlines()[0])
    cli.add_common(parser, "results/paper")
    args = parser.parse_args(argv)
    quick = args.quick or cli.quick_from_env()
    out_dir = Path(args.out or "results/paper")
    files.check_writable(out_dir)
    tf = QUICK_FINAL_TIME_S if quick else 20.0
    start = time.perf_counter()
    all_metrics, all_settings, all_traj = run_all(final_time_s=tf)
    wall = time.perf_counter() - start
    judged = write_outputs(out_dir, all_metrics, all_settings, all_traj, tf, quick, wall)
    for c in judged:
        print(f"claim {c.number}: {c.verdict}")
    print(f"wrote {out_dir}/metrics.json, figures and claims.md in {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    sys.exit(cli.main_wrapper(main))
