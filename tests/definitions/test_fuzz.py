"""Fuzzing the definition files with Hypothesis (issue "Reliability", part 7).

Every file kind (the sweeps, ``tune_*.toml``, ``worst_*.toml``, ``margins.toml``) is resolved
in-process, from

- the shipped files, mutated: keys deleted or renamed, values replaced by generated junk (wrong
  types, non-finite and out-of-range numbers, huge sizes, unicode, empty tables and lists, TOML
  dates and times, deep nesting), unknown keys added;
- the shipped files with one or two numbers changed (negated, scaled, non-finite), which stay
  well formed and so reach the parameter checks;
- small files generated from the schema's own keys (mostly plausible values, some junk);
- any text at all;

each with generated ``--set`` overrides read by :func:`tabjax.definitions._reading.parse_set`,
and with and without ``--quick``. Resolving validates, builds parameters and draws coordinates
but compiles nothing, so thousands of cases take seconds.

The property: every outcome is a successful resolve or a :class:`~tabjax.errors.UsageError`
(what ``tabjax.cli.main_wrapper`` prints as ``tabjax: error: ...``, exit status 2) whose message
is one line naming the file (or ``--set``); never another exception, and never a draw of more
coordinates than the caps of :mod:`tabjax.definitions._schema` allow (every draw is checked).

A successful resolve is not a pass by itself: the resolved definition's echo (the definition as
the manifests write it, with the overrides applied) must give the same digest, as JSON and as a
TOML file resolved again, and every leaf it sets must exist in the parameters each program runs
on, hold the value the file gave it, and be in the simulator's range. A sample of the generated
sweeps that resolve (``test_generated_sweeps_run_end_to_end``) runs from the command line with
``--quick``: a result, or one error line with exit status 2.

The cases are derandomized (the same in every run; the end-to-end sample drawn from a fixed
seed) and no Hypothesis database is written. The
crashes the fuzzing found are explicit regression examples (``REGRESSIONS``, at the end).
"""
from __future__ import annotations

import atexit
import copy
import csv
import datetime
import json
import math
import shutil
import tempfile
import tomllib
from pathlib import Path

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st
from hypothesis.configuration import set_hypothesis_home_dir

import tabjax as tj
from tabjax.definitions import _axes as axes, _reading as reading, _schema as schema
from tabjax.definitions import _margins as margins_def
from tabjax.definitions import _sweep as sweep_def
from tabjax.definitions import _tune as tune_def
from tabjax.definitions import _worst as worst_def
from tabjax.errors import UsageError
from tabjax.model import controllers, frictions, _references as references
from tabjax.sim import _experiments as experiments, _integrators as integrators
from tabjax.sim._loop import DTYPES
from tabjax.sim._validation import validate_params

from cli_helpers import run_command
from definition_files import toml_document, toml_value

_DIR = Path(tempfile.mkdtemp(prefix="tabjax-fuzz-"))
atexit.register(shutil.rmtree, _DIR, ignore_errors=True)
set_hypothesis_home_dir(_DIR / "hypothesis")  # its caches too (not only the database) stay out of the repo
FUZZ = settings(deadline=None, derandomize=True, database=None, print_blob=False,
                suppress_health_check=list(HealthCheck))

# ----------------------------------------------------------------------------- the cases

FILE_NAMES = {"sweep": "fuzz.toml", "tune": "tune_fuzz.toml", "worst": "worst_fuzz.toml", "margins": "margins_fuzz.toml"}
RESOLVE = {
    "sweep": lambda path, overrides, quick: sweep_def.resolve(str(path), overrides=overrides, quick=quick),
    "tune": lambda path, overrides, quick: tune_def.resolve(str(path), overrides=overrides, quick=quick),
    "worst": lambda path, overrides, quick: worst_def.resolve(str(path), overrides=overrides, quick=quick),
    "margins": lambda path, overrides, quick: margins_def.resolve(path, overrides=overrides, quick=quick),
}
CASES = {"count": 0, "resolved": 0}
DRAWN: list = []   # the size of every draw of coordinates (axes.sample), in the order drawn


@pytest.fixture(autouse=True)
def draws_within_the_caps(monkeypatch):
    """Every draw of coordinates a resolve makes is of at most MAX_POINTS values: a huge size is
    refused when read, never attempted (the sizes drawn are recorded in DRAWN)."""
    real = axes.sample

    def sample(ax, rng, n):
        assert 0 < n <= schema.MAX_POINTS, f"a draw of {n} coordinates"
        DRAWN.append(n)
        return real(ax, rng, n)

    monkeypatch.setattr(axes, "sample", sample)
    DRAWN.clear()


def outcome(kind: str, definition, items=(), quick: bool = False, text: str | bytes | None = None) -> str:
    """Resolve a definition of ``kind`` (a dict, or the raw file content ``text``) with ``--set``
    items: "ok" (and the resolved definition's invariants hold: :func:`check_resolved`), or the
    message of a clean one-line UsageError; anything else fails the test."""
    return resolved(kind, definition, items, quick, text)[0]


def resolved(kind: str, definition, items=(), quick: bool = False, text: str | bytes | None = None):
    """(:func:`outcome`'s answer, the resolved definition or None)."""
    CASES["count"] += 1
    path = _DIR / FILE_NAMES[kind]
    content = toml_document(definition) if text is None else text
    path.write_bytes(content if isinstance(content, bytes) else content.encode("utf-8"))
    try:
        plan = RESOLVE[kind](path, reading.parse_set(list(items)), quick)
    except UsageError as exc:
        result = str(exc)
        assert result and len(result.splitlines()) == 1 and "\n" not in result, repr(result)
        assert str(path) in result or result.startswith("--set"), result
        return result, None
    CASES["resolved"] += 1
    check_resolved(kind, plan, quick)
    return "ok", plan


# ----------------------------------------------------------------------------- what a resolve must give

DEG = math.pi / 180.0
CATEGORICAL_LEAVES = set(schema.CATEGORICAL) | {"experiment"}


def digest_of(kind: str, plan) -> str:
    """The digest a resolved definition carries (the margins plan carries none: its definition's)."""
    return reading.digest(plan.definition, plan.quick) if kind == "margins" else plan.digest


