"""The benchmark compares equal work: its NumPy loop computes the same metrics as the JAX engine,
its plain vmap(scan) baseline the engine's own numbers, its diffrax baseline the same integrals to
the convergence tests' accuracy; the NumPy loop is timed uninstrumented; every ratio is the
quotient of the rates it reports."""
import json
import math
import sys
import tracemalloc

import numpy as np
import pytest

from tabjax.bench import _run as bench, _baselines as baselines, _harness as harness, _numpy_loop as numpy_loop

import extras
from cli_helpers import run_command

AMPS = np.array([0.0, 1.3, 2.9])
QUICK_STEPS = bench.QUICK["steps"]  # the two horizons of --quick


def _engine(controller, steps, dtype="float64"):
    """The program the benchmark times (float64 unless asked)."""
    cfg, params = harness.problem(controller, dtype, steps)
    metrics, status = harness.engine_batch(cfg, params)((), (AMPS,))
    return {k: np.asarray(v) for k, v in metrics.items()}, np.asarray(status)



def test_numpy_afsmc_loop_matches_the_engine():
    m_jax, s_jax = _engine("afsmc", 3000)
    m_np, s_np = numpy_loop.afsmc(AMPS, 2e-5, 3000)
    assert set(m_jax) == set(m_np)  # equal work: the timed program computes every metric
    np.testing.assert_array_equal(s_np, s_jax)
    for name, v in m_jax.items():
        np.testing.assert_allclose(m_np[name], v, rtol=1e-9, atol=1e-12, err_msg=name)


@pytest.mark.parametrize("controller", ["pid", "smpi", "lqr"])
def test_numpy_comparator_loops_match_the_engine(controller):
    # the same ROS2 steps with a hand-written Jacobian: agreement to 1e-8 relative
    m_jax, s_jax = _engine(controller, 1200)
    s = harness.SETTINGS[controller]
    m_np, s_np = numpy_loop.continuous(controller, AMPS, s["control_period_s"], 1200, s["startup_steps"], s["startup_growth"])
    assert set(m_jax) == set(m_np)
    np.testing.assert_array_equal(s_np, s_jax)
    for name, v in m_jax.items():
        np.testing.assert_allclose(m_np[name], v, rtol=1e-8, atol=1e-10, err_msg=name)


@pytest.mark.parametrize("controller", ["afsmc", "pid"])
def test_numpy_float32_loop_stays_in_float32_and_near_the_engine(controller):
    # the float32 path computes in float32 (no promotion to float64 on the way), and agrees with
    # the engine's float32 program to float32 accuracy
    steps = 3000 if controller == "afsmc" else 1200
    m_jax, s_jax = _engine(controller, steps, "float32")
    m_np, s_np = harness.run_numpy(controller, "float32", 3, steps)
    np.testing.assert_array_equal(s_np, s_jax)
    for name, v in m_np.items():
        assert v.dtype == np.float32, (name, v.dtype)
    for name in ("iae", "ise", "itae", "overshoot_deg", "final_error_deg"):
        np.testing.assert_allclose(m_np[name], m_jax[name], rtol=1e-3, atol=1e-6, err_msg=name)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("controller", ["afsmc", "pid"])
