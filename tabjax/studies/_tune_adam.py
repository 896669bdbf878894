"""Adam through the differentiable loop for ``tabjax tune`` (``[optimizer] method = "adam"``):
optax (global-norm clipping, Adam on a cosine schedule), the value and gradient of the training
loss (tabjax.studies._tune_objective) in forward or reverse mode, every step's gradient
diagnostics (tabjax.studies._tune_diagnostics), and a checkpoint after every step."""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import jax
import numpy as np
import optax

from tabjax import cli
from tabjax.definitions._tune import TuningProblem
from tabjax._util import files
from tabjax._util import progress as report_progress
from tabjax.studies import _tune_diagnostics as tune_diagnostics
from tabjax.studies._tune_objective import STATE_FILE, history_row, initial_theta, value_and_grad


def optimizer(problem: TuningProblem):
    """optax: global-norm clipping, then Adam on a cosine (or constant) schedule."""
    o = problem.optimizer
    lr = (optax.cosine_decay_schedule(o["learning_rate"], o["steps"], alpha=0.1) if o["schedule"] == "cosine"
          else o["learning_rate"])
    return optax.chain(optax.clip_by_global_norm(o["clip_norm"]), optax.adam(lr))


def _save_state(path: Path, problem: TuningProblem, step: int, theta, opt_state, history: list) -> None:
    leaves = jax.tree_util.tree_leaves(opt_state)
    arrays = {f"opt_{i}": np.asarray(x) for i, x in enumerate(leaves)}
    arrays.update({f"theta_{i}": np.asarray(theta[leaf]) for i, leaf in enumerate(problem.leaves)})
    arrays["step"] = np.asarray(step)
    arrays["digest"] = np.asarray(problem.digest)
    arrays["history"] = np.asarray(json.dumps(history))
    files.write_npz(path, arrays)


def _load_state(path: Path, problem: TuningProblem, opt_state_template):
    data = np.load(path)
    if str(data["digest"]) != problem.digest:
        raise cli.UsageError(f"{path.parent}: holds the state of a different definition of {problem.name!r}; "
                             "rerun without --resume to start over")
    treedef = jax.tree_util.tree_structure(opt_state_template)
    n = treedef.num_leaves
    opt_state = jax.tree_util.tree_unflatten(treedef, [np.asarray(data[f"opt_{i}"]) for i in range(n)])
    theta = {leaf: np.asarray(data[f"theta_{i}"]) for i, leaf in enumerate(problem.leaves)}
    return int(data["step"]), theta, opt_state, json.loads(str(data["history"]))


def _norm(tree) -> float:
    """The global 2-norm, scaled by the largest entry first (finite gradients of 1e200 stay finite)."""
    flat = np.concatenate([np.ravel(np.asarray(v, float)) for v in tree.values()])
    scale = float(np.max(np.abs(flat))) if flat.size else 0.0
    if not math.isfinite(scale) or scale == 0.0:
        return scale
    return scale * float(np.sqrt(np.sum((flat / scale) ** 2)))


def gradient_programs(problem: TuningProblem, theta, bar: bool = False):
    """(compiled value-and-gradient, jitted tangent program, compile seconds): what an Adam step
    runs, and what its diagnostics run (tabjax.studies._tune_diagnostics)."""
    t0 = time.perf_counter()
    with report_progress.Progress(1, unit="program", desc=f"{problem.name}: compiling", enabled=bar, leave=False):
        compiled = jax.jit(value_and_grad(problem)).lower(theta).compile()
    return compiled, tune_diagnostics.tangent_program(problem), time.perf_counter() - t0


def diagnose(problem: TuningProblem, aux, tangents, theta) -> dict:
    """The diagnostic columns of a gradient step at ``theta`` (its aux from the gradient program)."""
    t, norms, status = tangents(theta)
    return tune_diagnostics.summary(aux.get("member_gradients", np.zeros((0, 0))), t, norms, status)


def refine(problem: TuningProblem, out_dir: Path, resume: bool = False, progress: bool = True, bar: bool = False,
           programs=None):
    """Adam through the simulator; checkpoints after every step. Returns (theta, history, timing).
    Every step also records its diagnostics (:func:`diagnose`). ``programs``: those of
    :func:`gradient_programs`, when already compiled. ``bar``: a progress bar over the steps
    (tabjax._util.progress) instead of a line per step."""
    opt = optimizer(problem)
    theta = {k: np.asarray(v) for k, v in initial_theta(problem).items()}
    opt_state = opt.init(theta)
    history, start_step = [], 0
    state_path = out_dir / STATE_FILE
    if resume and state_path.exists():
        start_step, theta, opt_state, history = _load_state(state_path, problem, opt_state)
    update = jax.jit(opt.update)
    compiled, tangents, compile_s = programs if programs is not None else gradient_programs(problem, theta, bar)
    memory = compiled.memory_analysis()
    timing = {"compile_s": compile_s, "step_s": [],
              "peak_memory_mb": (memory.temp_size_in_bytes + memory.argument_size_in_bytes
                                 + memory.output_size_in_bytes) / 1e6 if memory is not None else None}
    steps = problem.optimizer["steps"]
    shown = report_progress.Progress(steps, unit="step", desc=f"{problem.name}: Adam", enabled=bar, initial=start_step)
    with shown:
        for step in range(start_step, steps):
            t = time.perf_counter()
            shown.begin(1.0, "step", "this step")
            (loss, aux), grads = compiled(theta)
            diagnostics = diagnose(problem, aux, tangents, theta)
            if not all(np.all(np.isfinite(np.asarray(g))) for g in grads.values()):
                raise FloatingPointError(f"non-finite gradient at step {step}: {grads}")
            norm = _norm(grads)
            history.append(history_row(problem, step, float(loss), norm, theta))
            if norm > problem.optimizer["clip_norm"]:  # clipped here, where a norm of 1e200 does not overflow
                grads = {k: np.asarray(v) * (problem.optimizer["clip_norm"] / norm) for k, v in grads.items()}
            history[-1]["dropped_gradients"] = int(aux.get("dropped", 0))
            history[-1].update(diagnostics)
            updates, opt_state = update(grads, opt_state, theta)
            theta = {k: np.asarray(theta[k] + updates[k]) for k in theta}
            out_dir.mkdir(parents=True, exist_ok=True)
            _save_state(state_path, problem, step + 1, theta, opt_state, history)
            timing["step_s"].append(time.perf_counter() - t)
            failed = int(np.count_nonzero(np.asarray(aux["status"])))
            dropped = history[-1]["dropped_gradients"]
            text = (f"loss {float(loss):.5g}, |grad| {history[-1]['grad_norm']:.3g}"
                    + (f", {failed} failed" if failed else "") + (f", {dropped} without gradient" if dropped else ""))
            shown.finish_step(text, f"[{step + 1}/{steps}] {problem.name}: {text}  ({timing['step_s'][-1]:.1f} s)"
                              if progress else None)
    (final_loss, final_aux), final_grads = compiled(theta)
    history.append(history_row(problem, steps, float(final_loss), _norm(final_grads), theta))
    history[-1]["dropped_gradients"] = int(final_aux.get("dropped", 0))
    history[-1].update(diagnose(problem, final_aux, tangents, theta))
    return theta, history, timing