def check_resolved(kind: str, plan, quick: bool) -> None:
    """The invariants of a resolved definition: its echo gives its digest back, as JSON (what the
    manifests write) and as a file resolved again; every leaf it sets exists, holds its value
    and is in range."""
    assert plan.quick is quick
    echo = json.loads(json.dumps(plan.definition, default=str))   # the manifests' "definition"
    assert reading.digest(echo, quick) == digest_of(kind, plan)
    path = _DIR / FILE_NAMES[kind].replace("fuzz", "echo")
    path.write_text(toml_document(plan.definition))
    again = RESOLVE[kind](path, (), quick)   # the overrides are in the echo: none given again
    assert digest_of(kind, again) == digest_of(kind, plan) and again.definition == plan.definition
    for controller, params, assignments in programs(kind, plan):
        check_leaves(kind, plan.definition, controller, params, assignments)


def programs(kind: str, plan):
    """(controller, parameters, [(leaf, values per rollout)]) of every program the plan runs."""
    if kind == "sweep":
        return [(job.controller, job.params, job.assignments) for job in plan.jobs]
    if kind == "tune":
        return [(plan.controller, plan.params, plan.train), (plan.controller, plan.params, plan.heldout)]
    if kind == "worst":
        return [(p.controller, params, [(leaf, np.array([box.lo, box.hi])) for box in plan.uset.axes
                                        for leaf in box.leaves])
                for p in plan.problems for params in (p.params, p.params64)]
    # margins: every candidate starts from the base with [base.set]'s leaves on it, through the
    # stages those leaves turn on (a drive-aware TDE's fixed drive)
    from tabjax.definitions import _margins as margins_def, _schema as schema

    return [(c, schema.apply_fixed("base.set", tj.build(plan.experiments[0], c, plan.settings[c],
                                                        channel=margins_def.fixed_stages(plan.fixed.get(c, {})) or None)[1],
                                   plan.fixed.get(c, {})),
             []) for c in plan.controllers]


def fixed_leaves(definition: dict, controller: str) -> dict:
    """The fixed leaves of ``[base.set]`` that apply to ``controller``, written independently of
    the resolver: nested tables flattened to dotted keys, a controller's own table over the
    common leaves."""
    def flat(table, prefix=""):
        for key, value in table.items():
            if isinstance(value, dict):
                yield from flat(value, f"{prefix}{key}.")
            else:
                yield f"{prefix}{key}", value
    pairs = dict(flat((definition.get("base") or {}).get("set") or {}))
    names = set(controllers.CONTROLLERS)
    common = {k: v for k, v in pairs.items() if k.split(".")[0] not in names}
    own = {k.split(".", 1)[1]: v for k, v in pairs.items() if k.split(".")[0] == controller}
    return {**common, **own}


def internal(leaf: str, value, params):
    """A degree alias's path and value in radians (``*_deg`` -> ``*_rad``, ``*_deg_s`` -> ``*_rad_s``),
    unless the path as written is a leaf itself (the fuzzy sets' widths are in degrees)."""
    try:
        tj.get_leaf(params, leaf)
        return leaf, value
    except ValueError:
        pass
    for alias, unit in (("_deg_s", "_rad_s"), ("_deg", "_rad")):
        if leaf.endswith(alias):
            return leaf[: -len(alias)] + unit, np.asarray(value, float) * DEG
    return leaf, value


def check_leaves(kind: str, definition: dict, controller: str, params, assignments) -> None:
    """Every fixed leaf exists in the program's parameters and holds the file's value; every
    swept leaf exists, gets finite values, and the parameters with them are in range."""
    for leaf, value in fixed_leaves(definition, controller).items():
        path, value = internal(leaf, value, params)
        node = tj.get_leaf(params, path)           # exists (a ValueError names a missing leaf)
        if leaf not in CATEGORICAL_LEAVES:
            np.testing.assert_allclose(np.asarray(node, float), np.asarray(value, float), rtol=1e-12, atol=0,
                                       err_msg=f"{kind}: base.set.{leaf} of {controller}")
    validate_params(params)                          # the base, as built, in range
    batched = params
    for leaf, values in assignments:
        tj.get_leaf(params, leaf)
        arrays = [np.asarray(x) for x in jax.tree_util.tree_leaves(values)]
        assert all(np.all(np.isfinite(x)) for x in arrays if x.dtype.kind == "f"), (leaf, values)
        batched = tj.set_leaf(batched, leaf, values)
    validate_params(batched)                         # every rollout's values in range


def shipped_files(kind: str) -> dict:
    """Shipped definitions of a kind -> their content."""
    table = {"margins": margins_def.DEFINITION} if kind == "margins" else reading.shipped(kind)
    return {name: tomllib.loads(Path(path).read_text()) for name, path in table.items()}


SHIPPED = {kind: shipped_files(kind) for kind in RESOLVE}

# ----------------------------------------------------------------------------- strategies

CONTROLLERS = list(controllers.CONTROLLERS)
EXPERIMENTS = list(experiments.EXPERIMENTS)
LEAVES = ["plant.m", "plant.E", "plant.D", "plant.L", "nominal.m", "nominal.E", "friction.amplitude",
          "friction.frequency_rad_s", "friction.offset", "friction.scale", "friction.family", "friction.cos_N",
          "disturbance.magnitude", "reference.target_rad", "reference.target_deg", "reference.kind", "gains.a",
          "gains.b", "gains.kp", "gains.boundary_layer", "gains.fuzzy.alpha_sigma_deg", "gains.fuzzy.alpha_centres_deg",
          "sensor.accel_measurement", "sensor.key", "sensor.rate_noise_std_rad_s", "friction.random_smooth.key",
          "initial.alpha_rad", "initial.alpha_deg", "timing.control_period_s", "limits.alpha_max_rad",
          "actuator.gain", "actuator.delay_steps", "experiment", "gains", "plant", "plant.mm", "nope.x", ""]
