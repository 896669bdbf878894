"""Sweep definitions (``sweeps/*.toml``): the shared schema (:mod:`tabjax.definitions._schema`,
:mod:`tabjax.definitions._axes`) plus what a sweep adds: ``controllers``, ``combine``
(product or zip), ``count``, ``part`` tables (sub-sweeps with their own axes), ``groups``
(columns to summarise by), ``figures``, ``quick`` and ``spec`` (metric -> upper bound: the
report counts the valid rollouts that meet it, as a comparison's ``[spec]`` does).

:func:`resolve` validates a definition (one-line errors naming the file, the key and the
allowed values), applies ``--quick`` and ``--set``, draws every coordinate from the seed, and
returns a :class:`SweepPlan`: one :class:`Job` per (part, controller), each a static LoopConfig, a
base Params and the per-rollout values of the swept leaves. The format is documented in
docs/sweeps.md.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Optional

import numpy as np

from tabjax.definitions import _axes as axes_mod
from tabjax.definitions import _reading as reading, _schema as schema
from tabjax.definitions._schema import check_keys, choice
from tabjax.errors import DefinitionError
from tabjax.sim import _metrics as metrics_mod
from tabjax.sim._channel import lines_for
from tabjax.sim._loop import LoopConfig, Params, set_leaf
from tabjax.sim._validation import validate_params


@dataclasses.dataclass(frozen=True)
class SweepTable:
    """The top-level keys of a sweep file (with ``[base]`` and ``[[axis]]`` from the schema)."""

    description: str
    controllers: Optional[list] = None
    seed: int = 0
    combine: str = "product"
    count: Optional[int] = None
    groups: Optional[list] = None
    base: Optional[dict] = None
    axis: Optional[list] = None
    part: Optional[list] = None
    figures: Optional[dict] = None
    quick: Optional[dict] = None
    spec: Optional[dict] = None


@dataclasses.dataclass(frozen=True)
class PartTable:
    """The keys of a ``[[part]]`` table: its name, axes, combine and count."""

    name: Optional[str] = None
    axis: Optional[list] = None
    combine: Optional[str] = None
    count: Optional[int] = None


@dataclasses.dataclass(frozen=True)
class FiguresTable:
    """The keys of ``[figures]``: the heatmap axes and the metrics to draw."""

    heatmaps: Optional[list] = None
    metrics: Optional[list] = None


TOP_KEYS = schema.keys_of(SweepTable)
PART_KEYS = schema.keys_of(PartTable)
FIGURES_KEYS = schema.keys_of(FiguresTable)
QUICK_DEFAULTS = {"final_time_s": 4.0, "count": 16, "max_points": 4}


@dataclasses.dataclass
class Job:
    """One compiled program: a controller on a part of the sweep, over ``size`` rollouts."""

    index: int
    part: str
    controller: str
    cfg: LoopConfig
    params: Params
    settings: dict
    coords: dict          # column -> np.ndarray (reporting values: strings for categorical axes)
    assignments: list     # (leaf path, np.ndarray of internal values)
    size: int
    axes: list            # the part's Axis objects


@dataclasses.dataclass
class SweepPlan(reading.Resolved):
    """A resolved sweep."""

    jobs: list
    groups: list
    figures: dict
    quick: bool
    spec: dict = dataclasses.field(default_factory=dict)   # metric -> upper bound ([spec]; empty: none)

    @property
    def total(self) -> int:
        """Number of rollouts."""
        return sum(job.size for job in self.jobs)


def shipped() -> dict:
    """Shipped sweep names -> reading."""
    return reading.shipped("sweep")


def locate(name_or_path: str):
    """(sweep name, file) for a shipped name or the path of a TOML file."""
    return reading.locate(name_or_path, "sweep")


def resolve(name_or_path: str, *, quick: bool = False, overrides: list[tuple[str, Any]] = (),
            dtype: Optional[str] = None) -> SweepPlan:
    """Parse, validate and resolve a sweep into a SweepPlan (raises DefinitionError, one line)."""
    name, path = locate(name_or_path)
    source, definition = reading.read(path, overrides)
    if dtype is not None:
        definition.setdefault("base", {})["dtype"] = dtype
    return reading.in_source(source, _resolve, name, source, definition, quick)


def _axis_controllers(where: str, ax, ctrl_names: list, written: dict, built: dict) -> list:
    """The controllers an axis varies: those of its ``controllers`` key that the sweep runs
    (each must have the axis's leaves; a controller the sweep does not run, e.g. after
    ``--set controllers=[...]``, is passed over, and an axis left with none varies nothing),
    else every controller of the sweep, each of which must then have them (the line names the
    key that limits the axis)."""
    if not isinstance(ax, dict):
        return ctrl_names   # parse_axis says what is wrong
    leaf = ax.get("leaf")
    if isinstance(leaf, (str, list)):
        leaves = [x for x in ([leaf] if isinstance(leaf, str) else leaf) if isinstance(x, str)]
    else:   # values that are tables of leaf = value
        tables = ax.get("values", ax.get("choice"))
        leaves = list(dict.fromkeys(k for t in (tables if isinstance(tables, list) else []) if isinstance(t, dict)
                                    for k in t))
    has = lambda c, leaf: _has_leaf(built[c][2], leaf)
    if "controllers" not in ax:
        for leaf in leaves:
            lacking = [c for c in ctrl_names if not has(c, leaf)]
            having = [c for c in ctrl_names if has(c, leaf)]
            if lacking and having:
                listed = ", ".join(f'"{written[c]}"' for c in having)
                raise DefinitionError(f"{where}.leaf: {lacking[0]} has no leaf {leaf!r}; to sweep it for the controllers "
                                      f"that have it, add controllers = [{listed}] to the axis")
        return ctrl_names
    names = ax["controllers"]
    if not isinstance(names, list) or not names or not all(isinstance(x, str) for x in names):
        raise DefinitionError(f"{where}.controllers: must be a non-empty list of this sweep's controllers "
                              f"({', '.join(ctrl_names)})")
    resolved = [schema.controller_ref(f"{where}.controllers[{i}]", x) for i, x in enumerate(names)]
    for i, c in enumerate(resolved):
        if c not in ctrl_names:
            continue
        if resolved.count(c) > 1:
            raise DefinitionError(f"{where}.controllers: {c!r} is named twice")
        for leaf in leaves:
            if not has(c, leaf):
                raise DefinitionError(f"{where}.controllers[{i}]: {c} has no leaf {leaf!r}; list only the controllers "
                                      "that have it")
    return [c for c in ctrl_names if c in resolved]   # in the sweep's order


def _has_leaf(params: Params, leaf: str) -> bool:
    try:
        schema.check_leaf("", params, leaf)
    except DefinitionError:
        return False
    return True


def _resolve(name: str, source: str, d: dict, quick: bool) -> SweepPlan:
    check_keys("top level", d, TOP_KEYS)
    if "description" not in d:
        raise DefinitionError("description: missing (a one-line description of the sweep)")
    if "axis" in d and "part" in d:
        raise DefinitionError("axis: give either top-level 'axis' tables or 'part' tables, not both")
    ctrl_names = schema.controller_names(d)
    seed = schema.seed_of(d)
    combine = d.get("combine", "product")
    choice("combine", combine, ("product", "zip"))
    count = d.get("count")
    if count is not None:
        schema.integer("count", count, 1, schema.MAX_POINTS, "draws of one random axis")
    quick_cfg = schema.quick_table(d, QUICK_DEFAULTS)
    figures = _figures(d)
    spec = schema.spec_table(d)
    groups = d.get("groups", [])
    for i, g in enumerate(groups):
        if not isinstance(g, str):
            raise DefinitionError(f"groups[{i}]: must be an axis column name, got {schema.shown(g)}")
    uses_experiment = any("experiment" in reading.axis_ids(ax) for _, ax in reading.axis_tables(d))
    base = schema.parse_base(d, quick_final_time_s=quick_cfg["final_time_s"] if quick else None,
                             swept_experiments=axes_mod.swept_experiments(d) if uses_experiment else None)
    built = {}
    for c in ctrl_names:
        settings = base.settings(c)
        built[c] = (settings, *base.build(c, settings=settings))
    planned = _plan_parts(d, ctrl_names, built, combine, count, quick_cfg if quick else None)
    jobs = _jobs(planned, seed)
    _check_columns(jobs, spec, groups, figures)
    return SweepPlan(name, source, d, reading.digest(d, quick), seed, jobs, groups, figures, quick, spec)


def _figures(d: dict) -> dict:
    """``[figures]``: metrics that exist, heatmaps as pairs of columns (checked once the columns are known)."""
    figures = schema.section(d, "figures", FIGURES_KEYS)
    for i, m in enumerate(figures.get("metrics", [])):
        choice(f"figures.metrics[{i}]", m, list(metrics_mod.METRIC_NAMES) + ["status"])
    for i, pair in enumerate(figures.get("heatmaps", [])):
        if not isinstance(pair, list) or len(pair) != 2 or not all(isinstance(x, str) for x in pair):
            raise DefinitionError(f"figures.heatmaps[{i}]: must be a pair of axis columns [x, y], got {schema.shown(pair)}")
    return figures


def _plan_parts(d: dict, ctrl_names, built: dict, combine: str, count, quick_cfg) -> list:
    """Each (part, controller): its parsed axes and its size, refused beyond MAX_ROLLOUTS before
    anything is drawn (``quick_cfg``: the [quick] caps, or None)."""
    written = dict(zip(ctrl_names, d.get("controllers") or ctrl_names))   # as the file names them
    quick = quick_cfg is not None
    parts_raw = d.get("part") or [{"name": "", "axis": d.get("axis", []), "combine": combine, "count": count}]
    planned, total, part_names = [], 0, []
    for j, part in enumerate(parts_raw):
        where = f"part[{j}]" if "part" in d else "axis"
        if not isinstance(part, dict):
            raise DefinitionError(f"{where}: must be a table")
        if "part" in d:
            check_keys(where, part, PART_KEYS)
        part_name = part.get("name", f"part{j}" if "part" in d else "")
        if part_name in part_names:
            raise DefinitionError(f"{where}.name: {part_name!r} names another part too; part names must differ")
        part_names.append(part_name)
        part_combine = part.get("combine", combine)
        choice(f"{where}.combine", part_combine, ("product", "zip"))
        part_count = part.get("count", count)
        if "part" in d and "count" in part:
            schema.integer(f"{where}.count", part_count, 1, schema.MAX_POINTS, "draws of one random axis")
        if part_count is not None and quick:
            part_count = min(part_count, quick_cfg["count"])
        axes_raw = part.get("axis", [])
        if not isinstance(axes_raw, list):
            raise DefinitionError(f"{where}.axis: must be a list of tables ([[axis]])")
        axis_where = [f"{where}[{i}]" if "part" not in d else f"{where}.axis[{i}]" for i in range(len(axes_raw))]
        targets = [_axis_controllers(w, ax, ctrl_names, written, built) for w, ax in zip(axis_where, axes_raw)]
        for c in ctrl_names:
            settings, cfg, params = built[c]
            schema.check_channel_leaves(where, cfg, [leaf for ax, t in zip(axes_raw, targets) if isinstance(ax, dict)
                                                     and c in t for leaf in reading.axis_ids(ax)])
            # an axis for other controllers is parsed on the first of them (drawn for every
            # controller alike, then left out of this one's rows)
            axes = [axes_mod.parse_axis(w, ax, built[c if c in t else t[0]][2], part_combine, part_count,
                                        tuple(t) if isinstance(ax, dict) and "controllers" in ax else None)
                    for w, ax, t in zip(axis_where, axes_raw, targets) if t]
            if quick:
                axes = [axes_mod.quick_axis(ax, quick_cfg) for ax in axes]
            columns = [ax.column for ax in axes]
            for column in columns:
                if columns.count(column) > 1:
                    raise DefinitionError(f"{where}: two axes have the column {column!r}; give one a 'name'")
            lengths = [axes_mod.axis_length(ax) for ax in axes if axes_mod.applies(ax, c)]
            size = (math.prod(lengths) if part_combine == "product" else max(lengths)) if lengths else 1
            total += size
            if total > schema.MAX_ROLLOUTS:  # refused before anything is drawn
                raise DefinitionError(
                    f"{where}: too many rollouts: {' x '.join(map(str, lengths))} = {size:.3g} for {c} here, {total:.3g} "
                    f"over the parts and controllers so far; a sweep has at most {schema.cap(schema.MAX_ROLLOUTS)}")
            planned.append((j, where, part_name, part_combine, c, settings, cfg, params, axes))
    return planned


def _jobs(planned: list, seed: int) -> list:
    """The jobs: each planned (part, controller) drawn (the same draws for every controller of a
    part), its assignments checked and its delay and latency lines sized."""
    jobs = []
    for index, (j, where, part_name, part_combine, c, settings, cfg, params, axes) in enumerate(planned):
        part_rng = np.random.default_rng([seed, j])  # the same draws for every controller
        coords = axes_mod.combine(where, axes, part_combine, part_rng, c)
        size = len(next(iter(coords.values()))) if coords else 1
        assignments = axes_mod.assignments(axes, coords, params, cfg)
        batched = params
        for leaf, values in assignments:
            batched = set_leaf(batched, leaf, values)
        schema.check_channel_leaves(where, cfg, [leaf for leaf, _ in assignments])
        cfg = lines_for(cfg, batched)  # delay and latency lines as long as the axes ask
        try:
            validate_params(batched, cfg)
        except ValueError as exc:
            raise DefinitionError(f"{where}: {exc}") from None
        jobs.append(Job(index, part_name, c, cfg, params, settings.as_dict(), coords, assignments, size, axes))
    return jobs


def _check_columns(jobs: list, spec: dict, groups: list, figures: dict) -> None:
    """What names a metric or a column: the spec's metrics, the groups, the heatmaps."""
    computed = {m for job in jobs for m in job.cfg.metric_names}
    for key in spec:
        if key not in computed:
            raise DefinitionError(f"spec.{key}: no rollout of this sweep has it (overshoot needs a step reference); "
                                  f"bound one of {', '.join(m for m in schema.SPEC_METRICS if m in computed)}")
    columns = {col for job in jobs for col in job.coords}
    for g in groups:
        if g not in columns:
            raise DefinitionError(f"groups: {g!r} is not an axis column; columns: {', '.join(sorted(columns)) or 'none'}")
    for i, pair in enumerate(figures.get("heatmaps", [])):
        for x in pair:
            if x not in columns:
                raise DefinitionError(f"figures.heatmaps[{i}]: {x!r} is not an axis column; "
                                      f"columns: {', '.join(sorted(columns)) or 'none'}")