def test_vmap_scan_baseline_computes_the_engines_numbers(controller, dtype):
    # plain jit(vmap(rollout)) of the same step: the engine's metrics and status to rounding
    cfg, params = harness.problem(controller, dtype, 400)
    m_engine, s_engine = _engine(controller, 400, dtype)
    metrics, status = baselines.vmap_scan_program(cfg, params)(AMPS)
    assert set(metrics) == set(m_engine)
    np.testing.assert_array_equal(np.asarray(status), s_engine)
    rtol = 1e-6 if dtype == "float32" else 1e-13
    for name, v in m_engine.items():
        assert np.asarray(metrics[name]).dtype == np.dtype(dtype), name
        np.testing.assert_allclose(np.asarray(metrics[name]), v, rtol=rtol, atol=0.0, err_msg=name)


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["pid", "smpi", "lqr"])
def test_diffrax_baseline_integrals_agree_with_tabjax_within_1_percent(controller):
    # the accuracy the convergence tests accept, at the bench's tolerances, against the engine in
    # the dtype the bench times (float32) and in float64, at --quick's longest horizon
    extras.require("diffrax", "bench")
    steps = max(QUICK_STEPS)
    cfg, params = harness.problem(controller, baselines.DIFFRAX_DTYPE, steps)
    metrics, stats = baselines.diffrax_program(cfg, params)(AMPS)
    assert np.all(np.asarray(stats["successful"]))
    accepted = np.asarray(stats["accepted_steps"])
    assert np.all((accepted > 0) & (accepted < baselines.DIFFRAX_MAX_STEPS)), accepted
    for dtype in ("float32", "float64"):
        m_engine, s_engine = _engine(controller, steps, dtype)
        assert np.all(s_engine == 0)  # diffrax has no status: the rows must all be valid
        for name in ("iae", "ise", "itae"):
            np.testing.assert_allclose(np.asarray(metrics[name]), m_engine[name], rtol=0.01, atol=0.0,
                                       err_msg=f"{name} {dtype}")


def test_diffrax_baseline_covers_the_engines_horizon():
    # the ODE is solved over the interval tabjax's samples cover: the whole horizon past the
    # graded start, the graded start's covered part before it ends
    for steps in QUICK_STEPS:
        cfg, params = harness.problem("pid", "float64", steps)
        covered = baselines.covered_time(cfg, params)
        if steps > cfg.startup_steps:
            assert math.isclose(covered, params.timing.final_time_s, rel_tol=1e-12)
        else:
            assert 0 < covered < params.timing.final_time_s


def test_numpy_is_timed_uninstrumented_and_its_memory_measured_apart(monkeypatch):
    # every timed run of the NumPy loop runs with tracemalloc off; the memory comes from one more
    # run, traced, whose peak holds at least the loop's own arrays
    tracing = []
    loop = numpy_loop.afsmc

    def spy(*args, **kwargs):
        tracing.append(tracemalloc.is_tracing())
        return loop(*args, **kwargs)

    monkeypatch.setattr(numpy_loop, "afsmc", spy)
    rows, steps = 1024, 3
    r = bench.measure_numpy("afsmc", "float32", rows, steps, repeats=2)
    assert tracing == [False, False, False, True]  # a warm run, two timed runs, the memory run
    assert not tracemalloc.is_tracing()
    theta_and_scratch = 3 * 25 * rows * 4  # the weights and two scratch arrays, (5, 5, rows) float32
    assert r["peak_memory_mb"] * 1e6 >= theta_and_scratch, r
    assert r["timed_runs"] == 2 and r["compile_s"] == 0.0 and r["dtype"] == "float32"
    assert math.isclose(r["rollout_steps_per_s"], rows * steps / r["wall_s"], rel_tol=1e-12)
    r64 = bench.measure_numpy("afsmc", "float64", rows, steps, repeats=1)
    assert r64["peak_memory_mb"] > r["peak_memory_mb"]  # twice the bytes per value


def _record(engine, controller, dtype, batch, rate, steps=100):
    return {"engine": engine, "controller": controller, "dtype": dtype, "batch": batch, "steps": steps,
            "devices": 1, "rollout_steps_per_s": rate, "wall_s": batch * steps / rate}


