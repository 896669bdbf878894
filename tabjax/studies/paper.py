"""``python -m tabjax.paper``: the paper's section-5 experiments for the four controllers.

Writes metrics.json, the figures fig4..fig8 and claims.md into results/paper/ (or --out DIR).
Each controller runs at its converged settings (tabjax.sim._experiments.PAPER_SETTINGS). With
``--channel hardware`` the same experiments run through a named input channel
(tabjax.sim._channel_presets; ``--list`` names them) at its control rate, and the claims are
judged again (results/paper_hardware/ by default).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax
import numpy as np

from tabjax.report import claims as claims_mod
from tabjax._util import files
from tabjax import cli
from tabjax.sim import _channel_presets as channel_presets, _experiments as experiments, _metrics as metrics
from tabjax.report import figures
from tabjax._util import progress as report_progress
from tabjax.model import channel as channel_models
from tabjax.model.controllers import PAPER_ORDER
from tabjax.sim import _batch as batch
from tabjax._util.units import RAD_TO_DEG

TRAJECTORY_POINTS = 2000
QUICK_FINAL_TIME_S = 4.0


def _settings_info(controller: str, gains, channel=None) -> dict:
    preset = channel_presets.resolve(channel)
    info = experiments.with_control_period(experiments.settings_for(controller), preset.control_period_s).as_dict()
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
        **({"channel": preset.name, "channel_stages": list(preset.stages), "delay_steps": preset.delay_steps,
            "channel_params": {kind: files.jsonable(slot._asdict()) for kind, slot in preset.params._asdict().items()
                               if kind in {channel_models.get(n).kind for n in preset.stages}}} if preset.stages or preset.delay_steps else {}),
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


def run_group(names: list, controller: str, final_time_s=None, channel=None):
    """The experiments ``names`` for one controller in one vmapped rollout with decimated
    trajectories: {experiment: (metrics, status name, trajectory [deg], settings)}."""
    structure = experiments.batch_structure(names)
    cfg, params = experiments.build(structure, controller, final_time_s=final_time_s, channel=channel)
    cfg = dataclasses.replace(cfg, record_every=max(1, cfg.n_steps // TRAJECTORY_POINTS))
    rows = experiments.batch_rows(names, structure, controller)

    paths = tuple(sorted(rows))
    result = batch.program(cfg, paths, batch.whole_result, fixed=params)((), tuple(rows[k] for k in paths))
    out = {}
    for i, name in enumerate(names):
        applicable = experiments.build(name, controller, final_time_s=final_time_s, channel=channel)[0].metric_names
        values = {k: float(result.metrics[k][i]) for k in applicable}
        tr = jax.tree_util.tree_map(lambda a: np.asarray(a[i]), result.trajectory)
        traj = {
            "t": tr.t,
            "alpha_deg": tr.alpha * RAD_TO_DEG,
            "alpha_ref_deg": tr.alpha_ref * RAD_TO_DEG,
            "error_deg": (tr.alpha_ref - tr.alpha) * RAD_TO_DEG,
            "mu": tr.mu,
        }
        out[name] = (values, metrics.STATUS_NAMES[int(result.status[i])], traj,
                     _settings_info(controller, params.gains, channel))
    return out


def run_all(final_time_s=None, progress=True, channel=None):
    """All experiments x controllers: (metrics, settings, trajectories) nested dicts."""
    names = list(experiments.EXPERIMENTS)
    batches = groups(names)
    bar = report_progress.Lines(len(batches) * len(PAPER_ORDER), "paper: ") if progress else None
    all_metrics = {n: {} for n in names}
    all_settings = {n: {} for n in names}
    all_traj = {n: {} for n in names}
    for ctrl in PAPER_ORDER:
        for group in batches:
            for name, (values, status, traj, info) in run_group(group, ctrl, final_time_s, channel).items():
                values["status"] = status
                all_metrics[name][ctrl], all_settings[name][ctrl], all_traj[name][ctrl] = values, info, traj
            if bar:
                bar.step(f"{ctrl}: {', '.join(group)}")
    # experiments in the paper's order, controllers in PAPER_ORDER
    order = lambda table: {n: {c: table[n][c] for c in PAPER_ORDER} for n in names}
    return order(all_metrics), order(all_settings), order(all_traj)


def write_outputs(out_dir: Path, all_metrics, all_settings, all_traj, final_time_s, quick, wall_s, channel=None):
    """metrics.json, figures and claims.md (staged, then moved into out_dir)."""
    with files.staged_output(out_dir) as stage:
        extra = {} if channel is None else {"channel": channel_presets.resolve(channel).name}
        files.write_json(stage / "metrics.json", {"experiments": all_metrics, "settings": all_settings,
                                                 "final_time_s": final_time_s, "quick": quick, **extra})
        for name, exp in experiments.EXPERIMENTS.items():
            events = {"varying_friction": claims_mod.SWITCH_TIMES_S, "disturbance": (10.0, 11.0)}.get(name, ())
            figures.response_figure(stage / exp.figure, f"{name}: {exp.description}", all_traj[name],
                                  events=[e for e in events if e < final_time_s])
        judged = claims_mod.evaluate(all_metrics, all_traj, final_time_s)
        command = "python -m tabjax.paper" + (f" --channel {channel}" if channel else "")
        header = (f"Measured by `{command}` in {wall_s:.0f} s (tf = {final_time_s:g} s"
                  + (", quick run" if quick else "")
                  + (f", input channel {channel!r}: {channel_presets.resolve(channel).description}" if channel else "")
                  + "). Settings per controller are in metrics.json.")
        files.write_text(stage / "claims.md", claims_mod.to_markdown(judged, header))
    return judged


def main(argv=None):
    """Entry point of ``python -m tabjax.paper``."""
    parser = argparse.ArgumentParser(prog=cli.prog("paper"), description=__doc__.splitlines()[0])
    cli.add_common(parser, "results/paper, or results/paper_<channel> with --channel")
    parser.add_argument("--channel", default=None, metavar="NAME",
                        help="run through a named input channel (see --list); default: the paper's ideal input")
    parser.add_argument("--list", action="store_true", help="list the input channels and exit")
    args = parser.parse_args(argv)
    if args.list:
        for name, preset in channel_presets.PRESETS.items():
            print(f"{name:10s} {preset.description}")
        return 0
    channel = args.channel
    if channel is not None and channel not in channel_presets.PRESETS:
        raise cli.UsageError(f"--channel: unknown input channel {channel!r}; known: {', '.join(channel_presets.PRESETS)}")
    if channel == "ideal":
        channel = None
    quick = args.quick or cli.quick_from_env()
    out_dir = Path(args.out or ("results/paper" if channel is None else f"results/paper_{channel}"))
    files.check_writable(out_dir)
    tf = QUICK_FINAL_TIME_S if quick else 20.0
    start = time.perf_counter()
    all_metrics, all_settings, all_traj = run_all(final_time_s=tf, channel=channel)
    wall = time.perf_counter() - start
    judged = write_outputs(out_dir, all_metrics, all_settings, all_traj, tf, quick, wall, channel)
    for c in judged:
        print(f"claim {c.number}: {c.verdict}")
    print(f"wrote {out_dir}/metrics.json, figures and claims.md in {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":   # the same as `tabjax paper`: the process configured first
    sys.exit(cli.run_command("paper", sys.argv[1:]))
