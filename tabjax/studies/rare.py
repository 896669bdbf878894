"""``python -m tabjax.rare NAME``: failure probabilities too small for Monte Carlo.

A study (sweeps/rare_NAME.toml) declares random inputs (``[[input]]``: a leaf and a normal,
lognormal, uniform or truncated normal distribution) and the failure event: an invalid rollout,
or one outside the specification (``[spec]``, default that of sweeps/margins.toml), or beyond a
``[limit_state]`` metric's threshold. The limit state of a draw u (standard normal, one
coordinate per input) is g = min over the bounds of (1 - metric / bound), -inf for an invalid
rollout (ties on a plateau broken without changing its sign: :func:`limit_state_of`): failure
is g <= 0. Its estimators (tabjax.studies._rare_estimators) run the rollouts of
each batch through the batch runner (tabjax.sim._batch):

- subset simulation (Au & Beck 2001), the chains of a level stepping in one batch;
- cross-entropy importance sampling with a Gaussian proposal, its mean started at the failing
  point of ``tabjax worst``'s projected gradient ascent (studies/worst.py) on -g from the
  nominal point, where the search finds one;
- plain Monte Carlo, the reference.

Every batch's values are kept in OUT/.chunks (tabjax.studies._run_state): every draw comes from a
generator seeded by the definition's seed and the batch's name, so a killed run, run again,
reuses the batches it finished and ends with the same estimate.
"""
from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tabjax import cli, _registry as registry
from tabjax.definitions._rare import TAIL, RareStudy, resolve  # noqa: F401  (the study's public names)
from tabjax.definitions._worst import SURROGATE
from tabjax.report import _rare_report as rare_report
from tabjax._util import files
from tabjax._util import progress as report_progress
from tabjax._util.text import say
from tabjax.sim import _batch as batch, _runtime as runtime
from tabjax.studies import _definition_command as definition_command
from tabjax.studies import _rare_estimators as estimators
from tabjax.studies import _run_state as run_state
from tabjax.studies.worst import projected_ascent
from tabjax.sim._loop import rollout, set_leaf

DEFAULT_OUT = Path("results") / "rare"
SEARCH_FILE = "search.npz"


# ----------------------------------------------------------------------------- the limit state

TIE_BREAK = 0.1  # the relative spread of g that the mean margin adds on a plateau of the nearest one


def limit_state_of(metrics: dict, status, failure: dict) -> np.ndarray:
    """g per rollout from its metrics and status: m = min over the bounds of the margin
    1 - metric / bound (a [limit_state]: its one threshold), -inf where the rollout is invalid or
    a metric NaN. With several bounds, a passing rollout's m is scaled by 1 + 0.1 tanh(mean
    margin): the same sign (the same failure event), but a bound whose margin barely moves (the
    settling time, far from its 3 s) no longer ties every draw at one value, and the levels of
    subset simulation move toward the bounds that do."""
    bounds = failure["spec"] if "spec" in failure else {failure["metric"]: failure["threshold"]}
    margins = np.stack([1.0 - np.asarray(metrics[name], float) / bound for name, bound in bounds.items()])
    g = margins.min(axis=0)
    if len(bounds) > 1:
        g = np.where(g > 0, g * (1.0 + TIE_BREAK * np.tanh(margins.mean(axis=0))), g)
    return np.where((np.asarray(status) != 0) | np.isnan(g), -np.inf, g)


def physical(plan: RareStudy, u) -> list:
    """The inputs' values (internal units) of draws u (n, d): one array per input."""
    return [x.value(u[:, i]) for i, x in enumerate(plan.inputs)]


