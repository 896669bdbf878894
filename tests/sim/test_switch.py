"""The comparators' switch ("pid|smpi|lqr") and the sweep programs it lets jobs share: every law
under the switch computes what its own program computes, new laws or gains reuse the compiled
program, and a sweep run on shared programs equals one run with a program per job."""
import dataclasses

import numpy as np
import pytest

import tabjax
from tabjax.model import controllers, frictions
from tabjax.sim import _loop as loop
from tabjax.report import results
from tabjax.studies import _chunks as chunks, sweep
from tabjax.definitions import _sweep as sweepdef
from tabjax.model.controllers import switch

from definition_files import DROP, edit, tiny_base
from sweep_helpers import TINY, write

NAME = "pid|smpi|lqr"
COMPARATORS = ("pid", "smpi", "lqr")


def _continuous(controller, friction="lugre", final_time_s=0.3):
    settings = dataclasses.replace(tabjax.PAPER_SETTINGS[controller], dtype="float64", control_period_s=2e-4,
                                   plant_step_s=2e-4, startup_steps=100, startup_growth=1.05)
    cfg, params = tabjax.build("tracking_step", controller, settings, final_time_s=final_time_s)
    assert cfg.loop == "continuous"
    return dataclasses.replace(cfg, friction=friction), params._replace(friction=frictions.get(friction).params_type())


@pytest.mark.parametrize("controller", COMPARATORS)
def test_each_law_under_the_switch_equals_its_own_program(controller):
    cfg, params = _continuous(controller)
    gains = params.gains._replace(**{params.gains._fields[0]: params.gains[0] * 1.3})  # not the defaults
    params = params._replace(gains=gains)
    own = loop.rollout(cfg, params)
    shared = loop.rollout(dataclasses.replace(cfg, controller=NAME), params._replace(gains=switch.gains(NAME, controller, gains)))
    assert int(own.status) == int(shared.status) == loop.STATUS_CODES["ok"]
    for name, value in own.metrics.items():
        assert float(shared.metrics[name]) == pytest.approx(float(value), rel=1e-10, abs=1e-14), name


def test_law_index_and_gains_are_leaves_not_recompiles():
    cfg, params = _continuous("pid", final_time_s=0.05)
    cfg = dataclasses.replace(cfg, controller=NAME)
    base = params._replace(gains=switch.gains(NAME, "pid", params.gains))
    loop.rollout(cfg, base)
    size = loop.rollout._cache_size()
    for law in COMPARATORS:
        default = controllers.get(law).gains_type()
        scaled = default._replace(**{default._fields[0]: default[0] * 0.7})
        loop.rollout(cfg, base._replace(gains=switch.gains(NAME, law, scaled)))
    assert loop.rollout._cache_size() == size


def test_only_continuous_laws_without_estimates_can_share():
    with pytest.raises(ValueError, match="afsmc"):
        controllers.get("afsmc|pid")
    with pytest.raises(ValueError, match="two or more different"):
        controllers.get("pid|pid")
    with pytest.raises(ValueError, match="unknown controller"):
        controllers.get("pid|nope")
    with pytest.raises(ValueError, match="not one of"):
        switch.gains(NAME, "afsmc")
    assert controllers.get(NAME) is controllers.get(NAME)  # built once
    cfg, params = _continuous("pid", final_time_s=0.05)
    bad = params._replace(gains=switch.gains(NAME, "pid")._replace(law=3))
    with pytest.raises(ValueError, match=r"gains.law: must be an integer in \[0, 2\]"):
        tabjax.simulate(dataclasses.replace(cfg, controller=NAME), bad)


def test_shipped_sweeps_share_the_comparators_program():
    labels = {name: [chunks.program_label(g) for g in chunks.programs(sweepdef.resolve(name))]
              for name in ("monte_carlo", "friction_grid", "mass_modulus")}
    for name, programs in labels.items():
        assert programs == ["all/afsmc", "all/pid|smpi|lqr"], name
    plan = sweepdef.resolve("monte_carlo")
    assert [chunks.program_label(g) for g in chunks.programs(plan, share=False)] == [
        "all/afsmc", "all/pid", "all/smpi", "all/lqr"]


COMPARATOR_SWEEP = {
    "description": "comparators on LuGre friction (a friction with its own state)",
    "controllers": ["pid", "smpi", "lqr"], "seed": 5, "combine": "zip", "count": 6,
    "base": tiny_base(0.3, friction="lugre"),
    "axis": [{"leaf": "friction.coulomb_N", "uniform": [0.1, 1.0]},
             {"leaf": "friction.static_N", "uniform": [1.0, 3.0]},
             {"leaf": "plant.m", "relative": True, "lognormal": [1.0, 0.25]}],
}


@pytest.mark.slow
def test_a_sweep_on_shared_programs_equals_one_program_per_job(tmp_path):
    plan = sweepdef.resolve(str(write(tmp_path, COMPARATOR_SWEEP, "comparators.toml")))
    assert [len(g) for g in chunks.programs(plan)] == [3]
    shared = sweep.run(plan, tmp_path / "shared", chunk=4, progress=False)
    separate = sweep.run(plan, tmp_path / "separate", chunk=4, progress=False, share=False)
    assert list(shared["compile_time_per_program_s"]) == ["all/pid|smpi|lqr"]
    assert len(separate["compile_time_per_program_s"]) == 3
    a, b = results.load(tmp_path / "shared").to_pandas(), results.load(tmp_path / "separate").to_pandas()
    assert list(a["status"]) == list(b["status"])
    for name, column in a.items():
        values = np.asarray(column)
        if values.dtype.kind == "f":
            np.testing.assert_allclose(values, np.asarray(b[name]), rtol=1e-10, atol=1e-14, err_msg=name)
        else:
            assert list(values) == list(b[name]), name


def test_parts_mixing_sampled_and_continuous_laws_group_without_error(tmp_path):
    # a continuous comparator's job followed by the next part's sampled AFSMC job: not shareable
    parts = [{"name": f"p{j}", "axis": [{"leaf": "friction.amplitude", "values": [0.5, 1.5]}]} for j in range(2)]
    plan = sweepdef.resolve(str(write(tmp_path, edit(TINY, {"axis": DROP, "part": parts}))))
    groups = chunks.programs(plan)
    assert [[job.controller for job in g] for g in groups] == [["afsmc"], ["pid"], ["afsmc"], ["pid"]]
