"""report.md of ``tabjax margins``: the margins table, the nominal verdicts, the Lyapunov
diagnostics, the linear margins and, for each axis that is not monotone, its tested points."""
from __future__ import annotations

import itertools

from tabjax.definitions._margins import BY_NAME


def report_markdown(results: dict) -> str:
    """report.md: the margins table, the nominal verdicts, Lyapunov diagnostics, linear margins."""
    lines = ["# Stability margins", "",
             f"Set: {', '.join(results['experiments'])}, tf = {results['final_time_s']:g} s. Search: "
             f"{results['search']['points']} candidates x {results['search']['rounds']} rounds"
             + (f", then a probe beyond the first failure up to {results['search']['probe_span']:g}x it on a lattice "
                f"of {results['search']['probe_step']:.0%} steps (every sample, for delays)."
                if results["search"].get("probe_span", 1.0) > 1 else "."), "",
             "## Specification and nominal verdict", ""]
    for c, n in results["nominal"].items():
        spec = ", ".join(f"{k} <= {v:g}" for k, v in n["spec"].items() if v < 1e8) or "valid rollouts only"
        verdict = "meets it" if all(n["passes_spec"]) else "does NOT meet it"
        lines.append(f"- `{c}` ({spec}): {verdict} at nominal; " + "; ".join(
            f"{e}: settling {n['metrics']['settling_time_s'][i]:.3g} s, final error {n['metrics']['final_error_deg'][i]:.3g} deg"
            for i, e in enumerate(n["experiments"])))
    lines += ["", "## Empirical margins (the value beyond which every tested point fails; the first failing value "
              "beyond it in brackets; * not monotone, see below)", "",
              "| margin | " + " | ".join(results["empirical"]) + " |", "|---|" + "---|" * len(results["empirical"])]
    names = list(dict.fromkeys(name for table in results["empirical"].values() for name in table))
    for name in names:
        cells = []
        for c, table in results["empirical"].items():
            r = table.get(name)
            if r is None:
                cells.append("not searched")
            elif r.get("not_applicable"):
                cells.append("n/a")
            elif r["fails_at_nominal"]:
                cells.append("fails at nominal")
            else:
                cells.append(f"{r['margin']:.4g}" + (" (beyond range)" if r["beyond_limit"] else f" [{r['first_fail']:.4g}]")
                             + (" *" if r.get("non_monotone") else ""))
        lines.append(f"| {BY_NAME[name].description} [{BY_NAME[name].unit}] | " + " | ".join(cells) + " |")
    lines += non_monotone_markdown(results)
    lyap = {c: n["lyapunov"] for c, n in results["nominal"].items() if "lyapunov" in n}
    if lyap:
        lines += ["", "## Lyapunov diagnostics along the nominal trajectories (empirical)", "",
                  "Fraction of samples outside the boundary layer |s| > Delta that violate the reaching condition "
                  "s s_dot <= -eta |s|, and the slack b - (max |P - theta^T phi| + max |F_f - F_hat|) of the sufficient "
                  "condition b >= |eps| + rho (after the fuzzy weights have had time to converge). Empirical: taken "
                  "on the simulated trajectories, not a proof.", "",
                  "| controller | experiment | outside layer | reaching violations | max fuzzy residual [N] | max TDE error [N] | slack [N] |",
                  "|---|---|---|---|---|---|---|"]
        for c, d in lyap.items():
            for i, e in enumerate(results["nominal"][c]["experiments"]):
                lines.append(f"| {c} | {e} | {d['outside_layer_fraction'][i]:.3g} | {d['reaching_violation_fraction'][i]:.3g} | "
                             f"{d['max_fuzzy_residual_N'][i]:.3g} | {d['max_tde_error_after_N'][i]:.3g} | "
                             f"{d['sufficient_condition_slack_N'][i]:.3g} |")
    if results["linear"]:
        lines += ["", "## Linear margins of the comparators (plant linearised at rest)", "",
                  "| controller | angle [deg] | gain margin down / up | phase margin [deg] | crossover [rad/s] | delay margin [s] | disk margin alpha | disk gain interval |",
                  "|---|---|---|---|---|---|---|---|"]
        for c, table in results["linear"].items():
            for angle, m in table.items():
                fmt = lambda v: f"{v:.3g}" if isinstance(v, (int, float)) else str(v)
                lines.append(f"| {c} | {angle} | {fmt(m['gain_margin_lower'])} / {fmt(m['gain_margin_upper'])} | "
                             f"{fmt(m['phase_margin_deg'])} | {fmt(m['gain_crossover_rad_s'])} | {fmt(m['delay_margin_s'])} | "
                             f"{fmt(m['disk_margin_alpha'])} | [{fmt(m['disk_gain_interval'][0])}, {fmt(m['disk_gain_interval'][1])}] |")
    lines += ["", f"Computed in {results['wall_time_s']:.0f} s."]
    return "\n".join(lines) + "\n"


