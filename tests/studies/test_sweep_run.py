"""Sweep execution: determinism, chunk-size and device invariance, resume after kill -9,
NaN isolation, output schema, and the paper sweep against tabjax.studies.paper."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tabjax.report import results, stats
from tabjax.studies import _chunks as chunks, sweep
from tabjax.definitions import _sweep as sweepdef
from tabjax.sim._metrics import METRIC_NAMES

from definition_files import AFSMC_SETTINGS, DROP, edit
from sweep_helpers import ROOT, TINY, files, run_cli, write

TWO_DEVICES = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}


def _run(path, out, **kw):
    plan = sweepdef.resolve(str(path), **{k: v for k, v in kw.items() if k in ("quick", "overrides")})
    return sweep.run(plan, Path(out), chunk=kw.get("chunk", 512), progress=False), plan


@pytest.mark.slow
def test_output_schema(tmp_path):
    info, plan = _run(write(tmp_path), tmp_path / "out")
    out = tmp_path / "out"
    header = (out / "metrics.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["index", "controller", "friction.amplitude", "friction.frequency_rad_s"]
    assert header[-1] == "status" and set(header[4:-1]) <= set(METRIC_NAMES)
    loaded = results.load(out)
    frame = loaded.to_pandas()
    assert len(loaded) == 48 and set(frame["controller"]) == {"afsmc", "pid"}
    summary = json.loads((out / "summary.json").read_text())
    for ctrl in ("afsmc", "pid"):
        block = summary["by_controller"][ctrl]
        assert block["count"] == 24 and 0 <= block["valid_rate_ci95"][0] <= block["valid_rate_ci95"][1] <= 1
        for values in block["metrics"].values():
            assert set(values) == {"mean", "std", "p5", "p50", "p95", "cvar95"}
    manifest = json.loads((out / "manifest.json").read_text())
    for key in ("definition", "digest", "seed", "versions", "git_commit", "devices", "dtype", "wall_time_s",
                "compile_time_s", "rollouts_per_s", "rollout_steps_per_s"):
        assert key in manifest
    assert manifest["versions"]["jax"] and manifest["seed"] == 3
    assert {"heatmap_iae.png", "heatmap_status.png", "comparison.png"} <= set(manifest["figures"])
    assert not (out / chunks.STATE_DIR).exists()


@pytest.mark.slow
def test_same_seed_identical_files_and_chunk_size_invariance(tmp_path):
    path = write(tmp_path)
    _run(path, tmp_path / "a", chunk=512)
    _run(path, tmp_path / "b", chunk=512)
    _run(path, tmp_path / "c", chunk=5)
    assert files(tmp_path / "a") == files(tmp_path / "b")
    assert files(tmp_path / "a") == files(tmp_path / "c")


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_files_are_byte_identical_for_any_device_count_and_chunk_size(tmp_path, monkeypatch, dtype):
    # 8 rows per device program: a job of 24 rollouts runs as 3 calls on one device, as 2 calls
    # (the last one padded) on two, in chunks of 8, 16 or 24 rows
    monkeypatch.setattr(chunks, "DEVICE_ROWS", 8)
    plan = sweepdef.resolve(str(write(tmp_path)), overrides=[("base.dtype", dtype)])
    assert chunks.rows_per_device(plan) == 8 and chunks.chunk_size_for(plan, 5) == 8
    runs = {}
    for devices, chunk in [(1, 512), (2, 512), (2, 5), (1, 16)]:
        out = tmp_path / f"d{devices}c{chunk}"
        info = sweep.run(plan, out, chunk=chunk, n_devices=devices, progress=False)
        assert info["rows_per_device"] == 8 and info["chunk_size"] == chunks.chunk_size_for(plan, chunk)
        runs[(devices, chunk)] = files(out)
    first = runs[(1, 512)]
    assert all(r == first for r in runs.values()), [k for k, r in runs.items() if r != first]


@pytest.mark.slow
def test_one_and_two_devices_give_identical_files_where_rollouts_chatter(tmp_path):
    # SMPI through every friction family and both measurements, float64: rows that chatter and
    # diverge grow any last-bit difference between two compiled programs into other metrics and
    # statuses (a program sharded over two devices and the one-device program differed so)
    common = ["monte_carlo", "--quick", "--set", 'controllers=["smpi"]', "--set", "base.final_time_s=1",
              "--dtype", "float64"]
    # in this process where it has two devices (conftest: one per core), else in a process of two
    import jax

    process = jax.local_device_count() < 2
    one = run_cli(*common, "--out", tmp_path / "one", "--devices", "1", env=TWO_DEVICES if process else None,
                  process=process)
    two = run_cli(*common, "--out", tmp_path / "two", "--devices", "2", env=TWO_DEVICES if process else None,
                  process=process)
    assert one.returncode == 0 and two.returncode == 0, (one.stderr, two.stderr)
    assert len(json.loads((tmp_path / "two" / "manifest.json").read_text())["devices"]) == 2
    statuses = results.load(tmp_path / "one").to_pandas()["status"]
    assert (statuses != "ok").any() and (statuses == "ok").any()   # the case: some rows fail
    assert files(tmp_path / "one") == files(tmp_path / "two")


@pytest.mark.slow
def test_resume_after_kill_equals_an_uninterrupted_run(tmp_path):
    # three parts of 16 rollouts: 6 jobs of one chunk each (a chunk holds at least one
    # per-device program's rows, here 16)
    parts = [{"name": f"p{j}", "axis": [{"leaf": "friction.amplitude", "linspace": [0.0, 3.0, 16]},
                                        {"leaf": "friction.frequency_rad_s", "values": [0.5 + 2 * j]}]} for j in range(3)]
    text = edit(TINY, {"base.final_time_s": 1.5, "axis": DROP, "part": parts})
    path = write(tmp_path, text)
    reference = run_cli(path, "--out", tmp_path / "ref", "--chunk-size", "8")
    assert reference.returncode == 0, reference.stderr
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "tabjax.sweep", str(path), "--out", str(out), "--chunk-size", "8"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    state = out / chunks.STATE_DIR
    deadline = time.time() + 300
    while time.time() < deadline and len(list(state.glob("job*_chunk*.npz"))) < 2:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(list(state.glob("job*_chunk*.npz")))
    chunk = json.loads((state / "state.json").read_text())["chunk_size"]
    total = 6 * -(-16 // chunk)
    assert chunk == 16 and 2 <= done < total and not (out / "metrics.csv").exists()
    # a changed definition is refused (exit 2), and nothing is lost
    changed = write(tmp_path, edit(text, {"seed": 4}), "changed.toml")
    refused = run_cli(changed, "--out", out, "--chunk-size", "8")
    assert refused.returncode == 2 and "--fresh" in refused.stderr
    assert len(list(state.glob("job*_chunk*.npz"))) == done
    resumed = run_cli(path, "--out", out, "--chunk-size", "8")
    assert resumed.returncode == 0, resumed.stderr
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["chunks_reused"] == done and manifest["chunks_run"] == total - done
    assert files(tmp_path / "ref") == files(out)
    rows = (out / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 6 * 16 and len(set(rows)) == len(rows)  # no row lost or repeated
    # --fresh discards the old chunks and accepts the changed definition
    fresh = run_cli(changed, "--out", out, "--chunk-size", "8", "--fresh")
    assert fresh.returncode == 0 and json.loads((out / "manifest.json").read_text())["seed"] == 4


def test_diverging_members_are_counted_and_do_not_poison_statistics(tmp_path):
    definition = {"description": "some members diverge", "controllers": ["afsmc"],
                  "base": {"final_time_s": 0.5, "dtype": "float64", "settings": AFSMC_SETTINGS},
                  "axis": [{"leaf": "gains.a", "values": [3.0, 5.0, 300.0, 8.0, 2000.0]}]}
    _run(write(tmp_path, definition, "div.toml"), tmp_path / "out")
    loaded = results.load(tmp_path / "out")
    frame = loaded.to_pandas()
    status = frame["status"]
    assert list(status == "ok") == [True, True, False, True, False]
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())["by_controller"]["afsmc"]
    assert summary["count"] == 5 and summary["valid"] == 3 and sum(summary["failures"].values()) == 2
    ok_iae = frame["iae"][status == "ok"]
    assert np.all(np.isfinite(frame["iae"]))
    assert summary["metrics"]["iae"]["mean"] == pytest.approx(ok_iae.mean(), rel=1e-12)
    assert summary["metrics"]["iae"]["p95"] == pytest.approx(np.percentile(ok_iae, 95), rel=1e-12)
    lo, hi = stats.wilson_interval(3, 5)
    assert summary["valid_rate_ci95"] == pytest.approx([lo, hi])


SPEC_SWEEP = {
    "description": "some members diverge, some meet the spec", "controllers": ["afsmc", "pid"],
    "groups": ["friction.amplitude"],
    "base": {"final_time_s": 0.5, "dtype": "float64", "settings": AFSMC_SETTINGS},
    "axis": [{"leaf": "gains.a", "values": [3.0, 5.0, 300.0, 8.0, 2000.0], "controllers": ["afsmc"]},
             {"leaf": "friction.amplitude", "linspace": [0.0, 3.0, 3]}],
    # iae splits the afsmc's valid rows (4.7472 / 4.7460 / 4.7448) and is small on its diverged ones
    # (0.0018, 2.08: a failure stops accumulating it), overshoot splits the PID's (3.22 / 3.20 / 3.18)
    "spec": {"iae": 4.7462, "overshoot_deg": 3.2},
}


def test_a_spec_counts_the_valid_rows_within_every_bound(tmp_path):
    """meets spec in summary.json and report.md equals a count from the metrics table with
    pandas: status ok and every bounded metric <= its bound; a failed row never meets it, even
    where its (accumulated up to the failure) iae is within the bound."""
    out = tmp_path / "out"
    _run(write(tmp_path, SPEC_SWEEP, "spec.toml"), out)
    frame = results.load(out).to_pandas()
    spec = {"iae": 4.7462, "overshoot_deg": 3.2}
    meets = (frame["status"] == "ok") & (frame["iae"] <= spec["iae"]) & (frame["overshoot_deg"] <= spec["overshoot_deg"])
    failed_within = (frame["status"] != "ok") & (frame["iae"] <= spec["iae"])
    assert failed_within.sum() == 6 and frame["overshoot_deg"][frame["status"] != "ok"].isna().all()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["spec"] == spec
    text = (out / "report.md").read_text()
    for c, block in summary["by_controller"].items():
        mine = frame["controller"] == c
        k, n, valid = int(meets[mine].sum()), int(mine.sum()), int((frame["status"][mine] == "ok").sum())
        assert 0 < k < valid, (c, k, valid)   # the bounds split the valid rows
        assert (block["count"], block["valid"], block["meets_spec"]) == (n, valid, k), c
        assert block["meets_spec_rate"] == k / n and block["meets_spec_rate_ci95"] == pytest.approx(
            list(stats.wilson_interval(k, n)))
        lo, hi = stats.wilson_interval(k, n)
        assert (f"| `{c}` | {n} | {valid} | {100 * valid / n:.4g} % [" in text
                and f"| {k} | {100 * k / n:.4g} % [{100 * lo:.4g}, {100 * hi:.4g}] |" in text), c
    for value, groups in summary["by_group"]["friction.amplitude"].items():
        for c, block in groups.items():
            mine = (frame["controller"] == c) & (frame["friction.amplitude"] == float(value))
            assert block["meets_spec"] == int(meets[mine].sum()) and block["count"] == int(mine.sum()), (value, c)
    assert "Meeting the spec / rollouts" in text and "`iae` ≤ 4.746 deg s, `overshoot_deg` ≤ 3.2 deg" in text
    assert "success" not in text.lower()
    # without a [spec]: valid only, and no meets-spec keys
    plain = tmp_path / "plain"
    _run(write(tmp_path, edit(SPEC_SWEEP, {"spec": DROP}), "plain.toml"), plain)
    summary = json.loads((plain / "summary.json").read_text())
    assert "spec" not in summary and all("meets_spec" not in b for b in summary["by_controller"].values())
    text = (plain / "report.md").read_text()
    assert "meets spec" not in text and "declares no `[spec]`" in text and "success" not in text.lower()


@pytest.mark.slow
def test_paper_sweep_equals_the_paper_cli(tmp_path, paper_results):
    info, plan = _run("paper", tmp_path / "out")
    loaded = results.load(tmp_path / "out")
    frame = loaded.to_pandas()
    metrics = paper_results[0]
    for i in range(len(loaded)):
        exp, ctrl = frame["experiment"][i], frame["controller"][i]
        assert frame["status"][i] == "ok"
        for name, expected in metrics[exp][ctrl].items():
            if name == "status":
                continue
            assert frame[name][i] == pytest.approx(expected, rel=1e-9, abs=1e-12), (exp, ctrl, name)
        for name in METRIC_NAMES:
            if name not in metrics[exp][ctrl]:
                assert np.isnan(frame[name][i]), (exp, ctrl, name)  # not applicable: empty


@pytest.mark.slow
def test_monte_carlo_quick_runs_every_family(tmp_path):
    info, plan = _run("monte_carlo", tmp_path / "out", quick=True, overrides=[("count", 24)])
    loaded = results.load(tmp_path / "out")
    frame = loaded.to_pandas()
    assert len(loaded) == 4 * 16
    assert set(frame["measurement"]) == {"ideal", "backward_difference+noise"}
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert set(summary["by_group"]) == {"friction.family", "measurement"}
    assert any(name.startswith("cdf_") for name in info["figures"])


def test_a_sweep_without_axes_runs_the_base_once_per_controller(tmp_path):
    """No [[axis]]: one rollout of the base per controller (it used to crash the runner, having
    no swept leaf to count its rows by), equal to tabjax.simulate of the same settings to a few
    float32 ulps (the sweep folds its base into the program, simulate takes it as an argument,
    and XLA fuses the two into different multiply-adds: docs/performance.md)."""
    import tabjax
    from tabjax.sim._experiments import Settings

    text = edit(TINY, {"axis": DROP})
    done = run_cli(write(tmp_path, text), "--out", tmp_path / "out", "--no-progress")
    assert done.returncode == 0, done.stderr
    frame = results.load(tmp_path / "out").to_pandas()
    assert list(frame["controller"]) == ["afsmc", "pid"] and list(frame["status"]) == ["ok", "ok"]
    cfg, params = tabjax.build("tracking_step", "afsmc", Settings(2e-5, 2e-5, dtype="float32"), final_time_s=0.4)
    expected = tabjax.simulate(cfg, params).metrics
    row = frame[frame["controller"] == "afsmc"].iloc[0]
    for name in ("iae", "itae", "effort", "tv_u", "final_error_deg"):
        assert row[name] == pytest.approx(float(expected[name]), rel=4 * 2.0**-23), name
