"""report.md of a sweep (tabjax.report._sweep_report) against the committed results: the counts,
valid and meets-spec intervals, medians and p95 it prints are recomputed here from metrics.csv with
plain NumPy and an independently written Wilson interval, not copied from summary.json."""
import copy
import csv
import json
import math
import re
import shutil

import numpy as np
import pytest
from scipy.stats import norm

from tabjax.report import _sweep_report as sweep_report

from cli_helpers import ROOT  # noqa: E402  (the repository, one definition)
SWEEPS = ["friction_grid", "hardware_monte_carlo", "actuator_grid", "sensing_grid", "transmission_grid"]
DEFAULT_HEADLINE = ["itae", "settling_time_s", "final_error_deg", "tv_u"]
VALID_HEADER = ["controller", "rollouts", "valid", "valid [95 % CI]"]
SPEC_HEADER = ["meets spec", "meets spec [95 % CI]"]


def load(name):
    directory = ROOT / "results" / name
    return (json.loads((directory / "summary.json").read_text()),
            json.loads((directory / "manifest.json").read_text()))


def fmt(x):
    return format(float(x), ".4g")


def wilson(k, n):
    """The Wilson score interval, written as (k + z²/2)/(n + z²) ± z √n/(n + z²) √(p̂ q̂ + z²/4n)."""
    z = norm.ppf(0.975)
    p = k / n
    centre = (k + z * z / 2) / (n + z * z)
    half = z * math.sqrt(n) / (n + z * z) * math.sqrt(p * (1 - p) + z * z / (4 * n))
    return (0.0 if k == 0 else max(0.0, centre - half)), (1.0 if k == n else min(1.0, centre + half))


def cells(line):
    """The cells of a table row (an escaped \\| stays inside its cell)."""
    return [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]


def tables(text):
    """Every Markdown table: (header cells, rows of cells), in order."""
    found, lines = [], text.splitlines()
    i = 0
    while i < len(lines):
        if lines[i].startswith("|") and i + 1 < len(lines) and lines[i + 1].startswith("|---"):
            header, rows, i = cells(lines[i]), [], i + 2
            while i < len(lines) and lines[i].startswith("|"):
                rows.append(cells(lines[i]))
                i += 1
            found.append((header, rows))
        else:
            i += 1
    return found


def by_controller(rows):
    return {row[0].strip("`"): row for row in rows}


def metric_table(text, metric):
    hits = [(h, r) for h, r in tables(text) if f"(`{metric}`)" in h[0]]
    assert hits, f"no table for {metric}"
    header, rows = hits[0]
    assert header[1:] == ["median", "p95", "CVaR95"]
    return header, by_controller(rows)


def read_csv(name):
    """(columns, rows as dicts of strings) of a committed sweep's metrics: its metrics.csv, or the
    metrics.parquet that a large sweep commits instead, read with pyarrow alone."""
    path = ROOT / "results" / name / "metrics.csv"
    if not path.exists():
        import pyarrow.parquet as pq

        table = pq.read_table(path.with_suffix(".parquet")).to_pydict()
        shown = {k: ["" if v is None or v != v else repr(v) if isinstance(v, float) else str(v) for v in vs]
                 for k, vs in table.items()}
        return list(shown), [dict(zip(shown, values)) for values in zip(*shown.values())]
    with open(path, newline="") as handle:
        reader = csv.DictReader(handle)
        return reader.fieldnames, list(reader)


