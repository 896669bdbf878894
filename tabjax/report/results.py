"""A sweep's outputs for analysis in pandas and xarray: ``load("friction_grid").to_pandas()``.

``load`` takes a sweep's output directory (or a name under results/, or a ``metrics.parquet``
file, whose metadata holds the manifest) and reads its manifest and summary; ``to_pandas`` and
``to_xarray`` read the metrics (``metrics.csv`` or ``metrics.parquet``). Both need the
``analysis`` extra (pandas, xarray, pyarrow). The same typing applies to both formats, so a
number read from the CSV, from the Parquet file and from the Dataset is the same float.
"""
from __future__ import annotations

import importlib
import io
import json
from pathlib import Path
from typing import Optional

import numpy as np

from tabjax.definitions._axes import GRID_SAMPLERS
from tabjax.definitions._schema import leaf_unit
from tabjax.errors import ResultsError
from tabjax.report import stats
from tabjax._util import files
from tabjax.sim._metrics import METRIC_NAMES, METRIC_UNITS, STATUS_NAMES, UNREACHED

RESULTS_DIR = Path("results")
FORMATS = ("csv", "parquet")
METRICS_FILES = {"csv": "metrics.csv", "parquet": "metrics.parquet"}
MANIFEST_KEY = b"tabjax.manifest"   # the manifest's JSON in the Parquet file's key-value metadata
# what a run's manifest says of that run rather than of its results; left out of the Parquet
# file's metadata, so that the file is byte-identical for any chunk size, device count and format
RUN_FIELDS = ("wall_time_s", "compile_time_s", "compile_time_per_program_s", "run_time_s", "chunks_run",
              "chunks_reused", "rollouts_per_s", "rollout_steps_per_s", "devices", "executor", "chunk_size",
              "format", "programs")
NAME_COLUMNS = ("controller", "part")
INTEGER_SUFFIXES = ("_steps", "_samples")   # integer leaves (a delay in samples); other numbers are floats
INSTALL_HINT = "pip install 'tabjax[analysis]'"


def need(module: str, what: str):
    """Import an optional module of the analysis extra, or fail with one line saying how to get it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ResultsError(f"{what} needs {module.split('.')[0]}, which is not installed: {INSTALL_HINT}") from None


def is_coordinate(name: str) -> bool:
    """True for a swept coordinate column (not the row index, a name, the status or a metric)."""
    return name not in {"index", *NAME_COLUMNS, "status", *METRIC_NAMES}


def typed_frame(handle, source: str):
    """metrics.csv text as a DataFrame with proper dtypes: int64 index, categoricals for the
    controller, part, status and string coordinates, uint64 PRNG keys, float64 metrics (NaN
    where a metric does not apply), numbers parsed to the float they were written from."""
    pd = need("pandas", "reading a sweep's metrics")
    try:
        raw = pd.read_csv(handle, dtype=str, keep_default_na=False, na_filter=False)
    except (ValueError, pd.errors.ParserError) as exc:
        raise ResultsError(f"{source}: not a metrics table ({str(exc).splitlines()[0]})") from None
    for required in ("index", "controller", "status"):
        if required not in raw.columns:
            raise ResultsError(f"{source}: no {required!r} column; columns: {', '.join(raw.columns)}")
    unknown = sorted(set(raw["status"]) - set(STATUS_NAMES))
    if unknown:   # also what a short (truncated) row leaves in the last column
        raise ResultsError(f"{source}: status {unknown[0]!r} in column 'status'; allowed: {', '.join(STATUS_NAMES)}")
    out = {}
    for name in raw.columns:
        try:
            out[name] = _typed_column(pd, name, raw[name].to_numpy(dtype=object))
        except (ValueError, OverflowError) as exc:
            raise ResultsError(f"{source}: column {name!r}: {exc}") from None
    return pd.DataFrame(out)


def _typed_column(pd, name: str, text: np.ndarray):
    empty = text == ""
    if name == "index":
        return text.astype(np.int64)
    if name == "status":
        return pd.Categorical(text, categories=list(STATUS_NAMES))
    if name in NAME_COLUMNS:
        return pd.Categorical(text, categories=list(dict.fromkeys(text)))
    if name in METRIC_NAMES:
        return _floats(text, empty)
    if not empty.any() and (name.endswith("key") or name.endswith(INTEGER_SUFFIXES)):
        try:   # integer leaves; PRNG keys are unsigned 64-bit, which a float64 would round
            return text.astype(np.uint64 if name.endswith("key") else np.int64)
        except (ValueError, OverflowError):
            pass
    try:
        return _floats(text, empty)
    except ValueError:   # labels: a categorical, in the order of first appearance
        values = np.where(empty, None, text)
        return pd.Categorical(values, categories=[v for v in dict.fromkeys(values.tolist()) if v is not None])


def _floats(text: np.ndarray, empty: np.ndarray) -> np.ndarray:
    # float() of each cell (NumPy's object -> float64): the exact inverse of the writer's 17 digits
    return np.where(empty, "nan", text).astype(np.float64)


def parquet_bytes(csv_text: str, manifest: dict) -> bytes:
    """metrics.parquet for a sweep: the typed table of ``csv_text`` (zstd-compressed), with the
    manifest's JSON (less its :data:`RUN_FIELDS`) in the file's metadata under ``tabjax.manifest``."""
    pa = need("pyarrow", "--format parquet")
    pq = need("pyarrow.parquet", "--format parquet")
    frame = typed_frame(io.StringIO(csv_text), "metrics.csv")
    table = pa.Table.from_pandas(frame, preserve_index=False)
    kept = {k: v for k, v in manifest.items() if k not in RUN_FIELDS}
    meta = {**(table.schema.metadata or {}), MANIFEST_KEY: json.dumps(files.jsonable(kept), sort_keys=True).encode()}
    table = table.replace_schema_metadata(meta)
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd")
    return sink.getvalue().to_pybytes()


def check_format(fmt: str) -> None:
    """Fail early (one line) when an output format's libraries are missing."""
    if fmt == "parquet":
        need("pandas", "--format parquet")
        need("pyarrow", "--format parquet")