NAMES = (CONTROLLERS + EXPERIMENTS + list(frictions.MODELS) + list(references.MODELS) + list(DTYPES)
         + list(integrators.INTEGRATORS) + ["sampled", "continuous", "ideal", "backward_difference", "product",
                                            "zip", "itae", "iae", "ise", "overshoot_deg", "cosine", "constant",
                                            "auto", "forward", "reverse", "fourier"]
         + [m.name for m in margins_def.MARGINS] + LEAVES + ["", " ", "\n", "é", "\u2028", "🙂", "a\x00b", "NaN"])
KEY_NAMES = sorted(set(sweep_def.TOP_KEYS) | set(schema.BASE_KEYS) | set(schema.SETTINGS_KEYS) | set(axes.AXIS_KEYS)
                   | set(tune_def.TOP_KEYS) | set(tune_def.OPTIMIZER_KEYS) | set(tune_def.OBJECTIVE_KEYS)
                   | set(worst_def.TOP_KEYS) | set(worst_def.FUNCTION_KEYS) | set(worst_def.SEARCH_KEYS)
                   | set(margins_def.TOP_KEYS) | set(margins_def.SPEC_KEYS) | set(sweep_def.QUICK_DEFAULTS)
                   | set(CONTROLLERS) | {"gains.a", "plant.m", "", "\n", "ключ", "a.b", " "})

# sizes and numbers: small, or beyond every cap (never just under one: that would be a real,
# and slow, resolve of millions of draws)
HUGE_INTS = [10**7 + 1, 10**8 + 1, 10**9, 10**12, 10**18, 2**63 - 1, -2**63, 2**64, 10**400, -10**400, 10**4000]
SPECIAL_FLOATS = [0.0, -0.0, 5e-324, 1e-300, 1e-9, 0.5, 1.0, 2.0, 1e6, 1e300, 1.7976931348623157e308,
                  math.inf, -math.inf, math.nan]
small_ints = st.integers(-3, 12)
ints = st.one_of(small_ints, st.sampled_from(HUGE_INTS), st.integers(min_value=10**8), st.integers(max_value=-4))
floats = st.one_of(st.sampled_from(SPECIAL_FLOATS), st.floats(-10.0, 10.0), st.floats())
texts = st.one_of(st.sampled_from(NAMES), st.text(st.characters(codec="utf-8"), max_size=8))
dates = st.one_of(st.dates(), st.times(), st.datetimes(),
                  st.datetimes(timezones=st.just(datetime.timezone.utc)))
keys = st.one_of(st.sampled_from(KEY_NAMES), st.text(st.characters(codec="utf-8"), max_size=6))
scalars = st.one_of(ints, floats, st.booleans(), texts, dates)
junk = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(keys, inner, max_size=3),
                    max_leaves=6)
DEEP = [[0]]
for _ in range(38):
    DEEP = [DEEP]
specials = st.one_of(st.sampled_from(HUGE_INTS + SPECIAL_FLOATS + [True, "", [], {}, [{}], "1.0", -1, 0, DEEP]))