@pytest.mark.parametrize("name", SWEEPS)
def test_report_numbers_equal_a_recomputation_from_metrics_csv(name):
    summary, manifest = load(name)
    text = sweep_report.render(summary, manifest)
    fields, rows = read_csv(name)
    wanted = [m for m in (manifest["definition"].get("figures", {}).get("metrics") or DEFAULT_HEADLINE) if m != "status"]
    headline = [m for m in wanted if m in fields]
    assert headline, "the committed sweeps all have headline metrics"
    spec = manifest["definition"].get("spec") or {}
    assert "success" not in text.lower()   # valid is status ok; meeting the spec is the other rate
    header, valid = next((h, r) for h, r in tables(text) if h[:4] == VALID_HEADER)
    assert header == VALID_HEADER + (SPEC_HEADER if spec else [])
    valid = by_controller(valid)
    controllers = list(dict.fromkeys(row["controller"] for row in rows))
    assert list(valid) == controllers
    for c in controllers:
        mine = [row for row in rows if row["controller"] == c]
        ok = [row for row in mine if row["status"] == "ok"]
        n, k = len(mine), len(ok)
        lo, hi = wilson(k, n)
        assert valid[c][1:4] == [str(n), str(k), f"{fmt(100 * k / n)} % [{fmt(100 * lo)}, {fmt(100 * hi)}]"], c
        if spec:   # a row with an empty (failed: never reached) bounded metric never meets it
            good = sum(all(row[m] != "" and float(row[m]) <= b for m, b in spec.items()) for row in ok)
            lo, hi = wilson(good, n)
            assert valid[c][4:] == [str(good), f"{fmt(100 * good / n)} % [{fmt(100 * lo)}, {fmt(100 * hi)}]"], c
        for m in headline:
            _, table = metric_table(text, m)
            values = np.array([float(row[m]) if row[m] != "" else np.nan for row in ok])
            values = values[np.isfinite(values)]
            if values.size == 0:
                assert table[c][1:3] == ["—", "—"], (c, m)
                continue
            p50, p95 = np.percentile(values, [50, 95])
            assert table[c][1:3] == [fmt(p50), fmt(p95)], (c, m)


def test_metric_headers_carry_the_unit():
    text = sweep_report.render(*load("hardware_monte_carlo"))
    assert metric_table(text, "itae")[0][0] == "ITAE (`itae`) [deg s²]"
    assert metric_table(text, "settling_time_s")[0][0].endswith("[s]")
    assert metric_table(text, "tv_u")[0][0].endswith("[N]")
    assert "are over the valid rollouts" in text and "valid when its status is `ok`" in text


def handmade(failures, count=10, parts=None, groups=None):
    """A two-controller summary and manifest: controller "a" with the given failures, "b" all ok."""
    def stats(n, fails):
        k = n - sum(fails.values())
        lo, hi = wilson(k, n)
        return {"count": n, "valid": k, "valid_rate": k / n, "valid_rate_ci95": [lo, hi], "failures": dict(fails),
                "metrics": {"itae": {"mean": 1.0, "std": 0.0, "p5": 1.0, "p50": 1.25, "p95": 2.5, "cvar95": 3.0}}}

    block = {"a": stats(count, failures), "b": stats(count, {})}
    summary = {"sweep": "handmade", "digest": "0123456789abcdef", "by_controller": block}
    definition = {"description": "a handmade sweep", "controllers": ["a", "b"], "seed": 3,
                  "base": {"experiment": "tracking_step", "dtype": "float64"},
                  "axis": [{"leaf": "friction.amplitude", "linspace": [0.0, 4.0, count]}],
                  "figures": {"metrics": ["itae", "status"]}}
    if parts:
        summary["by_part"] = {p: copy.deepcopy(block) for p in parts}
        del definition["axis"]
        definition["part"] = [{"name": "a_b", "axis": [{"leaf": "gains.a", "logspace": [0.5, 50.0, 16]},
                                                       {"leaf": "gains.b", "linspace": [0.0, 8.0, 16]}]},
                              {"name": "delta", "axis": [{"leaf": "gains.boundary_layer", "logspace": [0.005, 2.0, 32]}]}]
    if groups:
        summary["by_group"] = groups
    manifest = {"sweep": "handmade", "source": "/somewhere/else/handmade.toml", "digest": "0123456789abcdef",
                "definition": definition, "quick": False, "seed": 3, "rollouts": 2 * count,
                "jobs": [{"part": "", "controller": c, "rollouts": count} for c in ("a", "b")],
                "git_commit": "abcdef0123456789", "dtype": ["float64"], "wall_time_s": 1.5, "figures": []}
    return summary, manifest


def test_failure_table_counts_and_shares():
    text = sweep_report.render(*handmade({"diverged": 3, "nonfinite": 1}))
    header, rows = next((h, r) for h, r in tables(text) if h[:2] == ["controller", "rollouts"] and len(h) > 2
                        and h[2] != "valid")
    assert header == ["controller", "rollouts", "`diverged`", "`nonfinite`"]  # no left_model: none failed so
    rows = by_controller(rows)
    assert rows["a"] == ["`a`", "10", "3 (30 %)", "1 (10 %)"]
    assert rows["b"] == ["`b`", "10", "0 (0 %)", "0 (0 %)"]
    assert "- `diverged`:" in text and "- `nonfinite`:" in text and "- `left_model`:" not in text
    assert "No rollout failed." not in text