class SweepResults:
    """A sweep's outputs: ``manifest`` and ``summary`` (dicts), ``figures`` (paths) and the
    metrics file, read by :meth:`to_pandas` and :meth:`to_xarray`."""

    def __init__(self, directory: Path, metrics_path: Path, manifest: dict, summary: Optional[dict]):
        self.directory = Path(directory)
        self.metrics_path = Path(metrics_path)
        self.manifest = manifest
        # a summary.json of a run before sweeps said valid (ok, success_rate) reads with the keys of now
        self.summary = stats.readable_summary(summary) if summary is not None else None
        self.figures = [self.directory / f for f in manifest.get("figures", [])]
        self._frame = None

    def __repr__(self) -> str:
        return (f"SweepResults({self.manifest.get('sweep')!r}: {self.manifest.get('rollouts')} rollouts "
                f"in {self.metrics_path})")

    def __len__(self) -> int:
        return len(self.to_pandas())

    @property
    def format(self) -> str:
        """"csv" or "parquet"."""
        return "parquet" if self.metrics_path.suffix == ".parquet" else "csv"

    def to_pandas(self):
        """One row per rollout: ``index`` (the row within its controller's job), ``controller``
        (and ``part``) as categoricals, the swept coordinates (float64, int64, uint64 keys, or
        categoricals for names), every metric as float64 (NaN where it does not apply) and
        ``status`` (a categorical of ok, diverged, left_model, nonfinite). A new frame each call."""
        if self._frame is None:
            self._frame = self._read()
        return self._frame.copy()

    def _read(self):
        if self.format == "csv":
            with open(self.metrics_path, newline="") as handle:
                return typed_frame(handle, str(self.metrics_path))
        pq = need("pyarrow.parquet", "reading metrics.parquet")
        need("pandas", "reading metrics.parquet")
        try:
            return pq.read_table(self.metrics_path).to_pandas()
        except (OSError, ValueError) as exc:   # pyarrow's ArrowInvalid is a ValueError
            raise ResultsError(f"{self.metrics_path}: not a readable Parquet file ({str(exc).splitlines()[0]})") from None

    @property
    def coordinates(self) -> list[str]:
        """The swept coordinate columns."""
        return [c for c in self.to_pandas().columns if is_coordinate(c)]

    @property
    def parts(self) -> list[str]:
        """The sweep's parts ([""] when it has none)."""
        frame = self.to_pandas()
        return list(frame["part"].cat.categories) if "part" in frame else [""]

    def to_xarray(self, part: Optional[str] = None):
        """An ``xarray.Dataset`` of one part (``part`` may be left out when there is one).

        Grid sweeps (every axis a ``values``/``linspace``/``logspace`` sampler, combined as a
        product) have the dimensions ``controller`` and one per axis, whose coordinates are the
        grid's values in the definition's order. Other sweeps have ``controller`` and ``draw``
        (the row index within a controller), with the sampled coordinates as variables over
        ``draw`` (over ``controller`` too where they differ between controllers). Every metric
        and ``status`` is a variable (NaN / "" where a controller has no such point); units are
        in each variable's ``attrs["units"]``. ``attrs`` holds the sweep's name, digest, seed
        and part, and the whole manifest as JSON under ``"manifest"``."""
        need("xarray", "to_xarray")
        frame = self.to_pandas()
        parts = self.parts
        if part is None:
            if len(parts) > 1:
                raise ResultsError(f"{self.directory}: the sweep has parts {', '.join(parts)}; "
                                   f"to_xarray(part=...) takes one of them")
            part = parts[0]
        elif part not in parts:
            raise ResultsError(f"{self.directory}: no part {part!r}; parts: {', '.join(parts) or '(none)'}")
        if "part" in frame:
            frame = frame[frame["part"] == part].drop(columns="part")
        coords = [c for c in frame.columns if is_coordinate(c) and not frame[c].isna().all()]
        grid = self._grid_axes(part, coords, frame)
        ds = _grid_dataset(frame, grid) if grid else _draw_dataset(frame, coords)
        ds.attrs = {"sweep": self.manifest.get("sweep", ""), "digest": self.manifest.get("digest", ""),
                    "seed": self.manifest.get("seed", 0), "part": part,
                    "manifest": json.dumps(files.jsonable(self.manifest), sort_keys=True)}
        return ds

    def _grid_axes(self, part: str, coords: list, frame) -> list:
        """The grid's axis columns, or [] when the part is not a full product of grid axes."""
        definition = self.manifest.get("definition", {})
        axes, combine = definition.get("axis", []), definition.get("combine", "product")
        for p in definition.get("part") or []:
            if p.get("name", "") == part:
                axes, combine = p.get("axis", []), p.get("combine", combine)
        grid = combine == "product" and axes and all(any(s in ax for s in GRID_SAMPLERS) for ax in axes)
        if not grid or not coords:
            return []
        sizes = [frame[c].nunique(dropna=False) for c in coords]
        for _, rows in frame.groupby("controller", observed=True):
            if len(rows) != int(np.prod(sizes)) or rows.duplicated(subset=coords).any():
                return []
        return coords


