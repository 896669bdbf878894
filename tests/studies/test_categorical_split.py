"""Sweeps over friction families run one program per family (tabjax.studies.sweep.split_plan):
the restricted mixture computes the mixture's force bit for bit, a split sweep equals the one
program that evaluates every family (to rounding, in float64), stays byte-identical for any
chunk size and device count, and records the rate of each program."""
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tabjax import errors
from tabjax.definitions import _sweep as sweepdef
from tabjax.model.frictions import mixture
from tabjax.report import results
from tabjax.sim._metrics import METRIC_NAMES, METRIC_UNITS
from tabjax.sim._validation import validate_params
from tabjax.studies import _chunks as chunks, _job_units as job_units, _run_state as run_state, sweep

from definition_files import AFSMC_SETTINGS, tiny_base
from sweep_helpers import write

FAMILIES = {
    "description": "four friction families (stateless, two with state, one keyed), two controllers",
    "controllers": ["afsmc", "pid"], "seed": 5, "combine": "zip", "count": 24,
    "base": tiny_base(0.3, friction="mixture", settings=AFSMC_SETTINGS),
    "axis": [{"leaf": "friction.family", "choice": ["stribeck", "lugre", "dahl", "random_smooth"]},
             {"leaf": "friction.scale", "loguniform": [0.1, 1.0]},
             {"leaf": "friction.random_smooth.key", "keys": True}],
}


def test_the_restricted_mixture_computes_the_mixtures_force_and_carries_one_state():
    jax.config.update("jax_enable_x64", True)
    params = mixture.MixtureParams()._replace(scale=1.7)
    whole = mixture.MODEL
    rng = np.random.default_rng(0)
    for name in mixture.FAMILIES:
        p = params._replace(family=mixture.family_index(name))
        only = mixture.restricted(name)
        pw, po = whole.prepare(p), only.prepare(p)
        sw, so = whole.init(pw), only.init(po)
        assert len(so) == 1
        assert jax.tree_util.tree_structure(so[0]) == jax.tree_util.tree_structure(sw[mixture.FAMILIES.index(name)])
        for t, alpha, rate in rng.uniform([0, 0.1, -2], [5, 2.5, 2], (5, 3)):
            fw = whole.force(pw, sw, t, alpha, rate)
            fo = only.force(po, so, t, alpha, rate)
            assert float(fw) == float(fo), name
            rw = whole.rate(pw, sw, t, alpha, rate)[mixture.FAMILIES.index(name)]
            ro = only.rate(po, so, t, alpha, rate)[0]
            for a, b in zip(jax.tree_util.tree_leaves(rw), jax.tree_util.tree_leaves(ro)):
                assert np.array_equal(np.asarray(a), np.asarray(b)), name
    assert not jnp.isnan(mixture.restricted("lugre").force(params, mixture.restricted("lugre").init(params), 0.0, 1.0, 0.5))


def test_split_plan_makes_one_unit_per_family_present(tmp_path):
    plan = sweepdef.resolve("monte_carlo")
    units = sweep.split_plan(plan)
    assert job_units.is_split(units) and units.digest == plan.digest
    for job in plan.jobs:
        mine = [u for u in units.jobs if u.source == job.index]
        family = np.asarray(dict(job.assignments)["friction.family"])
        assert sorted({u.cfg.friction_family for u in mine}) == sorted(mixture.FAMILIES[i] for i in np.unique(family))
        rows = np.sort(np.concatenate([u.source_rows for u in mine]))
        np.testing.assert_array_equal(rows, np.arange(job.size))   # a partition of the job's rows
        for u in mine:
            assert set(np.asarray(dict(u.assignments)["friction.family"]).tolist()) == {mixture.family_index(u.cfg.friction_family)}
            np.testing.assert_array_equal(u.coords["friction.scale"], job.coords["friction.scale"][u.source_rows])
    assert [u.index for u in units.jobs] == list(range(len(units.jobs)))
    # small jobs and jobs without a family axis stay whole
    assert not job_units.is_split(sweep.split_plan(sweepdef.resolve("monte_carlo", quick=True)))
    grid = sweepdef.resolve("friction_grid")
    assert not job_units.is_split(sweep.split_plan(grid)) and chunks.rows_per_device(sweep.split_plan(grid)) == 1024 // 8


def test_validation_refuses_rows_of_another_family(tmp_path):
    plan = sweepdef.resolve(str(write(tmp_path, FAMILIES, "families.toml")))
    job = plan.jobs[0]
    cfg = dataclasses.replace(job.cfg, friction_family="lugre")
    params = job.params._replace(friction=job.params.friction._replace(family=np.array([2, 0])))
    with pytest.raises(ValueError, match="restricted to 'lugre'.*dahl"):
        validate_params(params, cfg)
    with pytest.raises(ValueError, match="only the mixture"):
        dataclasses.replace(cfg, friction="sinusoid")