def test_ratios_take_numpys_faster_dtype_and_the_best_of_each_engine():
    records = [
        _record("tabjax", "afsmc", "float32", 64, 8e6), _record("tabjax", "afsmc", "float32", 64, 9e6, steps=200),
        _record("numpy", "afsmc", "float32", 64, 2e5), _record("numpy", "afsmc", "float64", 64, 3e5),
        _record("vmap_scan", "afsmc", "float32", 64, 6e6),
        _record("tabjax", "afsmc", "float64", 64, 4e6), _record("vmap_scan", "afsmc", "float64", 64, 5e6),
        _record("tabjax", "pid", "float32", 256, 3e7), _record("numpy", "pid", "float32", 256, 1e6),
        _record("numpy", "pid", "float64", 256, 5e5), _record("diffrax", "pid", "float64", 256, 1e7),
        dict(_record("diffrax", "pid", "float64", 256, 5e7, steps=200), successful=False),  # failed: not a rate
    ]
    got = {(r["controller"], r["dtype"], r["batch"]): r for r in bench.ratios(records)}
    assert set(got) == {("afsmc", "float32", 64), ("afsmc", "float64", 64), ("pid", "float32", 256)}
    a = got[("afsmc", "float32", 64)]
    assert a["tabjax_rollout_steps_per_s"] == 9e6  # the best over horizons
    assert a["numpy_faster_dtype"] == "float64" and a["numpy_rollout_steps_per_s"] == 3e5
    assert (a["numpy_float32_rollout_steps_per_s"], a["numpy_float64_rollout_steps_per_s"]) == (2e5, 3e5)
    assert a["ratio"] == 9e6 / 3e5 and a["ratio_vmap_scan"] == 9e6 / 6e6
    assert a["diffrax_rollout_steps_per_s"] is None and a["ratio_diffrax"] is None
    b = got[("afsmc", "float64", 64)]  # NumPy's faster dtype, whatever tabjax's; vmap(scan) in tabjax's
    assert b["ratio"] == 4e6 / 3e5 and b["ratio_vmap_scan"] == 4e6 / 5e6
    p = got[("pid", "float32", 256)]
    assert p["numpy_faster_dtype"] == "float32" and p["ratio"] == 3e7 / 1e6
    assert p["vmap_scan_rollout_steps_per_s"] is None and p["ratio_vmap_scan"] is None
    assert p["diffrax_dtype"] == "float64" and p["ratio_diffrax"] == 3e7 / 1e7


def test_a_missing_diffrax_is_one_skipped_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "diffrax", None)  # import diffrax -> ImportError
    setup = bench.diffrax_setup()
    assert set(setup) == {"skipped"} and "\n" not in setup["skipped"] and "[bench]" in setup["skipped"]


@pytest.mark.parametrize("installed", [True, False])
def test_each_baseline_is_measured_once_right_after_its_tabjax_record(monkeypatch, installed):
    # the plan of run(), with every measurement stubbed: NumPy in both dtypes per (controller,
    # batch), vmap(scan) per tabjax (controller, dtype, batch), diffrax per quick comparator and
    # batch, each at the longest horizon and right after the tabjax record it pairs with
    calls = []
    longest = max(QUICK_STEPS)

    def stub(engine):
        def measure(*args, **kwargs):
            keys = {"tabjax": ("controller", "dtype", "batch", "steps", "devices"),
                    "numpy": ("controller", "dtype", "batch", "steps"),
                    "vmap_scan": ("controller", "dtype", "batch", "steps"),
                    "diffrax": ("controller", "batch", "steps")}[engine]
            r = dict(zip(keys, args), engine=engine, rollout_steps_per_s=1.0, peak_memory_mb=1.0, wall_s=1.0,
                     compile_s=0.0)
            r.setdefault("dtype", "float64")
            r.setdefault("devices", 1)
            calls.append(r)
            return r
        return measure

    for engine in ("tabjax", "numpy", "vmap_scan", "diffrax"):
        monkeypatch.setattr(bench, f"measure_{engine}", stub(engine))
    monkeypatch.setattr(bench, "gradient_cost", lambda quick: {})
    monkeypatch.setattr(bench, "channel_cost", lambda quick, progress: [])
    monkeypatch.setattr(bench, "sweep_compile_times", lambda quick: {})
    monkeypatch.setattr(bench, "mixture_split", lambda quick, progress: {})
    if not installed:
        monkeypatch.setitem(sys.modules, "diffrax", None)
    result = bench.run(quick=True, progress=False)
    tabjax = [r for r in calls if r["engine"] == "tabjax"]
    numpy = [(r["controller"], r["dtype"], r["batch"]) for r in calls if r["engine"] == "numpy"]
    vmap = [(r["controller"], r["dtype"], r["batch"]) for r in calls if r["engine"] == "vmap_scan"]
    diffrax = [(r["controller"], r["batch"]) for r in calls if r["engine"] == "diffrax"]
    pairs = {(r["controller"], r["batch"]) for r in tabjax}
    assert sorted(numpy) == sorted((c, d, b) for c, b in pairs for d in ("float32", "float64"))
    assert sorted(vmap) == sorted({(r["controller"], r["dtype"], r["batch"]) for r in tabjax})
    assert sorted(diffrax) == (sorted({(c, b) for c, b in pairs if c in bench.QUICK["diffrax_controllers"]})
                               if installed else [])
    assert all(r["steps"] == longest for r in calls if r["engine"] in ("vmap_scan", "diffrax"))
    for i, r in enumerate(calls):
        if r["engine"] != "tabjax":
            last = next(t for t in reversed(calls[:i]) if t["engine"] == "tabjax")
            assert (last["controller"], last["batch"]) == (r["controller"], r["batch"]), (last, r)
    assert ("skipped" in result["baselines"]["diffrax"]) is not installed
    assert len(result["ratios"]) == len({(r["controller"], r["dtype"], r["batch"]) for r in tabjax})


