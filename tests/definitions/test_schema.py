"""One definition schema for every file kind: [base], settings and fixed leaves parsed by one
parser (the same key gives the same error in a sweep, a tuning problem, an uncertainty set and
the margins file), allowed keys derived from the dataclasses, errors that locate the key."""
import dataclasses

import numpy as np
import pytest

from tabjax.definitions import _axes as axes, _margins as margins, _schema as schema, _sweep as sweep, _tune as tune, _worst as worst
from tabjax.errors import DefinitionError
from tabjax.sim import _experiments as experiments
from definition_files import DROP, edit
from sweep_helpers import TINY, write

SHIPPED = {"sweep": (sweep.resolve, "friction_grid"), "tune": (tune.resolve, "afsmc"),
           "worst": (worst.resolve, "step"), "margins": (lambda name, **kw: margins.resolve(**kw), None)}


def test_allowed_keys_come_from_the_dataclasses():
    fields = {f.name for f in dataclasses.fields(experiments.Settings)}
    assert set(schema.SETTINGS_KEYS) == fields - {"dtype", "accel_measurement"}
    assert set(schema.BASE_KEYS) == {f.name for f in dataclasses.fields(schema.BaseTable)}
    assert set(axes.AXIS_KEYS) == {f.name for f in dataclasses.fields(axes.AxisTable)}
    assert schema.SETTINGS_KEYS["control_period_s"] == (int, float) and schema.SETTINGS_KEYS["startup_steps"] is int
    assert set(sweep.TOP_KEYS) == {f.name for f in dataclasses.fields(sweep.SweepTable)}


@pytest.mark.parametrize("kind", list(SHIPPED))
@pytest.mark.parametrize("override,message", [
    ("base.settings.afsmc.plant_stepp=1e-5", "base.settings.afsmc: unknown key 'plant_stepp' (did you mean 'plant_step_s'?)"),
    ("base.dtype=\"float16\"", "base.dtype: must be one of float32, float64; got 'float16'"),
    ("base.settings.afsmcc.plant_step_s=1e-5", "base.settings: must be one of afsmc, "),
    ("base.final_time_s=-1", "base.final_time_s: must be a finite number > 0, got -1"),
    ("base.set.plant.mm=0.01", "base.set: plant.mm: no field 'mm' here"),
])
def test_one_parser_for_base_in_every_file_kind(kind, override, message):
    resolve, name = SHIPPED[kind]
    key, _, value = override.partition("=")
    from tabjax.definitions import _reading as reading

    with pytest.raises(DefinitionError) as info:
        resolve(name, overrides=reading.parse_set([override]))
    text = str(info.value)
    assert message in text and "\n" not in text and text.startswith(str(reading.DEFINITIONS_DIR)), text


def test_margins_takes_base_like_the_other_kinds():
    from tabjax.definitions import _reading as reading

    with pytest.raises(DefinitionError, match=r"top level: unknown key 'dtype'"):
        margins.resolve(overrides=reading.parse_set(["dtype=\"float32\""]))
    with pytest.raises(DefinitionError, match=r"base: unknown key 'friction'"):  # margins runs the experiments as given
        margins.resolve(overrides=reading.parse_set(["base.friction=\"lugre\""]))
    plan = margins.resolve(overrides=reading.parse_set(["base.final_time_s=2.5", "base.dtype=\"float32\""]))
    assert plan.final_time_s == 2.5 and plan.dtype == "float32" and plan.settings["afsmc"].dtype == "float32"


def test_fixed_leaves_for_every_controller_or_for_one(tmp_path):
    text = edit(TINY, {"base.set": {"plant.m": 0.011, "afsmc": {"gains.a": 3.5}}})
    plan = sweep.resolve(str(write(tmp_path, text)))
    by = {job.controller: job.params for job in plan.jobs}
    assert float(by["afsmc"].plant.m) == float(by["pid"].plant.m) == 0.011
    assert float(by["afsmc"].gains.a) == 3.5 and not hasattr(by["pid"].gains, "a")
    # nested keys from --set land in the same place as quoted dotted keys
    from tabjax.definitions import _reading as reading

    again = sweep.resolve(str(write(tmp_path, TINY)), overrides=reading.parse_set(["base.set.plant.m=0.011"]))
    assert all(float(job.params.plant.m) == 0.011 for job in again.jobs)


def test_errors_locate_the_axis_and_key(tmp_path):
    bad = edit(TINY, {"axis.1.logspace": [0.5, 50.0]})
    with pytest.raises(DefinitionError, match=r"axis\[1\]\.logspace: must be \[low, high, n\]"):
        sweep.resolve(str(write(tmp_path, bad)))
    parted = edit(TINY, {"axis": DROP, "part": [{"name": "p", "axis": [{"leaf": "plant.m", "uniformm": [0.01, 0.02]}]}]})
    with pytest.raises(DefinitionError, match=r"part\[0\]\.axis\[0\]: unknown key 'uniformm' \(did you mean 'uniform'\?\)"):
        sweep.resolve(str(write(tmp_path, parted)))


def test_degree_aliases_convert_once():
    assert schema.internal_path("initial.alpha_deg") == "initial.alpha_rad"
    assert schema.internal_path("gains.fuzzy.rate_sigma_deg_s") == "gains.fuzzy.rate_sigma_rad_s"
    np.testing.assert_allclose(schema.to_internal("initial.alpha_deg", np.array([180.0])), [np.pi])
    assert schema.to_internal("plant.m", np.array([2.0]))[0] == 2.0


def test_a_leaf_written_in_degrees_is_that_leaf_not_an_alias(tmp_path):
    """The fuzzy sets' own leaves are in degrees (gains.fuzzy.alpha_sigma_deg): fixed and swept as
    written, with their values as given; initial.alpha_deg, which is not a leaf, stays an alias."""
    import tabjax

    _, params = tabjax.build("tracking_step", "afsmc")
    assert schema.internal_path("gains.fuzzy.alpha_sigma_deg", params) == "gains.fuzzy.alpha_sigma_deg"
    assert schema.internal_path("initial.alpha_deg", params) == "initial.alpha_rad"
    assert schema.to_internal("gains.fuzzy.alpha_sigma_deg", np.array([7.0]), params)[0] == 7.0
    afsmc = edit(TINY, {"controllers": ["afsmc"]})
    fixed = edit(afsmc, {"base.set": {"gains.fuzzy.alpha_sigma_deg": 7.0}})
    plan = sweep.resolve(str(write(tmp_path, fixed, "fixed.toml")))
    job = plan.jobs[0]
    assert float(np.asarray(tabjax.get_leaf(job.params, "gains.fuzzy.alpha_sigma_deg"))) == 7.0
    swept = edit(afsmc, {"axis.0.leaf": "gains.fuzzy.alpha_sigma_deg"})
    plan = sweep.resolve(str(write(tmp_path, swept, "swept.toml")))
    (leaf, values), = [(k, v) for k, v in plan.jobs[0].assignments if "fuzzy" in k]
    assert leaf == "gains.fuzzy.alpha_sigma_deg" and np.allclose(np.unique(values), np.linspace(0.0, 3.0, 4))