def mostly(good, bad=None, odds: int = 25):
    """``good``, and one time in ``odds`` ``bad`` (default: junk)."""
    bad = junk if bad is None else bad  # (not at 0: Hypothesis draws the simplest choice more often)
    return st.integers(0, odds - 1).flatmap(lambda i: bad if i == odds // 2 else good)


def one_of_names(valid, odds: int = 25):
    """One of ``valid``, sometimes a near miss or junk."""
    return mostly(st.sampled_from(list(valid)), st.one_of(texts, junk), odds)


def one_of_keys(valid, odds: int = 25):
    """A key: one of ``valid``, sometimes another key."""
    return mostly(st.sampled_from(list(valid)), keys, odds)


# plausible values (the generated files get deep into the resolvers); the bad ones are rarer
numbers = mostly(st.one_of(st.integers(0, 6), st.floats(0.0, 10.0)),
                 st.sampled_from(SPECIAL_FLOATS + HUGE_INTS[:4] + [-1, -2.5]), 10)
positives = mostly(st.one_of(st.floats(1e-6, 5.0), st.sampled_from([1e-5, 2e-5, 1e-4, 0.5, 2.0])),
                   st.sampled_from([0.0, -1.0, 1e-300, 1e6, 1e300, math.nan, math.inf, 10**400]), 10)
sizes = mostly(st.integers(1, 6), st.sampled_from([0, -1, 10**7 + 1, 10**9, 10**12, 10**400, 2.5, True, "3"]), 10)
seeds = mostly(st.integers(0, 9), st.sampled_from([-1, 10**400, 1.5]))
names = st.sampled_from(NAMES)


@st.composite
def table(draw, spec: dict, p: float = 0.5, required=()) -> dict:
    """A table with some of ``spec``'s keys (key -> strategy; those in ``required`` nearly
    always), sometimes one unknown key."""
    out = {key: draw(strategy) for key, strategy in spec.items()
           if draw(st.floats(0, 1)) < (0.97 if key in required else p)}
    if draw(st.integers(0, 39)) == 20:
        out[draw(keys)] = draw(junk)
    return out


settings_tables = table({"control_period_s": positives, "plant_step_s": positives,
                         "integrator": one_of_names(integrators.INTEGRATORS),
                         "loop": one_of_names(["sampled", "continuous"]), "startup_steps": sizes,
                         "startup_growth": mostly(st.floats(1.001, 2.0), st.one_of(numbers, st.floats(0.5, 2.5)), 4)}, 0.4)
leaf_values = st.one_of(numbers, names, st.lists(numbers, max_size=3))
base_tables = table({
    "experiment": one_of_names(EXPERIMENTS),
    "final_time_s": mostly(st.floats(0.01, 3.0), st.sampled_from([0, -1, 1e6, 1e300, 1e-300, math.nan, 10**400]), 6),
    "dtype": one_of_names(DTYPES), "accel_measurement": one_of_names(["ideal", "backward_difference"]),
    "reference": one_of_names(references.MODELS), "friction": one_of_names(frictions.MODELS),
    "sensor_noise": mostly(st.booleans()), "disturbance": mostly(st.booleans()),
    "settings": mostly(st.dictionaries(one_of_keys(CONTROLLERS), mostly(settings_tables), max_size=2)),
    "set": mostly(st.dictionaries(st.sampled_from(LEAVES + ["afsmc.gains.a", "pid.gains.kp", "lqr.gains.r"]),
                                  mostly(leaf_values), max_size=2)),
}, 0.3)
table_values = st.dictionaries(st.sampled_from(LEAVES), st.one_of(numbers, names), max_size=2)
SAMPLER_ARGS = {
    "values": st.lists(st.one_of(numbers, names), min_size=1, max_size=4) | st.lists(table_values, max_size=3),
    "choice": st.lists(st.one_of(numbers, names), min_size=1, max_size=4) | st.lists(table_values, max_size=3),
    "linspace": st.tuples(numbers, numbers, sizes).map(list),
    "logspace": st.tuples(numbers, numbers, sizes).map(list),
    "keys": mostly(st.just(True), st.sampled_from([False, 1, "true"]), 4),
}


@st.composite
def axis_tables(draw, samplers=axes.SAMPLERS):
    """An [[axis]] table: usually a leaf and one sampler with plausible arguments."""
    ax = {}
    if draw(st.integers(0, 9)):
        ax["leaf"] = draw(mostly(st.sampled_from(LEAVES) | st.lists(st.sampled_from(LEAVES), min_size=1, max_size=2)))
    for _ in range(draw(st.sampled_from([1] * 8 + [0, 2]))):
        sampler = draw(st.sampled_from(samplers))
        ax[sampler] = draw(mostly(SAMPLER_ARGS.get(sampler, st.tuples(numbers, numbers).map(list))))
    ax.update(draw(table({"relative": mostly(st.booleans()), "count": sizes, "name": texts,
                          "labels": st.lists(texts, max_size=3)}, 0.25)))
    return ax


axis_lists = st.lists(axis_tables(), max_size=3)
description = mostly(st.text(max_size=20))
controller_lists = mostly(st.lists(st.sampled_from(CONTROLLERS), min_size=1, max_size=3),
                          st.one_of(st.just([]), st.just(["pdi"]), junk))
random_axes = st.lists(axis_tables(axes.RANDOM_SAMPLERS), max_size=2)
metric_lists = lambda metrics: mostly(st.lists(one_of_names(metrics), max_size=2))  # noqa: E731
MARGIN_NAMES = [m.name for m in margins_def.MARGINS]

GENERATED = {
    "sweep": st.builds(lambda d, parts: ({k: v for k, v in d.items() if k != "axis"} if parts and "part" in d
                                         else {k: v for k, v in d.items() if k != "part"}), table({
        "description": description, "controllers": controller_lists, "seed": seeds,
        "combine": one_of_names(["product", "zip"]), "count": sizes,
        "groups": st.lists(st.one_of(texts, st.sampled_from(LEAVES)), max_size=2), "base": base_tables,
        "axis": axis_lists,
        "part": st.lists(table({"name": texts, "axis": axis_lists, "combine": one_of_names(["product", "zip"]),
                                "count": sizes}, 0.6, required=("axis",)), max_size=2),
        "figures": table({"heatmaps": mostly(st.lists(st.lists(st.sampled_from(LEAVES), max_size=3), max_size=2)),
                          "metrics": mostly(st.lists(st.sampled_from(list(worst_def.METRICS) + ["status"]), max_size=3))}),
        "quick": table({"final_time_s": numbers, "count": sizes, "max_points": sizes}),
    }, 0.5, required=("description",)), st.booleans()),
    "tune": table({
        "description": description, "controller": one_of_names(CONTROLLERS), "seed": seeds, "base": base_tables,
        "train": table({"count": sizes, "seed": seeds, "axis": random_axes}, 0.7, required=("count",)),
        "heldout": table({"count": sizes, "seed": seeds, "axis": random_axes}, 0.5),
        "objective": table({k: (one_of_names(tune_def.METRICS) if k == "metric" else mostly(st.floats(0, 1), numbers, 4))
                            for k in tune_def.OBJECTIVE_KEYS}, 0.3),
        "params": table({"tune": mostly(st.lists(st.sampled_from(["gains.a", "gains.b", "gains.kp", "gains.c"]
                                                                 + list(tune_def.FUZZY_LEAVES)), min_size=1, max_size=3)),
                         "fuzzy": mostly(st.booleans())}, 0.8, required=("tune",)),
        "optimizer": table({"steps": sizes, "learning_rate": positives, "clip_norm": positives, "checkpoint_every": sizes,
                            "schedule": one_of_names(["cosine", "constant"]),
                            "gradient": one_of_names(tune_def.GRADIENT_MODES)}, 0.4),
        "random_search": table({"log_range": mostly(st.lists(numbers, min_size=2, max_size=2))}),
        "quick": table({"final_time_s": numbers, "train_count": sizes, "heldout_count": sizes, "steps": sizes}),
    }, 0.5, required=("description", "params")),
    "worst": table({
        "description": description, "controllers": controller_lists, "seed": seeds,
        "base": st.builds(lambda b, fourier: {**b, "friction": "fourier"} if fourier else b, base_tables, st.booleans()),
        "axis": st.lists(axis_tables(("uniform", "loguniform", "uniform", "loguniform", "normal", "linspace")), max_size=3),
        "function": table({"leaf": one_of_names(["friction", "friction.x", "plant", "plant.m"]),
                           "radius_N": numbers, "bandwidth_rad_s": numbers, "terms": sizes}),
        "objective": table({"metric": one_of_names(worst_def.METRICS)}),
        "search": table({"starts": sizes, "steps": sizes, "learning_rate": positives, "checkpoint_every": sizes}),
        "sensitivity": table({"count": sizes, "metrics": metric_lists(worst_def.METRICS)}),
        "spec": table({"settling_time_s": numbers, "overshoot_deg": numbers,
                       "afsmc": table({"final_error_deg": numbers})}),
        "quick": table({"final_time_s": numbers, "starts": sizes, "steps": sizes, "count": sizes}),
    }, 0.5, required=("description", "axis")),
    "margins": table({
        "description": description, "controllers": controller_lists,
        "experiments": mostly(st.lists(one_of_names(EXPERIMENTS), min_size=1, max_size=3)),
        "base": table({"final_time_s": mostly(st.floats(0.01, 3.0), st.sampled_from([0, math.nan, 1e300])),
                       "dtype": one_of_names(DTYPES),
                       "settings": st.dictionaries(one_of_keys(CONTROLLERS), settings_tables, max_size=2),
                       "set": st.dictionaries(st.sampled_from(LEAVES), leaf_values, max_size=2)}, 0.4),
        "spec": table({"settling_time_s": numbers, "overshoot_deg": numbers, "final_error_deg": numbers,
                       "pid": table({"overshoot_deg": numbers})}, 0.3),
        "search": table({"points": mostly(st.integers(2, 6), sizes, 5), "rounds": sizes}),
        "sampled": st.dictionaries(one_of_keys(CONTROLLERS),
                                   mostly(table({"control_period_s": positives, "plant_step_s": positives,
                                                 "integrator": one_of_names(integrators.INTEGRATORS),
                                                 "final_time_s": numbers}, 0.6)), max_size=2),
        "limits": st.dictionaries(one_of_keys(MARGIN_NAMES), mostly(st.one_of(numbers, sizes)), max_size=2),
        "lyapunov": table({"eta": numbers, "after_s": numbers}),
        "check": table({"tolerance": numbers}),
        "margins": mostly(st.lists(one_of_names(MARGIN_NAMES), max_size=3)),
        "quick": table({"rounds": sizes, "final_time_s": numbers}),
    }, 0.5),
}


def nodes(tree, path=()):
    """(path, value) of every node below ``tree`` (keys of tables, indices of lists)."""
    items = tree.items() if isinstance(tree, dict) else enumerate(tree) if isinstance(tree, list) else ()
    for key, value in items:
        yield path + (key,), value
        yield from nodes(value, path + (key,))


def at(tree, path):
    for key in path:
        tree = tree[key]
    return tree


@st.composite
def renumbered(draw, original: dict) -> dict:
    """``original`` with one or two of its numbers replaced by other numbers (negated, scaled, a
    special value): the file stays well formed, so the cases reach the parameter checks."""
    d = copy.deepcopy(original)
    for _ in range(draw(st.integers(1, 2))):
        numeric = [p for p, v in nodes(d) if isinstance(v, (int, float)) and not isinstance(v, bool)]
        path = draw(st.sampled_from(numeric))
        parent, key = at(d, path[:-1]), path[-1]
        value = parent[key]
        parent[key] = draw(st.one_of(st.just(-value), scaled(value),
                                     st.sampled_from(SPECIAL_FLOATS + [0, -1, 2, 10**7 + 1, 10**9])))
    return d


def scaled(value):
    """``value`` times a factor: a float by any, an integer (a size, perhaps) by a small one or by
    10^9 (past every cap: a real resolve of millions of draws would be slow, not wrong)."""
    if isinstance(value, int):
        return st.sampled_from([0, 2, 3, 10**9]).map(lambda f: value * f)
    return st.sampled_from([1e-300, 1e-6, 0.5, 3.0, 1e3, 1e6, 1e300]).map(lambda f: value * f)


@st.composite
def mutated(draw, original: dict) -> dict:
    """``original`` with one to three mutations: a key deleted, renamed or added, a value replaced
    by junk, a special number or an empty table or list, a number negated or scaled (the same
    type, so the definition often stays well formed and reaches the parameter checks)."""
    d = copy.deepcopy(original)
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p, _ in nodes(d)]
        op = draw(st.sampled_from(["delete", "replace", "replace", "special", "special", "add", "rename", "empty",
                                   "negate", "scale"]))
        if op in ("negate", "scale"):
            numeric = [p for p, v in nodes(d) if isinstance(v, (int, float)) and not isinstance(v, bool)]
            if numeric:
                path = draw(st.sampled_from(numeric))
                parent, key = at(d, path[:-1]), path[-1]
                parent[key] = -parent[key] if op == "negate" else draw(scaled(parent[key]))
                continue
            op = "replace"
        if op == "add" or not paths:
            tables = [()] + [p for p, v in nodes(d) if isinstance(v, dict)]
            at(d, draw(st.sampled_from(tables)))[draw(keys)] = copy.deepcopy(draw(junk))
            continue
        path = draw(st.sampled_from(paths))
        parent, key = at(d, path[:-1]), path[-1]
        if op == "delete":
            del parent[key]
        elif op == "replace":
            parent[key] = copy.deepcopy(draw(junk))   # (drawn values may be shared between cases)
        elif op == "special":
            parent[key] = copy.deepcopy(draw(specials))
        elif op == "empty":
            parent[key] = copy.deepcopy(draw(st.sampled_from([{}, [], "", [{}], [[]]])))
        elif isinstance(parent, dict):  # rename: the same value under another (known or junk) key
            parent[draw(keys)] = parent.pop(key)
    return d


