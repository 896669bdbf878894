"""Sweep results in pandas, xarray and Parquet (tabjax.report.results): the Dataset's
coordinates are the definition's grid, a metric is the same number in the CSV, the Parquet file
and the Dataset, and unreadable results give one line naming the problem. The expected values
come from the definition and from the files read with the csv module and pyarrow."""
import csv
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from tabjax import cli
from tabjax.definitions import _sweep as sweepdef
from tabjax.errors import ResultsError
from tabjax.report import results
from tabjax.sim._metrics import METRIC_NAMES, METRIC_UNITS, STATUS_NAMES
from tabjax.studies import sweep

import extras
from definition_files import AFSMC_SETTINGS, tiny_base
from sweep_helpers import ROOT, write

# the analysis extra; under CI=true a missing one fails this file instead of skipping it
pd = extras.require("pandas", "analysis")
xr = extras.require("xarray", "analysis")
pq = extras.require("pyarrow.parquet", "analysis")

# an amplitude grid given out of order, so that "the definition's order" is not sorted order
GRID = {
    "description": "a 3 x 4 grid", "controllers": ["afsmc", "pid"], "seed": 3,
    "base": tiny_base(0.2, "float32", settings=AFSMC_SETTINGS),
    "axis": [{"leaf": "friction.amplitude", "values": [3.0, 1.0, 2.0]},
             {"leaf": "friction.frequency_rad_s", "linspace": [0.5, 50.0, 4]}],
}

RANDOM = {
    "description": "random draws", "controllers": ["pid", "lqr"], "seed": 11, "combine": "zip", "count": 6,
    "base": tiny_base(0.2),
    "axis": [{"leaf": "friction.amplitude", "uniform": [0.0, 3.0]},
             {"leaf": "plant.m", "relative": True, "loguniform": [0.5, 2.0]},
             {"leaf": "sensor.key", "keys": True}],
}

PARTS = {
    "description": "two parts", "controllers": ["pid"], "seed": 0,
    "base": tiny_base(0.2),
    "part": [{"name": "amplitude", "axis": [{"leaf": "friction.amplitude", "values": [0.0, 1.0]}]},
             {"name": "gain", "axis": [{"leaf": "actuator.gain", "values": [0.5, 1.0, 2.0]}]}],
}


def _csv_rows(directory):
    with open(Path(directory) / "metrics.csv", newline="") as handle:
        return list(csv.DictReader(handle))


def _csv_floats(rows, name):
    return np.array([float(r[name]) if r[name] != "" else np.nan for r in rows])


@pytest.fixture(scope="module")
def grid_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("grid")
    plan = sweepdef.resolve(str(write(tmp, GRID, "grid.toml")))
    sweep.run(plan, tmp / "both", chunk=5, progress=False, fmt="both")
    return tmp, plan


def test_the_dataset_coordinates_are_the_definition_grid(grid_run):
    tmp, _ = grid_run
    ds = results.load(tmp / "both").to_xarray()
    assert ds["iae"].dims == ("controller", "friction.amplitude", "friction.frequency_rad_s")
    assert list(ds["controller"].values) == ["afsmc", "pid"]
    assert ds["friction.amplitude"].values.tolist() == [3.0, 1.0, 2.0]   # the definition's order
    np.testing.assert_array_equal(ds["friction.frequency_rad_s"].values, np.linspace(0.5, 50.0, 4))
    assert ds["friction.amplitude"].attrs["units"] == "N"
    assert ds["friction.frequency_rad_s"].attrs["units"] == "rad/s"
    for name in ("iae", "settling_time_s", "tv_u"):
        assert ds[name].attrs["units"] == METRIC_UNITS[name]
    manifest = json.loads(ds.attrs["manifest"])
    assert manifest == json.loads((tmp / "both" / "manifest.json").read_text())
    assert ds.attrs["seed"] == 3 and ds.attrs["sweep"] == "grid"


def test_a_metric_is_the_same_number_in_csv_parquet_and_dataset(grid_run):
    tmp, _ = grid_run
    rows = _csv_rows(tmp / "both")
    table = pq.read_table(tmp / "both" / "metrics.parquet")
    loaded = results.load(tmp / "both")
    frame = loaded.to_pandas()
    ds = loaded.to_xarray()
    assert len(rows) == table.num_rows == len(frame) == 24
    for name in [m for m in METRIC_NAMES if m in rows[0]]:
        from_csv = _csv_floats(rows, name)
        from_parquet = np.array([np.nan if v is None else v for v in table.column(name).to_pylist()], float)
        from_dataset = np.array([float(ds[name].sel({"controller": r["controller"],
                                                     "friction.amplitude": float(r["friction.amplitude"]),
                                                     "friction.frequency_rad_s": float(r["friction.frequency_rad_s"])}))
                                 for r in rows])
        for other in (from_parquet, frame[name].to_numpy(), from_dataset):
            np.testing.assert_array_equal(other, from_csv, err_msg=name)
    status = [str(ds["status"].sel({"controller": r["controller"], "friction.amplitude": float(r["friction.amplitude"]),
                                    "friction.frequency_rad_s": float(r["friction.frequency_rad_s"])}).item())
              for r in rows]
    assert status == [r["status"] for r in rows] == table.column("status").to_pylist()