@pytest.fixture(scope="module")
def family_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("families")
    plan = sweepdef.resolve(str(write(tmp, FAMILIES, "families.toml")))
    infos = {
        "split": sweep.run(plan, tmp / "split", chunk=8, progress=False, split_min_rows=1),
        "split_other_chunk_one_device": sweep.run(plan, tmp / "split_b", chunk=24, n_devices=1, progress=False,
                                                  split_min_rows=1),
        "whole": sweep.run(plan, tmp / "whole", chunk=8, progress=False, split=False),
    }
    return tmp, infos


@pytest.mark.slow
def test_a_split_sweep_equals_the_one_program_of_every_family(family_runs):
    tmp, _ = family_runs
    split, whole = results.load(tmp / "split").to_pandas(), results.load(tmp / "whole").to_pandas()
    assert list(split["status"]) == list(whole["status"])
    assert list(split["friction.family"]) == list(whole["friction.family"])
    for name in [c for c in split.columns if c in METRIC_NAMES]:
        a, b = split[name].to_numpy(), whole[name].to_numpy()
        # the TDE error is a difference of forces of order 1 N (the friction): where the estimate
        # cancels the friction exactly it is rounding, 1e-15 N, and its scale is the force's
        scale = max(np.nanmax(np.abs(b)), 1.0 if METRIC_UNITS.get(name) == "N" else 0.0) or 1.0
        # two programs compile the friction differently: equal to the rounding of float64
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-13 * scale, err_msg=name)


@pytest.mark.slow
def test_a_split_sweep_is_byte_identical_for_any_chunk_size_and_device_count(family_runs):
    tmp, _ = family_runs
    for name in ("metrics.csv", "summary.json", "report.md"):
        assert (tmp / "split" / name).read_bytes() == (tmp / "split_b" / name).read_bytes(), name


@pytest.mark.slow
def test_the_manifest_records_the_rate_of_each_program(family_runs):
    tmp, infos = family_runs
    manifest = json.loads((tmp / "split" / "manifest.json").read_text())
    programs = manifest["programs"]
    families = sorted({p["program"].split("[")[1].rstrip("]") for p in programs})
    assert families == sorted(results.load(tmp / "split").to_pandas()["friction.family"].astype(str).unique())
    assert {p["program"].split("[")[0] for p in programs} == {"all/afsmc", "all/pid"}
    assert sum(p["rollouts"] for p in programs) == manifest["rollouts"] == 48
    for p in programs:
        assert p["rollouts_run"] == p["rollouts"] and p["run_s"] > 0 and p["rollout_steps_per_s"] > 0
    assert [p["program"] for p in infos["whole"]["programs"]] == ["all/afsmc", "all/pid"]
    assert manifest["jobs"] == infos["whole"]["jobs"]   # the user's jobs, not the units


def test_chunks_of_another_split_are_not_reused(tmp_path):
    plan = sweepdef.resolve(str(write(tmp_path, FAMILIES, "families.toml")))
    out = tmp_path / "out"
    state = out / run_state.STATE_DIR
    state.mkdir(parents=True)
    chunk = chunks.chunk_size_for(sweep.split_plan(plan, min_rows=1), 8)
    run_state.write_state(state / run_state.STATE_FILE, {"name": plan.name, "digest": plan.digest,
                                                         "chunk_size": chunk, "layout": None})
    with pytest.raises(errors.UsageError, match="another split.*--fresh"):
        sweep.run(plan, out, chunk=8, progress=False, split_min_rows=1)


WITHOUT_FMA = """
import sys
from pathlib import Path
from tabjax.cli import configure_process
configure_process()
from tabjax.definitions import _sweep as sweepdef
from tabjax.studies import sweep
plan = sweepdef.resolve(sys.argv[1])
sweep.run(plan, Path(sys.argv[2]), chunk=8, progress=False, split_min_rows=1)
sweep.run(plan, Path(sys.argv[3]), chunk=8, progress=False, split=False)
"""


@pytest.mark.slow
def test_without_fused_multiply_add_a_split_sweep_is_the_whole_byte_for_byte(tmp_path):
    """Why split and whole differ in the last bits (docs/performance.md): XLA's CPU code fuses a
    multiply and the add that uses it into one FMA instruction (one rounding instead of two)
    wherever both land in one kernel, and the two programs' kernels differ. With the FMA
    instructions out of the code generator's reach (``--xla_cpu_max_isa=AVX``, in a fresh
    process: XLA reads its flags once), the split sweep of four families and two controllers
    writes the whole program's metrics.csv byte for byte, float64, the base folded in as usual.
    On one host device: the claim is about the two programs' kernels, not the device count (the
    device invariance is tested above), and each program then compiles once, not once per device."""
    import os
    import subprocess
    import sys

    definition = write(tmp_path, FAMILIES, "families.toml")
    env = dict(os.environ, XLA_FLAGS="--xla_cpu_max_isa=AVX --xla_force_host_platform_device_count=1")
    done = subprocess.run([sys.executable, "-c", WITHOUT_FMA, str(definition), str(tmp_path / "split"),
                           str(tmp_path / "whole")], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    split, whole = (tmp_path / "split" / "metrics.csv").read_bytes(), (tmp_path / "whole" / "metrics.csv").read_bytes()
    assert split.count(b"\n") == 49 and split == whole