@st.composite
def set_items(draw, d: dict, counts=(0, 0, 1, 2)) -> list:
    """Zero to two ``--set KEY=VALUE`` strings: keys of the file (dotted, or an axis by its
    leaf), schema keys or junk; values TOML (any junk) or raw text; sometimes malformed."""
    dotted = [".".join(p) for p, _ in nodes(d) if all(isinstance(k, str) for k in p)]
    axis_keys = [f"axis.{ident}.{field}" for _, ax in reading.axis_tables(d) for ident in reading.axis_ids(ax)
                 for field in ("linspace", "count", "values", "relative", "uniform", "leaf")]
    known = ["seed", "base.final_time_s", "base.set.afsmc.gains.a", "base.settings.afsmc.plant_step_s",
             "axis.friction.amplitude.linspace", "quick.max_points", "optimizer.steps", "search.starts",
             "search.points", "limits.delay_s", "margins", "base.set.plant.m", "count", "seed.x"]
    items = []
    for _ in range(draw(st.sampled_from(counts))):
        key = draw(st.one_of(st.sampled_from(dotted + axis_keys + known), keys))
        value = draw(st.one_of(numbers.map(toml_value), junk.map(toml_value), specials.map(toml_value),
                               st.text(max_size=6)))
        items.append(draw(st.sampled_from([f"{key}={value}"] * 12 + [key, f"={value}", f"{key}="])))
    return items


