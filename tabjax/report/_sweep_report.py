"""A sweep's report.md, rendered from its own summary.json and manifest.json alone, so that a
committed results directory can be re-rendered without rerunning it."""
from __future__ import annotations

import json
import math
from pathlib import Path


from tabjax.definitions._axes import GRID_SAMPLERS, RANDOM_SAMPLERS, quick_length
from tabjax.definitions._schema import leaf_unit
from tabjax.definitions._sweep import QUICK_DEFAULTS
from tabjax.report import stats
from tabjax._util import files
from tabjax.report.figures import METRIC_LABELS
from tabjax.sim import _experiments as experiments
from tabjax.sim._metrics import METRIC_UNITS, STATUS_NAMES

REPORT_FILE = "report.md"
DEFAULT_HEADLINE = ("itae", "settling_time_s", "final_error_deg", "tv_u")
FAILURES = tuple(s for s in STATUS_NAMES if s != "ok")
STATUS_MEANINGS = {
    "diverged": "the tip's rate |α̇| exceeded `limits.max_rate_rad_s` (1e4 °/s by default)",
    "left_model": "the angle left the constant-curvature model's range "
                  "(α ≤ `limits.alpha_min_rad`, 0.5° by default, or α ≥ `limits.alpha_max_rad`, 180°)",
    "nonfinite": "a state, the input or the controller's memory became NaN or infinite",
}
SAMPLERS = GRID_SAMPLERS + RANDOM_SAMPLERS
DASH = "—"


# ---------------------------------------------------------------- formatting


def num(x) -> str:
    """x to 4 significant digits; "—" for None or NaN; JSON's "inf"/"-inf" kept."""
    if x is None:
        return DASH
    if isinstance(x, str):
        return x
    x = float(x)
    if math.isnan(x):
        return DASH
    return format(x, ".4g")


def percent(x) -> str:
    """A proportion in % to 4 significant digits ("—" for None)."""
    return DASH if x is None else num(100.0 * float(x))


def unit_text(unit) -> str:
    return str(unit).replace("^2", "²")


def label(metric: str) -> str:
    """The figures' name of a metric without its unit (the tables put the unit in the header)."""
    text = METRIC_LABELS.get(metric, metric)
    return text.rsplit(" [", 1)[0] if text.endswith("]") else text


def cell(text) -> str:
    return str(text).replace("|", "\\|")  # a bare | would split a table cell