def test_the_frame_has_proper_dtypes_and_the_parquet_file_the_manifest(grid_run):
    tmp, _ = grid_run
    frame = results.load(tmp / "both").to_pandas()
    assert isinstance(frame["controller"].dtype, pd.CategoricalDtype)
    assert list(frame["status"].cat.categories) == list(STATUS_NAMES)
    assert frame["index"].dtype == np.int64 and frame["iae"].dtype == np.float64
    assert frame["overshoot_deg"].dtype == np.float64
    from_parquet = results.load(tmp / "both" / "metrics.parquet").to_pandas()
    pd.testing.assert_frame_equal(from_parquet, frame)
    meta = json.loads(pq.read_schema(tmp / "both" / "metrics.parquet").metadata[b"tabjax.manifest"])
    manifest = json.loads((tmp / "both" / "manifest.json").read_text())
    assert meta == {k: v for k, v in manifest.items() if k not in results.RUN_FIELDS}
    assert meta["digest"] == manifest["digest"] and meta["definition"] == manifest["definition"]


def test_parquet_alone_is_byte_identical_for_another_chunk_size_and_replaces_a_stale_csv(grid_run):
    tmp, plan = grid_run
    out = tmp / "parquet"
    shutil.copytree(tmp / "both", out)   # a CSV from an earlier run sits there
    sweep.run(plan, out, chunk=7, progress=False, fmt="parquet")
    assert not (out / "metrics.csv").exists()
    assert (out / "metrics.parquet").read_bytes() == (tmp / "both" / "metrics.parquet").read_bytes()
    loaded = results.load(out)
    assert loaded.format == "parquet"
    pd.testing.assert_frame_equal(loaded.to_pandas(), results.load(tmp / "both").to_pandas())


def test_a_random_sweep_has_a_draw_dimension_with_the_sampled_coordinates(tmp_path):
    plan = sweepdef.resolve(str(write(tmp_path, RANDOM, "random.toml")))
    sweep.run(plan, tmp_path / "out", chunk=4, progress=False)
    rows = _csv_rows(tmp_path / "out")
    ds = results.load(tmp_path / "out").to_xarray()
    assert dict(ds.sizes) == {"controller": 2, "draw": 6}
    first = [r for r in rows if r["controller"] == "pid"]
    assert ds["friction.amplitude"].dims == ("draw",)   # the same draws for both controllers
    np.testing.assert_array_equal(ds["friction.amplitude"].values, _csv_floats(first, "friction.amplitude"))
    assert ds["plant.m_ratio"].attrs["units"] == "1"
    assert ds["sensor.key"].dtype == np.uint64
    assert ds["sensor.key"].values.tolist() == [int(r["sensor.key"]) for r in first]
    for r in rows:
        assert float(ds["itae"].sel(controller=r["controller"], draw=int(r["index"]))) == float(r["itae"])
    frame = results.load(tmp_path / "out").to_pandas()
    assert frame["sensor.key"].dtype == np.uint64


def test_parts_are_one_dataset_each(tmp_path):
    plan = sweepdef.resolve(str(write(tmp_path, PARTS, "parts.toml")))
    sweep.run(plan, tmp_path / "out", chunk=8, progress=False)
    loaded = results.load(tmp_path / "out")
    assert loaded.parts == ["amplitude", "gain"]
    with pytest.raises(ResultsError, match="parts amplitude, gain"):
        loaded.to_xarray()
    with pytest.raises(ResultsError, match="no part 'nope'"):
        loaded.to_xarray(part="nope")
    gain = loaded.to_xarray(part="gain")
    assert gain["iae"].dims == ("controller", "actuator.gain")
    assert gain["actuator.gain"].values.tolist() == [0.5, 1.0, 2.0] and gain.attrs["part"] == "gain"
    rows = [r for r in _csv_rows(tmp_path / "out") if r["part"] == "gain"]
    np.testing.assert_array_equal(gain["iae"].values[0], _csv_floats(rows, "iae"))
    assert "friction.amplitude" not in gain.variables