def _positive(x):
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


@pytest.mark.slow
def test_quick_benchmark_writes_its_records(tmp_path):
    proc = run_command("bench", "--quick", "--out", tmp_path)
    assert proc.returncode == 0, proc.stderr
    data = json.loads((tmp_path / "bench.json").read_text())
    assert data["quick"] is True
    records = data["records"]
    keys = {"engine", "controller", "dtype", "batch", "steps", "devices", "rollout_steps_per_s", "compile_s",
            "peak_memory_mb", "wall_s"}
    assert records and all(keys <= set(r) for r in records)
    by_engine = {e: [r for r in records if r["engine"] == e] for e in ("tabjax", "numpy", "vmap_scan", "diffrax")}
    assert sum(map(len, by_engine.values())) == len(records)
    tabjax_records, numpy_records = by_engine["tabjax"], by_engine["numpy"]
    # every controller at float32, the proposed one at float64 too; NumPy in both dtypes for
    # every (controller, batch) tabjax runs
    pairs = {(r["controller"], r["dtype"]) for r in tabjax_records}
    assert pairs == {("afsmc", "float32"), ("pid", "float32"), ("smpi", "float32"), ("lqr", "float32"),
                     ("afsmc", "float64")}
    rows = {(r["controller"], r["batch"]) for r in tabjax_records}
    # --quick runs on every device only (a batch too small to split runs on one)
    import jax

    n = len(jax.local_devices())
    assert all(r["devices"] == (n if r["batch"] % n == 0 else 1) for r in tabjax_records), tabjax_records
    assert sorted((r["controller"], r["dtype"], r["batch"]) for r in numpy_records) == sorted(
        (c, d, b) for c, b in rows for d in ("float32", "float64"))
    # real measurements: every rate and time is a finite positive number, and the rate is the
    # work over the best wall time
    for r in records:
        assert _positive(r["rollout_steps_per_s"]) and _positive(r["wall_s"]), r
        assert math.isclose(r["rollout_steps_per_s"], r["batch"] * r["steps"] / r["wall_s"], rel_tol=1e-9), r
    # memory: NumPy's from tracemalloc in a separate untimed run; tabjax's and the JAX
    # baselines' from XLA's analysis of each compiled program (the CPU backend gives one)
    for r in numpy_records:
        assert _positive(r["peak_memory_mb"]) and r["memory_source"] == "tracemalloc, separate untimed run", r
        assert r["compile_s"] == 0.0 and r["timed_runs"] == bench.QUICK["repeats"], r
    for r in tabjax_records + by_engine["vmap_scan"] + by_engine["diffrax"]:
        assert _positive(r["peak_memory_mb"]) and _positive(r["compile_s"]) and r["devices"] >= 1, r
        assert r["steps"] in QUICK_STEPS, r
    # plain vmap(scan) once per tabjax (controller, dtype, batch), at the longest horizon, one device
    assert sorted((r["controller"], r["dtype"], r["batch"]) for r in by_engine["vmap_scan"]) == sorted(
        {(r["controller"], r["dtype"], r["batch"]) for r in tabjax_records})
    assert all(r["steps"] == max(QUICK_STEPS) and r["devices"] == 1 for r in by_engine["vmap_scan"])
    # diffrax, where installed: the quick comparators at their batch, solved successfully, its
    # own accepted steps recorded; otherwise one line saying why it was skipped
    diffrax = data["baselines"]["diffrax"]
    if extras.installed("diffrax", "bench"):  # under CI=true a missing diffrax fails here
        assert {(r["controller"], r["batch"]) for r in by_engine["diffrax"]} == {
            (c, b) for c, b in rows if c in bench.QUICK["diffrax_controllers"]}
        for r in by_engine["diffrax"]:
            assert r["successful"] is True and r["dtype"] == diffrax["dtype"] == baselines.DIFFRAX_DTYPE, r
            assert 0 < r["accepted_steps_mean"] <= r["accepted_steps_max"] < baselines.DIFFRAX_MAX_STEPS, r
            assert (r["solver"], r["rtol"], r["atol"]) == (diffrax["solver"], diffrax["rtol"], diffrax["atol"]), r
    else:
        assert not by_engine["diffrax"] and "\n" not in diffrax["skipped"]
    # the summary, recomputed from the records: per tabjax (controller, dtype, batch), the best
    # rate of each engine, NumPy's faster dtype, and each ratio their quotient
    best = {}
    for r in records:
        key = (r["engine"], r["controller"], r["dtype"], r["batch"])
        best[key] = max(best.get(key, 0.0), r["rollout_steps_per_s"])
    got = {(r["controller"], r["dtype"], r["batch"]): r for r in data["ratios"]}
    assert set(got) == {(c, d, b) for (e, c, d, b) in best if e == "tabjax"}
    for (c, d, b), r in got.items():
        rate = best[("tabjax", c, d, b)]
        numpy = {nd: best[("numpy", c, nd, b)] for nd in ("float32", "float64")}
        faster = max(numpy, key=numpy.get)
        assert r["tabjax_rollout_steps_per_s"] == rate
        assert (r["numpy_float32_rollout_steps_per_s"], r["numpy_float64_rollout_steps_per_s"]) == (
            numpy["float32"], numpy["float64"])
        assert r["numpy_faster_dtype"] == faster and r["numpy_rollout_steps_per_s"] == numpy[faster]
        assert math.isclose(r["ratio"], rate / numpy[faster], rel_tol=1e-12), (c, d, b)
        assert math.isclose(r["ratio_vmap_scan"], rate / best[("vmap_scan", c, d, b)], rel_tol=1e-12), (c, d, b)
        diffrax_rate = best.get(("diffrax", c, baselines.DIFFRAX_DTYPE, b))
        if diffrax_rate is None:
            assert r["ratio_diffrax"] is None and r["diffrax_rollout_steps_per_s"] is None
        else:
            assert math.isclose(r["ratio_diffrax"], rate / diffrax_rate, rel_tol=1e-12), (c, d, b)
    # memory against the horizon: the shorter horizon only for --quick's one configuration, whose
    # memory is the same at both horizons (the metrics-only scan carries O(1) state)
    short = [r for r in tabjax_records if r["steps"] != max(QUICK_STEPS)]
    assert sorted((r["controller"], r["dtype"], r["batch"]) for r in short) == sorted(bench.QUICK["short_horizon"])
    configurations = {(r["controller"], r["dtype"], r["batch"], r["devices"]) for r in short}
    memory = data["memory_vs_horizon"]
    assert {(m["controller"], m["dtype"], m["batch"], m["devices"]) for m in memory} == configurations
    for m in memory:
        values = m["peak_memory_mb_by_steps"]
        assert sorted(int(k) for k in values) == sorted(QUICK_STEPS), m
        assert all(_positive(v) for v in values.values()), m
        assert m["independent_of_horizon"] is True and len(set(values.values())) == 1, m
    # the gradient's cost: measured times, and ratios that are their quotients
    g = data["gradient"]
    assert g["gradient_mode"] == "forward"
    assert all(_positive(g[k]) for k in ("forward_s", "value_and_grad_s", "reverse_value_and_grad_s"))
    assert math.isclose(g["ratio"], g["value_and_grad_s"] / g["forward_s"], rel_tol=1e-12)
    assert math.isclose(g["ratio_reverse"], g["reverse_value_and_grad_s"] / g["forward_s"], rel_tol=1e-12)
    assert all(_positive(g[k]) for k in ("peak_memory_mb_gradient", "peak_memory_mb_reverse", "peak_memory_mb_forward"))
    sweep = data["sweep_compile"]["friction_grid"]
    assert _positive(sweep["compile_s"]) and sweep["programs"] >= 1
    assert all(_positive(v) for v in sweep["per_program_s"].values()) and len(sweep["per_program_s"]) == sweep["programs"]
    # the input channel's cost: measured rates, each stage's relative to every stage off
    channel = data["channel"]
    assert [r["channel"] for r in channel] == ["off", "hardware"]
    off = channel[0]["rollout_steps_per_s"]
    for r in channel:
        assert _positive(r["rollout_steps_per_s"]) and r["controller"] == "afsmc", r
        assert math.isclose(r["relative_to_off"], r["rollout_steps_per_s"] / off, rel_tol=1e-12), r
    # the mixture sweep both ways: one program per law, and one per (law, family) whose rollouts
    # add up to the law's; the speed-up is the quotient of the two measured rates
    mix = data["mixture_split"]
    assert [p["program"] for p in mix["one_program"]["programs"]] == ["all/pid"]
    split_programs = {p["program"]: p for p in mix["split"]["programs"]}
    assert set(split_programs) == {"all/pid[dahl]", "all/pid[sinusoid]"}
    assert sum(p["rollouts"] for p in split_programs.values()) == mix["rollouts"] == 64
    assert all(_positive(p["rollout_steps_per_s"]) for p in split_programs.values())
    assert math.isclose(mix["speedup"], mix["split"]["rollout_steps_per_s"] / mix["one_program"]["rollout_steps_per_s"],
                        rel_tol=1e-12)
    law = mix["per_law"]["pid"]
    assert law["slowest_family_rollout_steps_per_s"] == min(p["rollout_steps_per_s"] for p in split_programs.values())
    # each family alone: a sweep of the split's rows on the plain family (not the mixture)
    alone = {p["program"]: p for p in mix["single_family"]["programs"]}
    assert set(alone) == {"dahl/pid", "sinusoid/pid"}
    assert {k: p["rollouts"] for k, p in alone.items()} == {
        f"{k.split('[')[1][:-1]}/pid": p["rollouts"] for k, p in split_programs.items()}
    assert law["single_family_rollout_steps_per_s"] == {k.split("/")[0]: p["rollout_steps_per_s"] for k, p in alone.items()}
    slowest = min(alone.values(), key=lambda p: p["rollout_steps_per_s"])
    assert law["slowest_single_family"] == slowest["program"].split("/")[0]
    assert math.isclose(law["slowest_single_family_over_split"],
                        slowest["rollout_steps_per_s"] / law["split_rollout_steps_per_s"], rel_tol=1e-12)
    # the printed table has one row per ratio, with every engine's rate and tabjax's ratio to each
    lines = proc.stdout.splitlines()
    assert lines[0].split() == ["controller", "dtype", "batch", "tabjax", "numpy32", "numpy64", "vmap_scan",
                                "diffrax", "x_numpy", "x_vmap", "x_diffrax"]
    assert len(lines) > len(data["ratios"])
    for r, line in zip(data["ratios"], lines[1:]):
        cells = line.split()
        assert cells[:3] == [r["controller"], r["dtype"], str(r["batch"])], line
        assert cells[8] == f"{r['ratio']:.1f}/{r['numpy_faster_dtype'][-2:]}", line