# ----------------------------------------------------------------------------- the properties

def _shipped(kind):
    return st.sampled_from(sorted(SHIPPED[kind])).map(lambda name: SHIPPED[kind][name])


@pytest.mark.slow
@pytest.mark.parametrize("kind,cases", [("sweep", 500), ("tune", 300), ("worst", 300), ("margins", 300)])
def test_mutated_shipped_files(kind, cases):
    @settings(FUZZ, max_examples=cases)
    @given(data=st.data())
    def run(data):
        definition = data.draw(_shipped(kind).flatmap(mutated))
        outcome(kind, definition, data.draw(set_items(definition)), data.draw(st.booleans()))

    run()


@pytest.mark.slow
@pytest.mark.parametrize("kind,cases", [("sweep", 200), ("tune", 100), ("worst", 100), ("margins", 100)])
def test_renumbered_shipped_files(kind, cases):
    @settings(FUZZ, max_examples=cases)
    @given(data=st.data())
    def run(data):
        definition = data.draw(_shipped(kind).flatmap(renumbered))
        outcome(kind, definition, (), data.draw(st.booleans()))

    run()


@pytest.mark.slow
@pytest.mark.parametrize("kind,cases", [("sweep", 250), ("tune", 150), ("worst", 150), ("margins", 150)])
def test_generated_files(kind, cases):
    @settings(FUZZ, max_examples=cases)
    @given(data=st.data())
    def run(data):
        definition = data.draw(GENERATED[kind])
        outcome(kind, definition, data.draw(set_items(definition, (0, 0, 0, 1))), data.draw(st.booleans()))

    run()


@pytest.mark.parametrize("kind", list(RESOLVE))
def test_set_overrides_of_shipped_files(kind):
    @settings(FUZZ, max_examples=100)
    @given(data=st.data())
    def run(data):
        definition = data.draw(_shipped(kind))
        outcome(kind, definition, data.draw(set_items(definition)), data.draw(st.booleans()))

    run()


@settings(FUZZ, max_examples=100)
@given(text=st.text(max_size=40), kind=st.sampled_from(list(RESOLVE)))
def test_any_text_is_a_clean_outcome(text, kind):
    """Not even TOML: any text, read as a definition file."""
    outcome(kind, None, (), False, text=text)


def test_shipped_files_round_trip():
    """The shipped files, written back by the fuzzer's TOML writer, still resolve."""
    for kind, table in SHIPPED.items():
        for definition in table.values():
            assert outcome(kind, definition) == "ok"


# ----------------------------------------------------------------------------- regressions