def test_no_failure_is_one_sentence():
    text = sweep_report.render(*handmade({}))
    section = text.split("## Failures by status")[1].split("##")[0]
    assert section.strip().splitlines()[0] == "No rollout failed."
    assert not any(h[2:] and h[2].startswith("`") for h, _ in tables(section))


def test_parts_give_one_table_per_part():
    summary, manifest = handmade({"left_model": 2}, parts=["a_b", "delta"])
    text = sweep_report.render(summary, manifest)
    for part in ("a_b", "delta"):
        assert f"### Part `{part}`" in text
        after = text.split(f"### Part `{part}`")[1]
        header, rows = tables(after)[0]
        assert header == VALID_HEADER and by_controller(rows)["a"][1:3] == ["10", "8"]
    assert sum(h == VALID_HEADER for h, _ in tables(text)) == 3  # all, a_b, delta
    assert "16 × 16 grid" in text and "32 points" in text and "part `delta`" in text


def test_groups_give_a_valid_table_per_group():
    summary, _ = handmade({})
    groups = {"friction.family": {"lugre": copy.deepcopy(summary["by_controller"]),
                                  "dahl": handmade({"diverged": 5})[0]["by_controller"]}}
    summary, manifest = handmade({}, groups=groups)
    text = sweep_report.render(summary, manifest)
    assert "### By `friction.family`" in text
    header, rows = tables(text.split("### By `friction.family`")[1])[0]
    assert header == ["`friction.family`", "`a`", "`b`"]
    rows = by_controller(rows)
    lo, hi = wilson(5, 10)
    assert rows["dahl"][1] == f"5/10 = 50 % [{fmt(100 * lo)}, {fmt(100 * hi)}]"
    assert rows["lugre"][2] == f"10/10 = 100 % [{fmt(100 * wilson(10, 10)[0])}, 100]"


def with_spec(summary, meets):
    """summary with a [spec] and ``meets`` rows of controller "a" meeting it (all of "b"'s)."""
    summary = copy.deepcopy(summary)
    summary["spec"] = {"settling_time_s": 3.0, "final_error_deg": 0.05}
    for block in [summary["by_controller"]] + [g for groups in (summary.get("by_group") or {}).values()
                                               for g in groups.values()]:
        for c, stats in block.items():
            k, n = (meets if c == "a" else stats["valid"]), stats["count"]
            stats.update({"meets_spec": k, "meets_spec_rate": k / n, "meets_spec_rate_ci95": list(wilson(k, n))})
    return summary


def test_a_spec_gives_meets_spec_beside_valid_per_controller_and_group():
    summary, _ = handmade({"diverged": 3})
    groups = {"friction.family": {"lugre": copy.deepcopy(summary["by_controller"])}}
    summary, manifest = handmade({"diverged": 3}, groups=groups)
    text = sweep_report.render(with_spec(summary, 4), manifest)
    header, rows = next((h, r) for h, r in tables(text) if h[:4] == VALID_HEADER)
    assert header == VALID_HEADER + SPEC_HEADER
    lo, hi = wilson(4, 10)
    assert by_controller(rows)["a"][1:] == ["10", "7", f"70 % [{fmt(100 * wilson(7, 10)[0])}, {fmt(100 * wilson(7, 10)[1])}]",
                                            "4", f"40 % [{fmt(100 * lo)}, {fmt(100 * hi)}]"]
    assert "`settling_time_s` ≤ 3 s, `final_error_deg` ≤ 0.05 deg (a failed rollout never meets it)" in text
    group = text.split("### By `friction.family`")[1]
    assert "Valid / rollouts" in group and "Meeting the spec / rollouts" in group
    spec_rows = by_controller(tables(group.split("Meeting the spec")[1])[0][1])
    assert spec_rows["lugre"][1] == f"4/10 = 40 % [{fmt(100 * lo)}, {fmt(100 * hi)}]"
    assert "success" not in text.lower()