def test_the_single_family_plan_runs_the_split_rows_on_each_plain_family():
    """The mixture section's "each family alone": every unit of the split monte_carlo becomes a
    job of its plain friction family with the unit's rows of every other leaf."""
    from tabjax.bench import _mixture as mixture
    from tabjax.definitions import _sweep as sweepdef
    from tabjax.studies import sweep

    units = sweep.split_plan(sweepdef.resolve("monte_carlo", overrides=[("count", 64)]), min_rows=1)
    alone = mixture.single_family_plan(units)
    assert len(alone.jobs) == len(units.jobs) == 4 * 6
    for index, (unit, job) in enumerate(zip(units.jobs, alone.jobs)):
        family = unit.cfg.friction_family
        assert (job.index, job.part, job.controller, job.size) == (index, family, unit.controller, unit.size)
        assert (job.cfg.friction, job.cfg.friction_family, job.cfg.n_steps) == (family, "", unit.cfg.n_steps)
        assert job.params.friction == getattr(unit.params.friction, family)
        assert job.params._replace(friction=None) == unit.params._replace(friction=None)
        leaves, theirs = dict(job.assignments), dict(unit.assignments)
        others = {leaf for leaf in theirs if not leaf.startswith("friction.")}
        assert others and set(leaves) - {"friction.key"} == others
        for leaf in others:
            np.testing.assert_array_equal(leaves[leaf], theirs[leaf])
        if family == "random_smooth":
            np.testing.assert_array_equal(leaves["friction.key"], theirs["friction.random_smooth.key"])
        else:
            assert "friction.key" not in leaves
    assert mixture.law_of("all/pid|smpi|lqr[dahl]") == mixture.law_of("dahl/pid|smpi|lqr") == "pid|smpi|lqr"
    assert mixture.family_of("all/afsmc[lugre]") == mixture.family_of("lugre/afsmc") == "lugre"