class RolloutLimitState:
    """``g(u, key)`` of a study: the batch's rollouts through the batch runner (one compiled
    program per batch size), each batch kept in ``state_dir`` under its key and reused by a
    rerun that draws the same u. ``stop_after``: raise KeyboardInterrupt after that many new
    batches (what a kill does between two batches; the resume tests use it)."""

    def __init__(self, plan: RareStudy, state_dir, say=None, stop_after=None):
        self.plan, self.state_dir, self.say = plan, Path(state_dir) if state_dir else None, say
        self.paths = tuple(x.leaf for x in plan.inputs)
        self.program = batch.program(plan.cfg, self.paths)
        self.computed = self.reused = 0
        self.reused_seconds = 0.0
        self.stop_after = stop_after

    def rollouts(self, u):
        """(metrics, status) of the rollouts at draws u (n, d)."""
        with runtime.float64_scope(self.plan.cfg.dtype):
            rows = tuple(jnp.asarray(np.asarray(v), self.plan.cfg.dtype) for v in physical(self.plan, u))
            m, s = self.program(self.plan.params, rows)
            return {k: np.asarray(v) for k, v in m.items()}, np.asarray(s)

    def __call__(self, u, key):
        path = self.state_dir / f"{key}.npz" if self.state_dir else None
        if path is not None and path.exists():
            arrays, why = run_state.read_chunk(path, len(u), ("u", "g"))
            if arrays is not None and np.array_equal(arrays["u"], u):
                self.reused += 1
                self.reused_seconds += float(arrays.get("seconds", np.zeros(1))[0])
                return arrays["g"]
            if self.say:
                self.say(f"{path.name}: {why or 'other draws'}; recomputed")
        if self.stop_after is not None and self.computed >= self.stop_after:
            raise KeyboardInterrupt
        t0 = time.perf_counter()
        m, s = self.rollouts(u)
        g = limit_state_of(m, s, self.plan.failure)
        if path is not None:  # (its time: a resumed run's wall times count the batches it reuses)
            run_state.write_chunk(path, {"u": np.asarray(u, float), "g": g,
                                         "seconds": np.full(len(u), time.perf_counter() - t0)})
        self.computed += 1
        return g


# ----------------------------------------------------------------------------- the seed of CE

def search_seed(plan: RareStudy, state_dir=None) -> dict:
    """tabjax worst's projected gradient ascent (studies/worst.py), in the standard normal space
    (members {"u": draws, "z": none}, projected into the ball |u| <= TAIL), on -g from the
    nominal point (u = 0; further starts at small random offsets): the failing iterate nearest
    the origin, if any. Settling time is climbed through its smooth surrogate. Kept in
    ``state_dir`` for a rerun."""
    est = plan.estimator
    path = Path(state_dir) / SEARCH_FILE if state_dir else None
    if path is not None and path.exists():
        arrays, _ = run_state.read_chunk(path, 1, ("point", "found", "rollouts", "wall_s"))
        if arrays is not None:
            return {"point": arrays["point"][0] if bool(arrays["found"][0]) else None,
                    "rollouts": int(arrays["rollouts"][0]), "wall_s": float(arrays["wall_s"][0]), "reused": True}
    t0 = time.perf_counter()
    cfg = dataclasses.replace(plan.cfg, smooth_settling=True,
                              checkpoint_every=max(1, int(math.sqrt(plan.cfg.n_steps))))
    failure = plan.failure
    bounds = failure["spec"] if "spec" in failure else {failure["metric"]: failure["threshold"]}

    def one(u):
        params = plan.params
        for i, x in enumerate(plan.inputs):
            params = set_leaf(params, x.leaf, x.value(u[i]))
        r = rollout(cfg, params)
        smooth = jnp.min(jnp.stack([1.0 - r.metrics[SURROGATE.get(k, k)] / b for k, b in bounds.items()]))
        true = jnp.min(jnp.stack([1.0 - r.metrics[k] / b for k, b in bounds.items()]))
        g = jnp.where(r.status == 0, true, -jnp.inf)
        return -smooth, (g > 0, g)

    def value(x):
        return one(x["u"])

    run = jax.jit(batch.batch(lambda _, member: jax.value_and_grad(value, has_aux=True)(member)))

    def project(x):
        norm = jnp.sqrt(jnp.sum(x["u"] ** 2))
        return {"u": x["u"] * jnp.minimum(1.0, TAIL / jnp.maximum(norm, 1e-30)), "z": x["z"]}

    starts, d = est["search_starts"], plan.dimension
    rng = np.random.default_rng([plan.seed, 4])
    u0 = np.concatenate([np.zeros((1, d)), 0.1 * rng.standard_normal((starts - 1, d))])
    with runtime.float64_scope(cfg.dtype):
        x0 = {"u": jnp.asarray(u0, cfg.dtype), "z": jnp.zeros((starts, 0), cfg.dtype)}
        iterates, _, _, g = projected_ascent(lambda x: run((), x), project, x0, est["search_steps"],
                                             est["search_learning_rate"])
    u = np.asarray(iterates["u"], float).reshape(-1, d)
    g = np.asarray(g, float).ravel()
    fails = np.flatnonzero(g <= 0)
    point = u[fails[np.argmin((u[fails] ** 2).sum(axis=1))]] if fails.size else None
    out = {"point": point, "rollouts": int(g.size), "wall_s": time.perf_counter() - t0, "reused": False}
    if path is not None:
        run_state.write_chunk(path, {"point": (point if point is not None else np.zeros(d))[None],
                                     "found": np.asarray([point is not None]), "rollouts": np.asarray([out["rollouts"]]),
                                     "wall_s": np.asarray([out["wall_s"]])})
    return out