def decided_text(d) -> str:
    if not d:
        return ""
    where = f" ({d['experiment']})" if d.get("experiment") else ""
    if d["metric"] == "status":
        return f"status {d['value']}{where}"
    return f"{d['metric']} {d['value']:.4g} {'<=' if d['value'] <= d['bound'] else '>'} {d['bound']:g}{where}"


RUN_ENDS = 3  # report.md shows a run of more than 2 RUN_ENDS + 1 equal verdicts by its ends


def non_monotone_markdown(results: dict) -> list[str]:
    """For each axis flagged not monotone: the tested points from the last pass before the first
    failure to the first failure beyond the margin, in order along the axis (a long run of equal
    verdicts by its first and last RUN_ENDS points)."""
    lines = []
    for c, table in results["empirical"].items():
        for name, r in table.items():
            if not r.get("non_monotone"):
                continue
            if not lines:
                lines += ["", "## Axes where pass/fail is not monotone", "",
                          "A pass lies beyond a failure: the margin is the value beyond which every tested point "
                          "fails (probed up to the value given), not the first failure.", ""]
            pts, unit = r["points"], BY_NAME[name].unit
            first = next(i for i, p in enumerate(pts) if not p["passes"])
            last = next((i for i, p in enumerate(pts) if r["first_fail"] is not None and p["value"] == r["first_fail"]),
                        len(pts) - 1)
            shown = pts[max(first - 1, 0):last + 1]
            probe = "" if r.get("probed_to") is None else (
                f" (the probe's lattice reached {r['probed_to']:.4g} {unit}"
                + (", the search limit" if r["probed_to"] == r.get("limit") else "")
                + f"; {sum(p['phase'] == 'probe' for p in pts)} points probed)")
            lines += [f"### `{c}` {BY_NAME[name].description}", "",
                      f"First failure at {r['earliest_fail']:.4g} {unit}; margin {r['margin']:.4g} {unit}; "
                      + ("no failure beyond it up to the limit." if r["first_fail"] is None else
                         f"every tested point from {r['first_fail']:.4g} {unit} on fails{probe}."),
                      "", f"| {name} [{unit}] | verdict | decided by | tested in |", "|---|---|---|---|"]
            row = lambda p: (f"| {p['value']:.5g} | {'pass' if p['passes'] else 'FAIL'} | {decided_text(p['decided_by'])} | "
                             f"{p['phase']} |")
            for _, run in itertools.groupby(shown, key=lambda p: p["passes"]):  # long runs: their ends
                run = list(run)
                if len(run) > 2 * RUN_ENDS + 1:
                    lines += [row(p) for p in run[:RUN_ENDS]]
                    lines.append(f"| ... | {len(run) - 2 * RUN_ENDS} more {'pass' if run[0]['passes'] else 'FAIL'} "
                                 "(margins.json lists them) | | |")
                    lines += [row(p) for p in run[-RUN_ENDS:]]
                else:
                    lines += [row(p) for p in run]
            lines.append("")
    return lines[:-1]
