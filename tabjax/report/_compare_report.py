"""The comparison's Markdown: ``summary.md`` and ``<controller>.md`` from compare.json's payload
(tabjax.studies.compare). Every number here is one of the payload's; nothing is recomputed."""
from __future__ import annotations

import math


def _g(value, spec: str = ".3g") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return format(float(value), spec)


def _stat(row: dict, name: str, which: str, spec: str = ".3g") -> str:
    return _g(row.get(name, {}).get(which), spec)


def _success(row: dict) -> str:
    lo, hi = row["success_ci95"]
    return f"{row['success']}/{row['rollouts']} = {100 * row['success_rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"


def _difference(d: dict) -> str:
    """A paired difference of rates in percentage points, with its interval and McNemar's p."""
    lo, hi = d["ci95"]
    return (f"{100 * d['difference']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}] "
            f"(+{d['gained']} / -{d['lost']}, p = {d['p_value']:.2g})")


COLUMNS = ("| gains | meets spec [95 % CI] | valid | ITAE median | ITAE p95 | settling median [s] | settling p95 [s] | "
           "TV(u) median [N] | chattering power median [N²] | effort median [N² s] |")
RULE = "|---|---|---|---|---|---|---|---|---|---|"


def _row(label: str, row: dict) -> str:
    return (f"| {label} | {_success(row)} | {row['valid']}/{row['rollouts']} | {_stat(row, 'itae', 'median', '.4g')} | "
            f"{_stat(row, 'itae', 'p95', '.4g')} | {_stat(row, 'settling_time_s', 'median')} | "
            f"{_stat(row, 'settling_time_s', 'p95')} | {_stat(row, 'tv_u', 'median')} | "
            f"{_stat(row, 'chattering_power', 'median')} | {_stat(row, 'effort', 'median')} |")


def _method_words(payload: dict) -> str:
    opt, o = payload["optimizer"], payload["objective"]
    method = opt["method"]
    if method in ("cmaes", "es"):
        name = {"cmaes": "CMA-ES", "es": "OpenAI-ES"}[method]
        how = (f"{name} ({opt['generations']} generations of {opt['population']} gain sets, step {opt['step_size']:g} "
               f"in log gain" + (", started from the grid's best" if opt.get("start") == "grid" else "") + ")")
    elif method == "adam":
        how = f"{opt['steps']} Adam steps"
    else:
        how = f"method {method}"
    if o["kind"] == "success":
        objective = ("the success surrogate of the spec (softplus margins relative to each bound, temperature "
                     f"{o['temperature']:g}" + (f", + {o['cvar_weight']:g} CVaR{o['cvar_level']:g}" if o["cvar_weight"] else "")
                     + ")")
    else:
        objective = (f"mean + {o['cvar_weight']:g} CVaR{o['cvar_level']:g} of {o['metric']} "
                     f"(+ {o['overshoot_weight']:g}/deg overshoot, {o['chattering_weight']:g}/N TV(u), "
                     f"{o['invalid_weight']:g} invalid)")
    g = payload["grid"]
    return (f"Tuning (tabjax.tune): {how}, minimising {objective}, the same for every controller, over the same "
            f"{payload['train_count']} training draws (seed {payload['seed']}). Baseline: a {g['points']} x "
            f"{g['points']} log grid, {g['decades']:g} decade either side of the defaults, over each law's two most "
            "important gains, on the same training draws. Tuned or grid gains replace the defaults only if they meet "
            f"the spec on more of {payload['validation_count']} validation draws of their own (seed "
            f"{payload['validation_seed']}) by an exact McNemar test at 5 %; otherwise the defaults are kept.")


def _preamble(payload: dict) -> list:
    spec = ", ".join(f"{k} <= {v:g}" for k, v in payload["spec"].items()) or "none"
    return [f"Held-out set: {payload['heldout_count']} draws of `{payload['set']}` (seed {payload['heldout_seed']}), "
            f"{payload['final_time_s']:g} s each. " + _method_words(payload)
            + (" **Quick mode: a small run of the same code, not a result.**" if payload["quick"] else ""),
            "", f"Meets spec: a valid rollout with {spec}. Differences: meets-spec rate in percentage points on the "
            "same held-out draws, with a paired bootstrap 95 % interval, the draws gained and lost, and McNemar's "
            "exact p. ITAE [deg s²], settling, TV(u), chattering power and effort: medians and p95 over the valid "
            "rollouts.", ""]


def _selection_words(selection: dict) -> str:
    return ("kept" if selection["keep"] == "tuned" else "defaults kept") + f": {selection['reason']}"