# ----------------------------------------------------------------------------- the study

def estimate(plan: RareStudy, limit_state, bar: bool = False, progress: bool = True) -> dict:
    """Every estimator of the plan's [estimator] methods over ``limit_state``: {"estimates":
    [Estimate], "search": the CE seed's search or None}."""
    est, d = plan.estimator, plan.dimension
    out, search = [], None
    n_ss = est["samples_per_level"]
    totals = {"subset": n_ss * (1 + est["max_levels"]) - int(round(n_ss * est["level_probability"])) * est["max_levels"],
              "cross_entropy": est["ce_samples"] * est["ce_max_iterations"] + est["ce_final_samples"],
              "monte_carlo": est["mc_samples"]}
    for method in est["methods"]:
        reused_before = getattr(limit_state, "reused_seconds", 0.0)
        shown = report_progress.Progress(totals[method], desc=f"{plan.name}: {method} (at most)", enabled=bar)
        with shown:
            def step(n, text):
                if shown.on:
                    shown.set_postfix_str(text)
                    shown.update(n)
                elif progress:
                    say(f"{plan.name}: {method}: {text}")

            if method == "subset":
                e = estimators.subset_simulation(limit_state, d, n_ss, est["level_probability"], plan.seed,
                                                 est["max_levels"], est["proposal_sd"], step)
            elif method == "cross_entropy":
                if search is None and est["search_steps"] > 0:
                    if progress:
                        say(f"{plan.name}: the gradient search for a failing point "
                            f"({est['search_starts']} start(s), {est['search_steps']} steps)")
                    search = search_seed(plan, getattr(limit_state, "state_dir", None))
                start = None if search is None else search["point"]
                e = estimators.cross_entropy(limit_state, d, est["ce_samples"], est["ce_quantile"], plan.seed,
                                             est["ce_max_iterations"], est["ce_final_samples"], start, step)
            else:
                e = estimators.monte_carlo(limit_state, d, est["mc_samples"], plan.seed, est["batch"], step)
        e.wall_s += getattr(limit_state, "reused_seconds", 0.0) - reused_before  # the reused batches' own time
        out.append(e)
    return {"estimates": out, "search": search}