# What the fuzzing found, each now one line naming the key and what is allowed: crashes (a
# traceback instead of the one line: the exception each raised is in the comments), messages of
# two lines, huge sizes attempted (a MemoryError after seconds, or a run that could not end), and
# bad values taken that the studies would have failed on later. As (label, kind, shipped file,
# --set items, file content instead of a shipped file, what the message must say). HUGE does not
# fit a float; LONG has more digits than Python reads.
HUGE = str(10**400)
LONG = "1" + "0" * 5000
MAX_FLOAT = "1.7976931348623157e308"
REGRESSIONS = [
    # reading: ValueErrors that escaped the reader
    ("integer of 5001 digits in a file", "sweep", None, [], f'description = "x"\nseed = {LONG}\n',
     "not valid TOML: Exceeds the limit (4300 digits)"),
    ("integer of 5001 digits in --set", "sweep", "friction_grid", [f"seed={LONG}"], None,
     "--set seed: cannot read the value"),
    ("a file that is not UTF-8", "margins", None, [], b'description = "\xff\xfe"\n', "not valid TOML: not UTF-8"),
    ("--set value of two TOML lines", "sweep", "friction_grid", ["seed=1\nx = 2"], None, "must be one TOML value"),
    # RecursionError: nesting deeper than the parser's (or the copy's) stack
    ("lists nested 2000 deep in a file", "tune", None, [], 'description = "x"\nseed = ' + "[" * 2000 + "]" * 2000,
     "not a definition: lists or tables nested more than 32 deep"),
    ("lists nested 2000 deep in --set", "worst", "step", ["seed=" + "[" * 2000 + "]" * 2000], None,
     "--set seed: the value nests lists or tables more than 32 deep"),
    ("a --set key 2000 tables deep", "sweep", "friction_grid", ["base.set." + ".".join(["a"] * 2000) + "=1"], None,
     "--set: the overrides nest tables more than 32 deep"),
    ("a line break in a --set key", "sweep", "friction_grid", ["axis.no\nsuch.linspace=[0, 1, 2]"], None,
     "--set axis.no\\nsuch.linspace: no axis"),
    # OverflowError: integers too large for a float
    ("huge integer as a linspace bound", "sweep", "friction_grid", [f"axis.friction.amplitude.linspace=[0, {HUGE}, 4]"],
     None, "axis[0].linspace: values must be finite numbers"),
    ("huge integer as a lognormal sigma", "sweep", "monte_carlo", [f"axis.plant.m.lognormal=[1, {HUGE}]"], None,
     "axis[3].lognormal: values must be finite numbers"),
    ("huge integer as a plant step", "sweep", "gains", [f"base.settings.afsmc.plant_step_s=-{HUGE}"], None,
     "base.settings.afsmc.plant_step_s: must be a finite number > 0, got -an integer of 401 digits"),
    ("huge integer as the horizon", "tune", "afsmc", [f"base.final_time_s=-{HUGE}"], None,
     "base.final_time_s: must be a finite number > 0"),
    ("huge integer as a bound of the box", "worst", "step", [f"axis.friction.offset.uniform=[-1, {HUGE}]"], None,
     "axis[4].uniform: values must be finite numbers"),
    ("huge integer as a sampled period", "margins", "margins", [f"sampled.pid.control_period_s={HUGE}"], None,
     "sampled.pid.control_period_s: must be a finite number > 0"),
    ("huge integer as a specification", "margins", "margins", [f"spec.settling_time_s={HUGE}"], None,
     "spec.settling_time_s: must be a finite number"),
    ("huge integer as the probe span", "margins", "margins", [f"search.probe_span={HUGE}"], None,
     "search.probe_span: must be a finite number"),
    ("the largest float as the horizon", "sweep", "friction_grid", [f"base.final_time_s={MAX_FLOAT}"], None,
     "steps per rollout; at most 10^9"),
    ("the largest float as a control period", "tune", "afsmc", [f"base.settings.afsmc.control_period_s={MAX_FLOAT}"],
     None, "plant steps per period; at most 10^9"),
    ("the largest float as a sampled horizon", "margins", "margins", [f"base.final_time_s={MAX_FLOAT}"], None,
     "steps per rollout; at most 10^9"),
    ("uniform over the whole float range", "sweep", "monte_carlo", [f"axis.plant.L.uniform=[-{MAX_FLOAT}, {MAX_FLOAT}]"],
     None, "axis[5].uniform: high - low"),
    # ZeroDivisionError
    ("startup_growth = 0", "worst", "step", ["base.settings.pid.startup_growth=0"], None,
     "base.settings.pid.startup_growth: must be > 1"),
    # TypeError: unhashable values where names were expected
    ("a table among the experiments of an axis", "sweep", "paper", ['axis.experiment.values=["tracking_step", {a = 1}]'],
     None, "axis[0].values[1]: must be one of"),
    ("a table as a group", "sweep", "monte_carlo", ["groups=[{a = 1}]"], None, "groups[0]: must be an axis column name"),
    ("a table as a figure metric", "sweep", "friction_grid", ["figures.metrics=[{}]"], None, "figures.metrics[0]: must be one of"),
    ("a heatmap that is not a pair", "sweep", "friction_grid", ['figures.heatmaps=[["friction.amplitude"]]'], None,
     "figures.heatmaps[0]: must be a pair"),
    # IndexError / AttributeError: fixed leaves that are not leaves
    ("a controller's fixed leaves as a number", "sweep", "friction_grid", ["base.set.afsmc=3"], None,
     "base.set.afsmc: must be a table of leaf = value"),
    ("a group of parameters as a fixed leaf", "sweep", "friction_grid", ["base.set.plant=3"], None,
     "'plant' is a group of parameters"),
    ("a list for a one-number fixed leaf", "tune", "afsmc", ["base.set.gains.a=[1, 2]"], None,
     "base.set.gains.a: must be a finite number"),
    ("dates in a fixed list", "worst", "step", ["base.set.friction.cos_N=[1979-05-27, 1, 2]"], None,
     "base.set.friction.cos_N: must be a list of 8 finite numbers"),
    ("an axis over a list leaf", "worst", "step", ['axis.friction.offset.leaf="friction.cos_N"'], None,
     "axis[4].leaf: 'friction.cos_N' holds a list of 8 values"),
    ("a group of parameters as a tuned leaf", "tune", "afsmc", ['params.tune=["gains.fuzzy"]'], None,
     "params.tune: 'gains.fuzzy' is a group"),
    ("a log range of three numbers", "tune", "afsmc", ["random_search.log_range=[1, 2, 3]"], None,
     "random_search.log_range: must be [low, high]"),
    ("a negative training seed", "tune", "afsmc", ["train.seed=-1"], None, "train.seed: must be an integer >= 0"),
    ("a log-uniform box around a zero base value", "worst", "step", [],
     toml_document({**SHIPPED["worst"]["step"], "axis": [{"leaf": "friction.offset", "loguniform": [0.1, 1.0]}]}),
     "axis friction.offset: the base value 0 is not > 0"),
    # values the resolvers took and the studies would have failed on (after the run, or inside it)
    ("an empty quick grid", "sweep", "friction_grid", ["quick.max_points=0"], None, "quick.max_points: must be an integer >= 1"),
    ("a margin limit that is not a number", "margins", "margins", ['limits.mass_ratio_upper="x"'], None,
     "limits.mass_ratio_upper: must be a finite number"),
    ("a lower margin's limit above the start", "margins", "margins", ["limits.mass_ratio_lower=2"], None,
     "limits.mass_ratio_lower: must be < 1"),
    ("a Lyapunov rate of nan", "margins", "margins", ["lyapunov.eta=nan"], None, "lyapunov.eta: must be a finite number"),
    ("an infinite check tolerance", "margins", "margins", ["check.tolerance=inf"], None, "check.tolerance: must be a finite"),
    ("a sampled form of an unknown controller", "margins", "margins", ["sampled.pdi.control_period_s=1e-5"], None,
     "sampled: must be one of"),
    ("no margins", "margins", "margins", ["margins=[]"], None, "margins: must name at least one margin"),
    ("a controller named twice", "sweep", "gains", ['controllers=["afsmc", "afsmc"]'], None, "'afsmc' is named twice"),
    ("two axes with one column", "sweep", "friction_grid", ['axis.friction.frequency_rad_s.leaf="friction.amplitude"'],
     None, "two axes have the column 'friction.amplitude'"),
    # junk the resolvers took, found by the resolved definitions' invariants (every leaf in range)
    ("a box reaching negative lengths", "worst", "step", ["axis.plant.L.uniform=[-0.9, 1.1]"], None,
     "axis[2]: the box leaves the valid range: plant.L: must be > 0 m"),
    ("a fixed mass of zero in margins", "margins", "margins", ["base.set.plant.m=0"], None,
     "base.set (afsmc): plant.m: must be > 0 kg, got 0"),
    # huge sizes: refused when read, with the cap
    ("linspace of 10^9 points", "sweep", "friction_grid", ["axis.friction.amplitude.linspace=[0, 4, 1000000000]"], None,
     "axis[0].linspace: n: must be at most 10^7 (points of one axis)"),
    ("count of 10^12", "sweep", "monte_carlo", ["count=1000000000000"], None, "count: must be at most 10^7"),
    ("a sweep of 10^9 rollouts", "sweep", "friction_grid",
     ["axis.friction.amplitude.linspace=[0, 4, 10000000]", "axis.friction.frequency_rad_s.logspace=[0.1, 100, 100]"],
     None, "a sweep has at most 10^8"),
    ("10^12 training members", "tune", "afsmc", ["train.count=1000000000000"], None, "train.count: must be at most 10^7"),
    ("10^12 optimizer steps", "tune", "afsmc", ["optimizer.steps=1000000000000"], None,
     "optimizer.steps: must be at most 10^6"),
    ("10^9 search starts", "worst", "step", ["search.starts=1000000000"], None, "search.starts: must be at most 10^7"),
    ("10^8 rollouts of the search", "worst", "step", ["search.starts=1000000", "search.steps=1000"], None,
     "at most 10^8"),
    ("10^6 refinement rounds", "margins", "margins", ["search.rounds=1000000"], None, "search.rounds: must be at most 10^2"),
    ("a delay limit of 10^12 samples", "margins", "margins", ["limits.delay_s=1000000000000"], None,
     "limits.delay_s: must be at most 10^5"),
]