def _variable_attrs(name: str) -> dict:
    if name == "status":
        return {"description": "rollout status: " + ", ".join(STATUS_NAMES) + " (docs/sweeps.md)"}
    unit = METRIC_UNITS.get(name) if name in METRIC_NAMES else leaf_unit(name)
    attrs = {"units": unit} if unit else {}
    if name in UNREACHED:
        attrs["description"] = "NaN where it does not apply or a failed rollout never reached it (docs/results.md)"
    elif name in METRIC_NAMES:
        attrs["description"] = "a failed rollout's value up to its failure (docs/results.md)"
    return attrs


def _values(series):
    """A column as a NumPy array for xarray: numbers as they are, categoricals as strings."""
    if hasattr(series, "cat"):
        return series.astype(object).where(series.notna(), "").to_numpy()
    return series.to_numpy()


def _scatter(shape, where, values: np.ndarray) -> np.ndarray:
    """An array of ``shape`` holding ``values`` at the positions ``where``: NaN ("" for names)
    at the points no row fills; integers (PRNG keys) stay integers where every point is filled."""
    if values.dtype.kind in "iu":
        out = np.zeros(shape, values.dtype)
        out[where] = values
        filled = np.zeros(shape, bool)
        filled[where] = True
        if filled.all():
            return out
        values = values.astype(np.float64)
    out = np.full(shape, np.nan) if values.dtype.kind == "f" else np.full(shape, "", dtype=object)
    out[where] = values
    return out


def _grid_dataset(frame, axes: list):
    xr = need("xarray", "to_xarray")
    controllers = list(frame["controller"].cat.categories)
    controllers = [c for c in controllers if (frame["controller"] == c).any()]
    first = frame[frame["controller"] == controllers[0]]
    levels = {a: list(dict.fromkeys(_values(first[a]).tolist())) for a in axes}
    shape = (len(controllers), *(len(levels[a]) for a in axes))
    position = [frame["controller"].map({c: i for i, c in enumerate(controllers)}).to_numpy(np.int64)]
    for a in axes:
        lookup = {v: i for i, v in enumerate(levels[a])}
        position.append(np.array([lookup[v] for v in _values(frame[a]).tolist()], np.int64))
    flat = np.ravel_multi_index(position, shape)
    variables = {}
    for name in [c for c in frame.columns if c in METRIC_NAMES or c == "status"]:
        data = _scatter(int(np.prod(shape)), flat, _values(frame[name]))
        variables[name] = (("controller", *axes), data.reshape(shape), _variable_attrs(name))
    coords = {"controller": controllers}
    for a in axes:
        coords[a] = (a, np.array(levels[a]), _variable_attrs(a))
    return xr.Dataset(variables, coords=coords)


