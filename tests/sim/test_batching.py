"""One compiled program serves any parameter values; vmap over a leaf equals separate runs."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tabjax as tj
from tabjax.sim._experiments import Settings
from tabjax.sim._loop import rollout

SETTINGS = Settings(2e-5, 2e-5)


def _short(controller="afsmc", settings=SETTINGS):
    return tj.build("tracking_step", controller, settings, final_time_s=0.05)


def test_new_values_never_retrace():
    cfg, p = _short()
    first = rollout(cfg, p)
    jax.block_until_ready(first.metrics)
    size = rollout._cache_size()
    variants = [
        tj.set_leaf(p, "gains.a", 7.0),
        tj.set_leaf(p, "plant.m", 0.02),
        tj.set_leaf(p, "nominal.E", 1e6),
        tj.set_leaf(p, "friction.amplitude", 3.0),
        tj.set_leaf(p, "gains.fuzzy.alpha_sigma_deg", 2.0),
        tj.set_leaf(p, "timing.control_period_s", 1.9e-5),
        tj.set_leaf(p, "initial.alpha_rad", 0.1),
    ]
    iaes = set()
    for q in variants:
        iaes.add(float(rollout(cfg, q).metrics["iae"]))
    assert rollout._cache_size() == size
    assert len(iaes) == len(variants)  # every new value was used


def test_vmap_over_a_gain_equals_separate_runs():
    cfg, p = _short()
    values = np.array([2.0, 5.0, 8.0, 11.0])
    batch = tj.simulate_batch(cfg, p, {"gains.a": values})
    for i, a in enumerate(values):
        single = tj.simulate(cfg, tj.set_leaf(p, "gains.a", float(a)))
        for name, v in single.metrics.items():
            np.testing.assert_allclose(float(batch.metrics[name][i]), float(v), rtol=1e-12, atol=1e-12)
        assert int(batch.status[i]) == int(single.status)


def test_vmap_over_a_plant_parameter_equals_separate_runs():
    cfg, p = _short("pid", tj.PAPER_SETTINGS["pid"])
    values = np.array([0.005, 0.01, 0.02])
    batch = tj.simulate_batch(cfg, p, {"plant.m": values})
    for i, m in enumerate(values):
        single = tj.simulate(cfg, tj.set_leaf(p, "plant.m", float(m)))
        for name, v in single.metrics.items():
            np.testing.assert_allclose(float(batch.metrics[name][i]), float(v), rtol=1e-12, atol=1e-12)


def test_nested_vmap_over_two_leaves():
    cfg, p = _short()
    amps = jnp.array([0.5, 1.0, 2.0])
    masses = jnp.array([0.008, 0.012])
    run = lambda a, m: rollout(cfg, tj.set_leaf(tj.set_leaf(p, "friction.amplitude", a), "plant.m", m)).metrics["iae"]
    grid = jax.vmap(jax.vmap(run, (None, 0)), (0, None))(amps, masses)
    assert grid.shape == (3, 2)
    np.testing.assert_allclose(float(grid[2, 1]), float(run(2.0, 0.012)), rtol=1e-12)


@pytest.mark.slow
def test_blocked_batches_equal_one_vmap_and_do_not_recompile():
    # 10 rows in blocks of 4 (two blocks and a remainder of 2) against one vmap over all 10
    cfg, p = _short()
    values = np.linspace(2.0, 11.0, 10)
    whole = tj.simulate_batch(cfg, p, {"gains.a": values}, block_rows=0)
    blocked = tj.simulate_batch(cfg, p, {"gains.a": values}, block_rows=4)
    for name, v in whole.metrics.items():
        np.testing.assert_allclose(np.asarray(blocked.metrics[name]), np.asarray(v), rtol=1e-12, atol=1e-12, err_msg=name)
    np.testing.assert_array_equal(np.asarray(blocked.status), np.asarray(whole.status))
    from tabjax.sim import _batch as batch
    size = batch.run_batch._cache_size()
    again = tj.simulate_batch(cfg, tj.set_leaf(p, "plant.m", 0.011), {"gains.a": values + 1.0}, block_rows=4)
    assert batch.run_batch._cache_size() == size
    assert not np.allclose(np.asarray(again.metrics["iae"]), np.asarray(blocked.metrics["iae"]))
    with pytest.raises(ValueError, match="block_rows"):
        tj.simulate_batch(cfg, p, {"gains.a": values}, block_rows=-1)


@pytest.mark.slow
@pytest.mark.parametrize("controller,dtype", [("afsmc", "float32"), ("afsmc", "float64"), ("pid", "float64")])
def test_blocks_of_rows_compute_one_vmaps_bits(controller, dtype):
    """Blocks change where the rows run, not what they compute: 3.5 blocks of 64 rows, in a
    sweep-built program (the base folded in), bit for bit against one vmap over every row."""
    import dataclasses

    from tabjax.sim import _batch as batch

    settings = dataclasses.replace(tj.PAPER_SETTINGS[controller], dtype=dtype)
    cfg, params = tj.build("tracking_step", controller, settings, final_time_s=0.1)
    amplitudes = np.linspace(0.0, 4.0, 64 * 7 // 2)
    out = []
    for rows in (64, 0):
        program = batch.program(cfg, ("friction.amplitude",), fixed=params, block_rows=rows)
        out.append(jax.tree_util.tree_map(np.asarray, program((), (amplitudes,))))
    (blocked, status), (whole, whole_status) = out
    np.testing.assert_array_equal(status, whole_status)
    assert np.isfinite(whole["iae"]).all()
    for name in whole:
        np.testing.assert_array_equal(blocked[name], whole[name], err_msg=name)