def run(plan: RareStudy, out_dir: Path, bar: bool | None = None, progress: bool = True, stop_after=None) -> dict:
    """The estimates, resumable from OUT/.chunks; writes estimate.json, report.md and figures."""
    start = time.perf_counter()
    out_dir = Path(out_dir)
    files.check_writable(out_dir)
    on = progress and report_progress.enabled(bar)
    with run_state.lock(out_dir):
        run_state.remove_temporaries(out_dir)
        state_dir = out_dir / run_state.STATE_DIR
        state_file = state_dir / run_state.STATE_FILE
        content = {"digest": plan.digest, "kind": "rare"}
        if run_state.read_state(state_file) != content:
            if state_dir.exists():
                for old in state_dir.glob("*.npz"):
                    old.unlink()
            state_dir.mkdir(parents=True, exist_ok=True)
            run_state.write_state(state_file, content)
        g = RolloutLimitState(plan, state_dir, say if progress else None, stop_after)
        result = estimate(plan, g, on, progress)
        if progress and g.reused:
            say(f"{plan.name}: reused {g.reused} finished batch(es) from {state_dir}")
        mpp = estimators.most_probable_point(result["estimates"])
        at_mpp = None
        if mpp is not None:  # every metric of the most probable failure, not only the failure's
            m, status = g.rollouts(np.asarray(mpp[0], float)[None])
            at_mpp = {"status": int(status[0]), **{k: float(v[0]) for k, v in m.items()}}
        wall = time.perf_counter() - start
        payload = summary(plan, result, wall, at_mpp)
        with files.staged_output(out_dir) as stage:
            files.write_json(stage / "estimate.json", payload)
            files.write_text(stage / "report.md", rare_report.report_markdown(plan, payload))
            rare_report.figures(stage, plan, result["estimates"], payload)
    return {"payload": payload, "wall_s": wall}


def summary(plan: RareStudy, result: dict, wall: float, at_mpp=None) -> dict:
    """estimate.json: the manifest, each estimate, the most probable failure point (with
    ``at_mpp``, its rollout's metrics and status) and what plain Monte Carlo would need for the
    same coefficient of variation."""
    ests = result["estimates"]
    mpp = estimators.most_probable_point(ests)
    rows = []
    for e in ests:
        row = e.summary()
        if e.probability is not None and e.cov:
            row["plain_mc_rollouts_same_cov"] = estimators.plain_mc_rollouts(e.probability, e.cov)
            row["rollouts_fraction_of_plain_mc"] = e.rollouts / row["plain_mc_rollouts_same_cov"]
        rows.append(row)
    point = None
    if mpp is not None:
        u, g = mpp
        point = {"u": u.tolist(), "distance": float(np.sqrt((u ** 2).sum())), "g": g,
                 "inputs": {x.column: float(np.asarray(x.value(np.asarray(u[i])))) for i, x in enumerate(plan.inputs)},
                 "metrics": at_mpp}
    search = result.get("search")
    return {"name": plan.name, "source": plan.source, "digest": plan.digest, "seed": plan.seed, "quick": plan.quick,
            "description": plan.description, "controller": plan.controller,
            "experiment": plan.definition.get("base", {}).get("experiment"),
            "final_time_s": float(plan.params.timing.final_time_s), "dtype": plan.cfg.dtype,
            "inputs": [dataclasses.asdict(x) for x in plan.inputs], "failure": plan.failure,
            "estimator": plan.estimator, "estimates": rows, "most_probable_failure": point,
            "search": None if search is None else {"found_failure": search["point"] is not None,
                                                   "point_u": None if search["point"] is None else search["point"].tolist(),
                                                   "rollouts_with_gradient": search["rollouts"],
                                                   "wall_s": search["wall_s"]},
            "wall_s": wall, "components": registry.provenance()}


def main(argv=None):
    """Entry point of ``python -m tabjax.rare``."""
    kind = "rare-event study"
    started = definition_command.start(definition_command.parser(
        "rare", kind, "results/rare/<NAME>", "seed of every draw", __doc__.splitlines()[0]), argv, "rare", kind)
    if started is None:
        return
    args = started.args
    plan = resolve(args.name, quick=started.quick, overrides=started.overrides, seed=args.seed)
    out_dir = definition_command.output_directory(args.out, DEFAULT_OUT / plan.name)
    result = run(plan, out_dir, bar=args.progress)
    for row in result["payload"]["estimates"]:
        print(rare_report.estimate_line(row))
    print(f"wrote {out_dir}/estimate.json, report.md and figures in {result['wall_s']:.0f} s")


if __name__ == "__main__":   # the same as `tabjax rare`: the process configured first
    sys.exit(cli.run_command("rare", sys.argv[1:]))