def _draw_dataset(frame, coords: list):
    xr = need("xarray", "to_xarray")
    controllers = [c for c in frame["controller"].cat.categories if (frame["controller"] == c).any()]
    n_draws = int(frame["index"].max()) + 1 if len(frame) else 0
    row = frame["controller"].map({c: i for i, c in enumerate(controllers)}).to_numpy(np.int64)
    draw = frame["index"].to_numpy(np.int64)
    variables = {}
    for name in [c for c in frame.columns if c in METRIC_NAMES or c == "status" or c in coords]:
        data = _scatter((len(controllers), n_draws), (row, draw), _values(frame[name]))
        dims = ("controller", "draw")
        shared = len(controllers) > 0 and all(_same(data[0], data[i]) for i in range(1, len(controllers)))
        if name in coords and shared:   # the same draws for every controller
            data, dims = data[0], ("draw",)
        variables[name] = (dims, data, _variable_attrs(name))
    return xr.Dataset(variables, coords={"controller": controllers, "draw": np.arange(n_draws)})


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    if a.dtype.kind == "f":
        return bool(np.array_equal(a, b, equal_nan=True))
    return bool((a == b).all())


def _read_json(path: Path, what: str) -> dict:
    if not path.exists():
        raise ResultsError(f"{path.parent}: no {path.name} (not a whole sweep output: {what})")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ResultsError(f"{path}: not valid JSON ({exc})") from None


def load(name_or_path: str | Path, results_dir: Optional[Path] = None) -> SweepResults:
    """The outputs of ``tabjax sweep NAME`` as pandas and xarray objects.

    Args:
        name_or_path: an output directory, a sweep name under ``results_dir``, or a
            ``metrics.parquet`` file on its own.
        results_dir: where sweep names are looked up (default ``results/``).

    Returns:
        The SweepResults: its manifest, summary and figures, and the metrics read by
        ``to_pandas()`` and ``to_xarray()``.

    Raises:
        tabjax.errors.ResultsError: one line for a missing, unfinished or corrupt directory.
    """
    path = Path(name_or_path)
    if path.suffix == ".parquet" and path.is_file():
        return _load_parquet_file(path)
    if not path.is_dir():
        candidate = Path(results_dir or RESULTS_DIR) / str(name_or_path)
        if not candidate.is_dir():
            raise ResultsError(f"no sweep results at {str(name_or_path)!r} (neither a directory nor {candidate})")
        path = candidate
    found = [path / f for f in METRICS_FILES.values() if (path / f).is_file()]
    if not found:
        if (path / files.STATE_DIR).is_dir():
            raise ResultsError(f"{path}: an interrupted run (its chunks are in {path / files.STATE_DIR}); rerun the same "
                               f"`tabjax sweep` command with --out {path} to finish it")
        raise ResultsError(f"{path}: no metrics.csv or metrics.parquet (not a sweep output)")
    manifest = _read_json(path / "manifest.json", "the run did not finish writing")
    summary = _read_json(path / "summary.json", "the run did not finish writing")
    preferred = [p for p in found if p.name == METRICS_FILES.get(manifest.get("format", "csv"), "metrics.csv")]
    return SweepResults(path, (preferred or found)[0], manifest, summary)


def _load_parquet_file(path: Path) -> SweepResults:
    pq = need("pyarrow.parquet", "reading metrics.parquet")
    try:
        meta = pq.read_schema(path).metadata or {}
    except (OSError, ValueError) as exc:
        raise ResultsError(f"{path}: not a readable Parquet file ({str(exc).splitlines()[0]})") from None
    if MANIFEST_KEY not in meta:
        raise ResultsError(f"{path}: no tabjax manifest in its metadata (not written by tabjax sweep)")
    manifest = json.loads(meta[MANIFEST_KEY])
    summary_path = path.parent / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else None
    return SweepResults(path.parent, path, manifest, summary)