@pytest.mark.parametrize("label,kind,name,items,text,expected", REGRESSIONS, ids=[r[0] for r in REGRESSIONS])
def test_regressions(label, kind, name, items, text, expected):
    message = outcome(kind, SHIPPED[kind][name] if text is None else None, items, text=text)
    assert expected in message, message


def test_caps_refuse_without_drawing():
    """A size just above a cap is refused before anything is drawn; the same size under every cap
    resolves, drawing its coordinates."""
    plan = sweep_def.resolve("friction_grid", overrides=reading.parse_set(["axis.friction.amplitude.linspace=[0, 4, 2]",
                                                                           "axis.friction.frequency_rad_s.logspace=[0.1, 1, 3]"]))
    assert plan.total == 4 * 2 * 3 and DRAWN
    assert schema.MAX_POINTS == 10**7 and schema.MAX_ROLLOUTS == 10**8
    DRAWN.clear()
    assert "at most 10^7" in outcome("sweep", SHIPPED["sweep"]["friction_grid"],
                                     [f"axis.friction.amplitude.linspace=[0, 4, {schema.MAX_POINTS + 1}]"])
    assert DRAWN == []


# ----------------------------------------------------------------------------- end to end

END_TO_END = 40           # generated sweeps run from the command line
PROGRAMS = 14             # at most this many distinct programs among them (compiling is most of the cost)
# the runs kept small: a short horizon, few rows, no heatmaps (drawing them was 60 % of this
# test's time; test_sweep_report and test_channel_sweeps draw them); the definition's own shape,
# axes, parts, groups and metric figures untouched
TINY_RUN = ["quick.final_time_s=0.01", "quick.count=2", "quick.max_points=2", "figures.heatmaps=[]"]


def _program(job):
    """What decides a job's compiled program: its controller and its static loop configuration."""
    return job.controller, repr(job.cfg)


def _no_axes(plan) -> bool:
    return all(not job.coords for job in plan.jobs)


@pytest.mark.slow
def test_generated_sweeps_run_end_to_end(tmp_path):
    """A fixed sample of the generated sweeps that resolve, run as users run them (``tabjax sweep
    --quick``, in this process): exit status 0 with every planned row written, or exit status 2
    with one error line and nothing written; never a traceback. Drawn alternately: files generated
    from the schema's keys (these resolve almost only without axes: the shape that crashed the
    runner while every resolve passed) and shipped sweeps with numbers changed (axes, parts,
    zipped and random axes, groups, figures). The sample is the first definitions drawn that resolve and,
together, need at most PROGRAMS compiled programs."""
    sample, compiled = {"generated": [], "renumbered": []}, set()

    @seed(END_TO_END)   # the draws do not depend on this test's source text (as derandomize's do)
    @settings(FUZZ, max_examples=1500)
    @given(data=st.data())
    def collect(data):
        source = data.draw(st.sampled_from(sorted(sample)))
        strategy = GENERATED["sweep"] if source == "generated" else _shipped("sweep").flatmap(renumbered)
        definition = data.draw(strategy)
        if sum(map(len, sample.values())) < END_TO_END and len(sample[source]) < END_TO_END * 3 // 5:
            result, plan = resolved("sweep", definition, TINY_RUN, True)
            new = {_program(job) for job in plan.jobs} - compiled if plan is not None else set()
            if plan is not None and len(compiled | new) <= PROGRAMS:   # in the order drawn: a fixed sample
                compiled.update(new)
                sample[source].append((definition, plan))

    collect()
    assert sum(map(len, sample.values())) == END_TO_END and min(map(len, sample.values())) >= END_TO_END // 5, \
        {k: len(v) for k, v in sample.items()}
    plans = [plan for runs in sample.values() for _, plan in runs]
    assert any(_no_axes(plan) for plan in plans), "no sweep without axes in the sample"
    assert sum(not _no_axes(plan) for plan in plans) >= 10, "too few sweeps with axes in the sample"
    assert any(len({job.part for job in plan.jobs}) > 1 for plan in plans), "no sweep of several parts"
    outcomes = []
    for i, (definition, plan) in enumerate(runs for runs_ in sample.values() for runs in runs_):
        path, out = tmp_path / f"generated_{i}.toml", tmp_path / f"out_{i}"
        path.write_text(toml_document(definition))
        args = [path, "--quick", "--no-progress", "--out", out] + [a for item in TINY_RUN for a in ("--set", item)]
        proc = run_command("sweep", *args)
        assert "Traceback" not in proc.stderr and proc.returncode in (0, 2), (definition, proc.returncode, proc.stderr)
        if proc.returncode == 2:
            line = proc.stderr.strip()
            assert line.startswith("tabjax: error:") and "\n" not in line, (definition, proc.stderr)
            assert not out.exists(), (definition, "a refused run wrote", sorted(out.iterdir()))
            outcomes.append("refused")
            continue
        with open(out / "metrics.csv", newline="") as handle:
            rows = list(csv.DictReader(handle))
        assert len(rows) == plan.total, (definition, len(rows), plan.total)
        assert {r["controller"] for r in rows} == {job.controller for job in plan.jobs}
        outcomes.append("ran")
    assert outcomes.count("ran") >= END_TO_END // 2, outcomes   # most of what resolves runs