def test_arithmetic_fraction_against_both_peaks():
    """flops per rollout-step = program flops / rows per device; the achieved rate over the
    machine's peak and over the peak of XLA's 256-bit vectors (half of it on 512-bit cores)."""
    peak = {"peak_gflops_float32": 320.0, "xla_vector_peak_gflops_float32": 160.0}
    records = [{"engine": "tabjax", "controller": "afsmc", "dtype": "float32", "batch": 2048, "devices": 2,
                "program_flops": 640.0 * 1024, "rollout_steps_per_s": 4e7},
               {"engine": "tabjax", "controller": "afsmc", "dtype": "float32", "batch": 4096, "devices": 2,
                "program_flops": 640.0 * 2048, "rollout_steps_per_s": 2e7},
               {"engine": "tabjax", "controller": "afsmc", "dtype": "float32", "batch": 64, "devices": 2,
                "program_flops": 640.0 * 32, "rollout_steps_per_s": 9e9}]  # under 1024 rows: not counted
    a = bench.arithmetic_fraction(records, peak)["afsmc/float32"]
    assert a["flops_per_rollout_step"] == 640.0 and a["batch"] == 2048
    assert math.isclose(a["achieved_gflops"], 640 * 4e7 / 1e9)
    assert math.isclose(a["fraction_of_peak"], 25.6 / 320) and math.isclose(a["fraction_of_xla_vector_peak"], 25.6 / 160)