def table(header: list, rows: list) -> list[str]:
    lines = ["| " + " | ".join(cell(h) for h in header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]


def rate(stats: dict, key: str = "valid") -> str:
    """"p % [lo, hi]": a summary.json block's ``key`` rate (valid, meets_spec) with its 95 %
    Wilson interval."""
    lo, hi = stats.get(f"{key}_rate_ci95") or (None, None)
    return f"{percent(stats.get(f'{key}_rate'))} % [{percent(lo)}, {percent(hi)}]"


def count_rate(stats: dict, key: str = "valid") -> str:
    """"k/n = p % [lo, hi]"."""
    return f"{stats.get(key, DASH)}/{stats.get('count', DASH)} = {rate(stats, key)}"


def has_spec(summary: dict) -> bool:
    return bool(summary.get("spec"))


def spec_text(spec: dict) -> str:
    """"settling_time_s ≤ 3 s, overshoot_deg ≤ 0.5 deg, ..."."""
    return ", ".join(f"`{m}` ≤ {num(b)}{with_unit(METRIC_UNITS.get(m))}" for m, b in spec.items())


def values_text(values, unit=None, limit: int = 8) -> str:
    shown = [num(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else str(v) for v in values]
    if len(shown) > limit:
        shown = shown[: limit - 2] + ["…", shown[-1]]
    return "{" + ", ".join(shown) + "}" + with_unit(unit)


def with_unit(unit) -> str:
    return f" {unit_text(unit)}" if unit and unit != "1" else ""


# ---------------------------------------------------------------- the definition


def axis_column(ax: dict) -> str:
    leaves = ax.get("leaf") if isinstance(ax.get("leaf"), list) else [ax.get("leaf")]
    return ax.get("name") or (str(leaves[0]) + ("_ratio" if ax.get("relative") else ""))


def axis_sampler(ax: dict):
    return next((s for s in SAMPLERS if s in ax), None)


def axis_length(ax: dict, count, quick: dict | None):
    """Points of an axis as the run drew them (after --quick shrank it); None if unknown."""
    s, spec = axis_sampler(ax), ax.get(axis_sampler(ax))
    n = len(spec) if s == "values" else spec[2] if s in ("linspace", "logspace") else ax.get("count", count)
    if n is None:
        return None
    return quick_length(s, n, quick) if quick else n


def axis_text(ax: dict, with_count: bool, quick: dict | None, count) -> str:
    """"`column` (how it is sampled, in its unit)"."""
    column, s = axis_column(ax), axis_sampler(ax)
    spec = ax.get(s)
    leaves = ax.get("leaf") if isinstance(ax.get("leaf"), list) else [ax.get("leaf")]
    unit = None if ax.get("relative") else leaf_unit(str(leaves[0]))
    bundle = isinstance(spec, list) and bool(spec) and all(isinstance(v, dict) for v in spec)
    if bundle:
        names = ax.get("labels") or [", ".join(f"{k}={v}" for k, v in t.items()) for t in spec]
        what = f"tables of leaves {values_text(names)}"
        what = f"the {what}" if s == "values" else f"drawn uniformly from the {what}"
    elif s == "values":
        what = f"{axis_length(ax, count, quick)} values {values_text(spec, unit)}"
    elif s in ("linspace", "logspace"):
        kind = "evenly spaced" if s == "linspace" else "log-spaced"
        what = f"{axis_length(ax, count, quick)} {kind} values from {num(spec[0])} to {num(spec[1])}{with_unit(unit)}"
    elif s == "choice":
        what = f"drawn uniformly from {values_text(spec, unit)}"
    elif s == "keys":
        what = "one PRNG key per rollout"
    elif s in ("uniform", "loguniform", "lhs"):
        kind = {"uniform": "uniform", "loguniform": "log-uniform", "lhs": "Latin-hypercube stratified"}[s]
        what = f"{kind} on [{num(spec[0])}, {num(spec[1])}]{with_unit(unit)}"
    elif s == "normal":
        what = f"normal with mean {num(spec[0])}{with_unit(unit)} and standard deviation {num(spec[1])}"
    elif s == "lognormal":
        what = f"lognormal with median {num(spec[0])}{with_unit(unit)} and σ of the log {num(spec[1])}"
    else:
        what = "no sampler"
    if ax.get("relative"):
        what = f"relative to the base value: {what}"
    if len(leaves) > 1:
        what += f", setting {', '.join(f'`{x}`' for x in leaves)}"
    if with_count and s in RANDOM_SAMPLERS:
        what += f", {axis_length(ax, count, quick)} draws"
    if isinstance(ax.get("controllers"), list):
        what += (f"; it varies the rows of {join(f'`{c}`' for c in ax['controllers'])} only, the other "
                 f"controllers' rows run at their base value with `{column}` empty")
    return f"`{column}` ({what})"


def axes_text(axes: list, combine: str, count, quick: dict | None, size) -> str:
    """How a list of axes makes the rollouts of one controller: "a 32 × 32 grid of ..."."""
    if not axes:
        return "a single point"
    lengths = [axis_length(ax, count, quick) for ax in axes]
    if combine == "zip":
        n = size if size is not None else lengths[0]
        random = any(axis_sampler(ax) in RANDOM_SAMPLERS for ax in axes)
        head = f"{n} joint random draws of" if random else f"{n} zipped points of"
        return f"{head} {join(axis_text(ax, False, quick, count) for ax in axes)}"
    body = join(axis_text(ax, True, quick, count) for ax in axes)
    if None in lengths or (size is not None and math.prod(lengths) != size):
        return f"{size} points over {body}"
    if len(axes) == 1:
        return f"{lengths[0]} points of {body}"
    shape = " × ".join(map(str, lengths))
    article = "an" if shape.startswith("8") or shape.split(" ")[0] in ("11", "18") else "a"
    return f"{article} {shape} grid of {body}"


def join(items) -> str:
    items = list(items)
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def definition_paragraph(name: str, manifest: dict) -> str:
    d = manifest.get("definition") or {}
    base = d.get("base") or {}
    quick = {**QUICK_DEFAULTS, **(d.get("quick") or {})} if manifest.get("quick") else None
    jobs = manifest.get("jobs") or []
    controllers = list(dict.fromkeys(j["controller"] for j in jobs)) or list(d.get("controllers") or [])
    sentences = []
    if d.get("description"):
        sentences.append(d["description"].rstrip(". ") + ".")

    exp_name = base.get("experiment", "tracking_step")
    exp = experiments.EXPERIMENTS.get(exp_name)
    run = f"It runs the `{exp_name}` experiment"
    if "friction" in base:
        run += f" with the `{base['friction']}` friction"
    elif exp is not None:
        run += f" ({exp.description})"
    channel = base.get("channel")
    if isinstance(channel, str):
        run += f", through the `{channel}` input channel"
    elif channel:
        run += f", through the input channel's {join(f'`{c}`' for c in channel)} stage{'s' if len(channel) > 1 else ''}"
    tf = base.get("final_time_s", exp.final_time_s if exp is not None else None)
    if tf is not None and quick:
        tf = min(float(tf), float(quick["final_time_s"]))
    dtype = ", ".join(manifest.get("dtype") or [base.get("dtype", "float64")])
    run += (f", over {num(tf)} s" if tf is not None else "") + f" in {dtype}"
    extras = [f"the `{base['reference']}` reference" if "reference" in base else None,
              f"`{base['accel_measurement']}` acceleration" if "accel_measurement" in base else None,
              "sensor noise" if base.get("sensor_noise") else None,
              "the disturbance pulse" if base.get("disturbance") else None]
    extras = [e for e in extras if e]
    if extras:
        run += ", with " + join(extras)
    sentences.append(run + ".")
    fixed = []
    for key, value in (base.get("set") or {}).items():
        if isinstance(value, dict):  # one controller's own values
            fixed += [f"`{k}` = {num(v) if isinstance(v, (int, float)) else v} for {key}" for k, v in value.items()]
        else:
            fixed.append(f"`{key}` = {num(value) if isinstance(value, (int, float)) else value}")
    if fixed:
        sentences.append(f"Fixed: {join(fixed)}.")

    combine, count = d.get("combine", "product"), d.get("count")
    sizes = {}
    for j in jobs:
        sizes.setdefault(j.get("part", ""), j.get("rollouts"))
    if d.get("part"):
        parts = []
        for i, part in enumerate(d["part"]):
            pname = part.get("name", f"part{i}")
            parts.append(f"part `{pname}` sweeps " + axes_text(part.get("axis") or [], part.get("combine", combine),
                                                             part.get("count", count), quick, sizes.get(pname)))
        sentences.append(f"It has {len(parts)} parts, each swept on its own, per controller: " + "; ".join(parts) + ".")
    else:
        some = any(isinstance(ax, dict) and "controllers" in ax for ax in d.get("axis") or [])
        sentences.append("Per controller it sweeps " + axes_text(d.get("axis") or [], combine, count, quick,
                                                                 None if some else sizes.get("")) + ".")
    if controllers:
        sentences.append(f"Controllers: {', '.join(f'`{c}`' for c in controllers)}.")
    if d.get("groups"):
        sentences.append(f"Grouped by {join(f'`{g}`' for g in d['groups'])}.")
    rollouts = manifest.get("rollouts")
    if rollouts is not None:
        sentences.append(f"{rollouts} rollouts in all, from seed {manifest.get('seed', d.get('seed', 0))}, "
                         + ("a `--quick` run (shrunk as its `[quick]` table says)." if manifest.get("quick")
                            else "a full run (not `--quick`)."))
    source = Path(manifest["source"]).name if manifest.get("source") else None
    ident = f"Definition digest `{manifest.get('digest', DASH)}`" + (f", from `{source}`" if source else "")
    commit = manifest.get("git_commit")
    ident += f"; git commit `{commit[:7]}`" if commit else "; no git commit recorded"
    # the run's timings and devices stay in manifest.json: the report is the same for any chunk
    # size and device count, as the metrics are
    sentences.append(ident + "; timings and devices are in manifest.json.")
    return " ".join(sentences)


# ---------------------------------------------------------------- statistics


def headline_metrics(summary: dict, manifest: dict) -> list[str]:
    """The definition's figure metrics (or the default four) that the summary holds."""
    wanted = ((manifest.get("definition") or {}).get("figures") or {}).get("metrics") or DEFAULT_HEADLINE
    present = {m for block in blocks(summary) for stats in block.values() for m in (stats.get("metrics") or {})}
    return [m for m in wanted if m != "status" and m in present]


def blocks(summary: dict):
    yield summary.get("by_controller") or {}
    yield from (summary.get("by_part") or {}).values()
    for group in (summary.get("by_group") or {}).values():
        yield from group.values()


def controller_tables(block: dict, metrics: list, spec: bool = False) -> list[str]:
    """A table of the valid rollouts (and, with ``spec``, of those meeting the spec), then one
    table per headline metric: median, p95, CVaR95."""
    header = ["controller", "rollouts", "valid", "valid [95 % CI]"] + (["meets spec", "meets spec [95 % CI]"]
                                                                       if spec else [])
    rows = [[f"`{c}`", s.get("count", DASH), s.get("valid", DASH), rate(s)]
            + ([s.get("meets_spec", DASH), rate(s, "meets_spec")] if spec else []) for c, s in block.items()]
    lines = table(header, rows)
    for m in metrics:
        unit = METRIC_UNITS.get(m)
        header = f"{label(m)} (`{m}`)" + (f" [{unit_text(unit)}]" if unit else "")
        rows = []
        for c, s in block.items():
            st = (s.get("metrics") or {}).get(m) or {}
            rows.append([f"`{c}`", num(st.get("p50")), num(st.get("p95")), num(st.get("cvar95"))])
        lines += ["", *table([header, "median", "p95", "CVaR95"], rows)]
    return lines


def failure_section(block: dict) -> list[str]:
    seen = {s for stats in block.values() for s, k in (stats.get("failures") or {}).items() if k}
    statuses = [s for s in FAILURES if s in seen] + sorted(seen - set(FAILURES))
    if not statuses:
        return ["No rollout failed."]
    rows = []
    for c, stats in block.items():
        n, fails = stats.get("count") or 0, stats.get("failures") or {}
        row = [f"`{c}`", n]
        for s in statuses:
            k = int(fails.get(s, 0))
            row.append(f"{k} ({percent(k / n) if n else DASH} %)")
        rows.append(row)
    lines = ["Count (share of that controller's rollouts):", "",
             *table(["controller", "rollouts", *(f"`{s}`" for s in statuses)], rows), ""]
    lines += [f"- `{s}`: {STATUS_MEANINGS.get(s, 'a status of a user component')}" for s in statuses]
    frozen = ("A failing rollout is flagged at its first such sample and frozen there; "
              "its metrics are left out of the statistics above.")
    return [*lines, "", frozen]


def group_order(column: str, values: list, manifest: dict) -> list:
    """Group values in the definition's order (numbers ascending), else as the summary has them."""
    d = manifest.get("definition") or {}
    axes = list(d.get("axis") or []) + [ax for p in d.get("part") or [] for ax in p.get("axis") or []]
    ax = next((a for a in axes if axis_column(a) == column), None)
    try:
        return sorted(values, key=float)
    except (TypeError, ValueError):
        pass
    if ax is not None:
        spec = ax.get(axis_sampler(ax))
        order = ax.get("labels") or (spec if isinstance(spec, list) else [])
        order = [str(v) for v in order]
        if set(values) <= set(order):
            return sorted(values, key=order.index)
    return values


def group_section(summary: dict, manifest: dict) -> list[str]:
    lines = []
    kinds = [("valid", "Valid / rollouts = valid rate [95 % CI]:")]
    if has_spec(summary):
        kinds.append(("meets_spec", "Meeting the spec / rollouts = rate [95 % CI]:"))
    for column, groups in summary["by_group"].items():
        controllers = list(dict.fromkeys(c for block in groups.values() for c in block))
        lines += [f"### By `{column}`", ""]
        for key, intro in kinds:
            rows = []
            for value in group_order(column, list(groups), manifest):
                block = groups[value]
                rows.append([f"`{value}`"] + [count_rate(block[c], key) if c in block else DASH for c in controllers])
            lines += [intro, "", *table([f"`{column}`", *(f"`{c}`" for c in controllers)], rows), ""]
    return lines


# ---------------------------------------------------------------- figures


def caption(file: str, parts: list) -> str:
    """heatmap_iae.png -> "IAE over the swept plane", cdf_itae.png -> "CDF of ITAE", ..."""
    stem = Path(file).stem
    if stem == "comparison":
        return "comparison of the controllers"
    kind, _, rest = stem.partition("_")
    part = next((p for p in sorted(parts, key=len, reverse=True) if p and rest.startswith(p + "_")), None)
    metric = rest[len(part) + 1:] if part else rest
    where = f" (part {part})" if part else ""
    if kind == "heatmap":
        return f"{label(metric)} over the swept plane{where}"
    if kind == "line":
        return f"{label(metric)} along the swept axis{where}"
    if kind == "cdf":
        return f"CDF of {label(metric)}{where}"
    return stem.replace("_", " ")


# ---------------------------------------------------------------- the report


def render(summary: dict, manifest: dict) -> str:
    """report.md of a sweep from its summary.json and manifest.json (as loaded dicts)."""
    summary = stats.readable_summary(summary)   # a summary.json written before sweeps said valid, too
    name = manifest.get("sweep") or summary.get("sweep") or "sweep"
    metrics = headline_metrics(summary, manifest)
    spec = has_spec(summary)
    over = "A rollout is valid when its status is `ok` (it did not fail)"
    if spec:
        over += (f"; it meets the spec (the definition's `[spec]`) when it is valid and {spec_text(summary['spec'])}"
                 " (a failed rollout never meets it)")
    over += ("; each rate is given with its 95 % Wilson score interval. The medians, p95 and CVaR95 (the mean "
             "of the worst 5 %) are over the valid rollouts (— where none is).")
    if not spec:
        over += " The definition declares no `[spec]`, so no rollout is counted against one."
    lines = [f"# Sweep {name}", "", definition_paragraph(name, manifest), "", "## Per controller", "", over, "",
             *controller_tables(summary.get("by_controller") or {}, metrics, spec), ""]
    for part, block in (summary.get("by_part") or {}).items():
        lines += [f"### Part `{part}`", "", *controller_tables(block, metrics, spec), ""]
    lines += ["## Failures by status", "", *failure_section(summary.get("by_controller") or {}), ""]
    if summary.get("by_group"):
        lines += ["## By group", "", *group_section(summary, manifest)]
    if manifest.get("figures"):
        parts = list(summary.get("by_part") or {})
        lines += ["## Figures", ""]
        for file in manifest["figures"]:
            lines += [f"![{caption(file, parts)}]({file})", ""]
    lines.append(f"Written by `tabjax sweep {name}` from summary.json and manifest.json; "
                 "`tabjax sweep --report DIR` rewrites it from a results directory's files.")
    return "\n".join(lines) + "\n"


def write(directory: Path) -> Path:
    """Render directory/report.md from directory's summary.json and manifest.json (atomically)."""
    directory = Path(directory)
    summary = json.loads((directory / "summary.json").read_text())
    manifest = json.loads((directory / "manifest.json").read_text())
    path = directory / REPORT_FILE
    files.write_text(path, render(summary, manifest))
    return path