def test_a_summary_written_before_sweeps_said_valid_renders_the_same():
    """An older summary.json (ok, success_rate, success_rate_ci95) renders as one with the keys of now."""
    summary, manifest = handmade({"nonfinite": 2}, parts=["a_b", "delta"])
    old = copy.deepcopy(summary)
    for block in [old["by_controller"], *old["by_part"].values()]:
        for stats in block.values():
            stats["ok"], stats["success_rate"], stats["success_rate_ci95"] = (
                stats.pop("valid"), stats.pop("valid_rate"), stats.pop("valid_rate_ci95"))
    assert sweep_report.render(old, manifest) == sweep_report.render(summary, manifest)


@pytest.mark.parametrize("name", SWEEPS)
def test_every_figure_is_an_image_link_to_an_existing_file(name):
    summary, manifest = load(name)
    text = sweep_report.render(summary, manifest)
    links = {target: alt for alt, target in re.findall(r"!\[([^\]]+)\]\(([^)]+)\)", text)}
    assert manifest["figures"] and set(manifest["figures"]) == set(links)
    for file in manifest["figures"]:
        assert (ROOT / "results" / name / file).is_file(), file
    assert text.index("## Figures") < text.index("![")
    assert text.rstrip().splitlines()[-1].startswith(f"Written by `tabjax sweep {name}`")


def test_captions():
    parts = ["a_b"]
    assert sweep_report.caption("heatmap_iae.png", parts) == "IAE over the swept plane"
    assert sweep_report.caption("heatmap_status.png", parts) == "status over the swept plane"
    assert sweep_report.caption("cdf_itae.png", parts) == "CDF of ITAE"
    assert sweep_report.caption("comparison.png", parts) == "comparison of the controllers"
    assert sweep_report.caption("heatmap_a_b_settling_time_s.png", parts) == "settling time over the swept plane (part a_b)"
    assert sweep_report.caption("line_iae.png", []) == "IAE along the swept axis"


def test_write_is_atomic_output_of_render_and_deterministic(tmp_path):
    directory = tmp_path / "friction_grid"
    shutil.copytree(ROOT / "results" / "friction_grid", directory)
    path = sweep_report.write(directory)
    assert path == directory / "report.md"
    summary, manifest = load("friction_grid")
    first, second = sweep_report.render(summary, manifest), sweep_report.render(summary, manifest)
    assert first == second == path.read_text()
    assert not [p for p in directory.iterdir() if p.name.startswith(".report.md.")]  # no temporary left
    assert sweep_report.write(directory).read_text() == first


def test_definition_paragraph_names_axes_shape_and_provenance():
    text = sweep_report.render(*load("friction_grid"))
    paragraph = text.split("\n\n")[1]
    assert "`friction.amplitude`" in paragraph and "`friction.frequency_rad_s`" in paragraph
    assert "32 × 32 grid" in paragraph and "4096 rollouts" in paragraph
    assert "`friction_grid.toml`" in paragraph and "/work/" not in paragraph  # the basename only
    assert "`ed193036d9b1b970`" in paragraph and "seed 0" in paragraph and "not `--quick`" in paragraph
    assert "`tracking_step`" in paragraph and "float32" in paragraph and "N" in paragraph

    summary, manifest = load("hardware_monte_carlo")
    paragraph = sweep_report.render(summary, manifest).split("\n\n")[1]
    assert "4096 joint random draws" in paragraph
    for ax in manifest["definition"]["axis"]:
        column = ax["leaf"] + ("_ratio" if ax.get("relative") else "")
        assert f"`{column}`" in paragraph, column
    assert "`hardware` input channel" in paragraph and "`mixture` friction" in paragraph and "over 5 s" in paragraph


def test_a_quick_run_says_so_and_shows_the_shrunk_grid():
    summary, manifest = load("friction_grid")
    manifest = {**manifest, "quick": True, "rollouts": 64,
                "jobs": [{**j, "rollouts": 16} for j in manifest["jobs"]]}
    paragraph = sweep_report.render(summary, manifest).split("\n\n")[1]
    assert "4 × 4 grid" in paragraph and "`--quick` run" in paragraph and "over 4 s" in paragraph


def test_missing_statistics_print_a_dash():
    summary, manifest = handmade({})
    summary["by_controller"]["a"]["metrics"]["itae"] = {k: None for k in ("mean", "std", "p5", "p50", "p95", "cvar95")}
    _, rows = metric_table(sweep_report.render(summary, manifest), "itae")
    assert rows["a"][1:] == ["—", "—", "—"] and rows["b"][1:] == ["1.25", "2.5", "3"]