def controller_markdown(payload: dict, controller: str) -> str:
    """``<controller>.md``: its default, grid and tuned gains on the held-out set."""
    r = payload["controllers"][controller]
    lines = [f"# {controller} on `{payload['set']}` (held-out)", "", *_preamble(payload), COLUMNS, RULE,
             *(_row(label, r["heldout"][label]) for label in ("default", "grid", "tuned")), "",
             "| paired difference (held-out) | meets spec, points [95 % CI] |", "|---|---|",
             *(f"| {k.replace('-', ' - ')} | {_difference(d)} |" for k, d in r["differences"].items()), ""]
    failed = {label: row["failed"] for label, row in r["heldout"].items() if row["failed"]}
    if failed:
        lines += ["Invalid rollouts: " + "; ".join(f"{label}: " + ", ".join(f"{n} {k}" for k, n in f.items())
                                                   for label, f in failed.items()) + ".", ""]
    s, b, tl = r["settings"], r["budget"], r["training_loss"]
    how = " (tuning reused from an earlier run)" if r["reused"] else f"; tuned in {r['tuning_s']:.0f} s"
    lines += [f"Run at T = {s['control_period_s']:g} s ({s['loop']} loop, {s['n_steps']} samples, {s['dtype']}). "
              f"Budget: {b['search_gain_sets']} searched and {b['grid_gain_sets']} grid gain sets x {b['train_draws']} "
              f"training draws{how}. Training loss: defaults {_g(tl.get('default'), '.4g')}, search "
              f"{_g(tl.get('search'), '.4g')}, grid {_g(tl.get('grid'), '.4g')}.", "",
              f"- Tuned ({r['method']['used']}): {_selection_words(r['selection'])}.",
              f"- Grid over {', '.join(f'`{x}`' for x in r['grid_leaves'])}: {_selection_words(r['grid_selection'])}.",
              "", "| leaf | default | grid | tuned | searched (before the validation test) |", "|---|---|---|---|---|"]
    fmt = lambda v: ", ".join(_g(x, ".4g") for x in (v if isinstance(v, list) else [v]))
    for leaf in r["leaves"]:
        lines.append(f"| `{leaf}` | {fmt(r['gains']['default'][leaf])} | {fmt(r['gains']['grid'][leaf])} | "
                     f"{fmt(r['gains']['tuned'][leaf])} | {fmt(r['searched_gains']['search'][leaf])} |")
    return "\n".join(lines) + "\n"


def groups_markdown(payload: dict, order: list) -> list:
    """Where each law wins: the tuned meets-spec rate in each group of every ``groups``
    coordinate (the best in bold)."""
    lines = []
    first = payload["controllers"][order[0]]["heldout"]["tuned"].get("groups", {})
    for g, values in first.items():
        lines += ["", f"Tuned, meets spec by `{g}` (draws that meet it / draws; the best in bold):", "",
                  f"| {g} | " + " | ".join(order) + " |", "|---|" + "---|" * len(order)]
        for v in values:
            counts = [payload["controllers"][c]["heldout"]["tuned"]["groups"][g][v] for c in order]
            rates = [k / n if n else 0.0 for k, n in counts]
            best = max(rates)
            cells = [(f"**{k}/{n}**" if r == best and best > 0 else f"{k}/{n}") for (k, n), r in zip(counts, rates)]
            lines.append(f"| {v} | " + " | ".join(cells) + " |")
    return lines


def summary_markdown(payload: dict) -> str:
    """``summary.md``: every controller's tuned gains on the held-out set, best first; the paired
    differences against the defaults and the grid; the defaults' and the grid's tables."""
    ctl = payload["controllers"]
    order = sorted(ctl, key=lambda c: (-ctl[c]["heldout"]["tuned"]["success"],
                                       ctl[c]["heldout"]["tuned"].get("itae", {}).get("median") or math.inf))
    lines = ["# Equal comparison on `" + payload["set"] + "`", "", *_preamble(payload),
             COLUMNS.replace("| gains |", "| controller (tuned) |"), RULE,
             *(_row(c, ctl[c]["heldout"]["tuned"]) for c in order), "",
             "Paired differences on the held-out draws (meets spec, percentage points [95 % CI]):", "",
             "| controller | tuned - default | grid - default | tuned - grid | tuned gains |", "|---|---|---|---|---|"]
    for c in order:
        d = ctl[c]["differences"]
        kept = "validated" if ctl[c]["selection"]["keep"] == "tuned" else "defaults kept"
        lines.append(f"| {c} | {_difference(d['tuned-default'])} | {_difference(d['grid-default'])} | "
                     f"{_difference(d['tuned-grid'])} | {kept} |")
    for label in ("default", "grid"):
        lines += ["", f"At the {'default gains' if label == 'default' else 'grid baseline gains'}:", "",
                  COLUMNS.replace("| gains |", f"| controller ({label}) |"), RULE,
                  *(_row(c, ctl[c]["heldout"][label]) for c in order)]
    lines += groups_markdown(payload, order)
    lines += ["", "Each controller's gains, tests and invalid rollouts: `<controller>.md`; every held-out rollout: "
              "`heldout.csv`; each tuning run: `tuning/<controller>/` (gains.json, history.csv, grid.csv).", ""]
    return "\n".join(lines)