def test_committed_results_load_in_both_libraries():
    for name in ("friction_grid", "hardware_monte_carlo"):
        loaded = results.load(ROOT / "results" / name)
        frame = loaded.to_pandas()
        assert len(frame) == loaded.manifest["rollouts"]
        ds = loaded.to_xarray()
        if name == "friction_grid":   # committed as metrics.csv
            rows = _csv_rows(loaded.directory)
            assert [r["controller"] for r in rows] == list(frame["controller"])
            np.testing.assert_array_equal(_csv_floats(rows, "itae"), frame["itae"].to_numpy())
            assert dict(ds.sizes) == {"controller": 4, "friction.amplitude": 32, "friction.frequency_rad_s": 32}
            np.testing.assert_array_equal(ds["friction.amplitude"].values, np.linspace(0.0, 4.0, 32))
            np.testing.assert_allclose(ds["friction.frequency_rad_s"].values, np.geomspace(0.1, 100.0, 32), rtol=1e-15)
        else:   # committed as metrics.parquet (16384 rows): read here with pyarrow alone
            table = pq.read_table(loaded.directory / "metrics.parquet").to_pydict()
            assert table["controller"] == list(frame["controller"].astype(str))
            np.testing.assert_array_equal(np.array(table["itae"], float), frame["itae"].to_numpy())
            assert dict(ds.sizes) == {"controller": 4, "draw": 4096}
            assert ds["friction.family"].dims == ("draw",)
            family = [f for f, c in zip(table["friction.family"], table["controller"]) if c == "afsmc"]
            assert ds["friction.family"].values.tolist() == family
            assert isinstance(frame["friction.family"].dtype, pd.CategoricalDtype)
        ok = frame[(frame["controller"] == "afsmc") & (frame["status"] == "ok")]
        assert float(np.median(ok["itae"])) == pytest.approx(
            loaded.summary["by_controller"]["afsmc"]["metrics"]["itae"]["p50"], rel=1e-12)


def _one_line(exc_info, *words):
    message = str(exc_info.value)
    assert "\n" not in message
    for w in words:
        assert w in message, message


def test_unloadable_results_are_one_line_naming_the_problem(tmp_path, grid_run):
    with pytest.raises(ResultsError) as e:
        results.load(tmp_path / "missing")
    _one_line(e, "missing")
    interrupted = tmp_path / "interrupted"
    (interrupted / ".chunks").mkdir(parents=True)
    with pytest.raises(ResultsError) as e:
        results.load(interrupted)
    _one_line(e, str(interrupted), "interrupted run", "--out")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ResultsError) as e:
        results.load(tmp_path / "empty")
    _one_line(e, "no metrics.csv or metrics.parquet")
    src, _ = grid_run
    for broken, damage in (("no_manifest", lambda d: (d / "manifest.json").unlink()),
                           ("bad_summary", lambda d: (d / "summary.json").write_text("{")),
                           ("bad_csv", lambda d: ((d / "metrics.parquet").unlink(),
                                                  (d / "metrics.csv").write_text("index,controller,status\n1,afsmc\n"))),
                           ("bad_parquet", lambda d: ((d / "metrics.csv").unlink(),
                                                      (d / "metrics.parquet").write_bytes(b"PAR1 not really")))):
        d = tmp_path / broken
        shutil.copytree(src / "both", d)
        damage(d)
        with pytest.raises(ResultsError) as e:
            results.load(d).to_pandas()
        _one_line(e, broken)


def test_a_missing_analysis_library_is_one_line(monkeypatch, grid_run, tmp_path, capsys):
    tmp, _ = grid_run
    loaded = results.load(tmp / "both")
    monkeypatch.setitem(sys.modules, "xarray", None)
    with pytest.raises(ResultsError) as e:
        loaded.to_xarray()
    _one_line(e, "xarray", "pip install 'tabjax[analysis]'")
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    code = cli.main_wrapper(sweep.main, [str(write(tmp_path, GRID, "g.toml")), "--format", "parquet",
                                         "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and "pyarrow" in err and "tabjax[analysis]" in err
    assert not (tmp_path / "out").exists()


def test_the_report_is_rewritten_from_a_directory(tmp_path, grid_run, capsys):
    tmp, _ = grid_run
    d = tmp_path / "copy"
    shutil.copytree(tmp / "both", d)
    written = (d / "report.md").read_bytes()
    (d / "report.md").unlink()
    assert cli.main_wrapper(sweep.main, ["--report", str(d)]) == 0
    assert (d / "report.md").read_bytes() == written
    assert cli.main_wrapper(sweep.main, ["--report", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nothing" in err[0]