def test_the_xla_vector_peak_is_the_machines_at_eight_float32_lanes():
    peak = bench.machine_peak()
    if peak["platform"] != "cpu":
        pytest.skip("a CPU's peak")
    lanes = peak["simd_lanes_float32"]
    assert peak["xla_vector_lanes_float32"] == min(lanes, 8)
    assert math.isclose(peak["xla_vector_peak_gflops_float32"], peak["peak_gflops_float32"] * min(lanes, 8) / lanes)
    assert math.isclose(peak["xla_vector_peak_gflops_float64"], peak["xla_vector_peak_gflops_float32"] / 2)


def test_a_gpus_records_go_beside_the_cpus_not_over_them(monkeypatch, tmp_path):
    """Without --out the bench writes results/bench on the CPU and results/bench-gpu on a GPU
    (the records name the card: machine.device_kind), so a GPU run never replaces the CPU's."""
    assert bench.default_out("cpu") == bench.DEFAULT_OUT
    assert str(bench.default_out("gpu")).replace("\\", "/") == "results/bench-gpu"
    assert "results/bench-gpu on a GPU" in run_command("bench", "--help").stdout
    import jax

    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(bench, "run", lambda quick, bar=None: {"wall_s": 0.0, "records": []})
    monkeypatch.setattr(bench.bench_report, "table", lambda result: "")
    bench.main([])
    assert (tmp_path / "results" / "bench-gpu" / "bench.json").exists()
    assert not (tmp_path / "results" / "bench").exists()
