"""Load a sweep's outputs for notebooks: ``tabjax.report.results.load("friction_grid")``."""
from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Optional

import numpy as np

from tabjax.sim.metrics import METRIC_NAMES

RESULTS_DIR = Path("results")


class SweepResults:
    """A sweep's metrics.csv (as columns), summary.json, manifest.json and figure paths.

    ``columns`` maps each CSV column to a numpy array: metrics as floats (NaN where a metric
    does not apply), coordinates as floats where numeric, strings otherwise.
    """

    def __init__(self, directory: Path):
        self.directory = Path(directory)
        self.summary = json.loads((self.directory / "summary.json").read_text())
        self.manifest = json.loads((self.directory / "manifest.json").read_text())
        with open(self.directory / "metrics.csv", newline="") as handle:
            rows = list(csv.reader(handle))
        header, body = rows[0], rows[1:]
        self.columns = {name: _column(name, [r[i] for r in body]) for i, name in enumerate(header)}
        self.figures = [self.directory / f for f in self.manifest.get("figures", [])]

    def __len__(self) -> int:
        return len(self.columns["index"])

    def __repr__(self) -> str:
        return (f"SweepResults({self.manifest.get('sweep')!r}: {len(self)} rollouts, "
                f"controllers {sorted(set(self.columns['controller']))}, columns {list(self.columns)})")

    @property
    def coordinates(self) -> list[str]:
        """The swept coordinate columns."""
        skip = {"index", "controller", "part", "status", *METRIC_NAMES}
        return [c for c in self.columns if c not in skip]

    def mask(self, **where) -> np.ndarray:
        """Boolean row mask: ``mask(controller="afsmc", status="ok")``; values compare equal
        (numbers within 1e-12 relative)."""
        m = np.ones(len(self), bool)
        for key, value in where.items():
            col = self.columns[_column_name(key, self.columns)]
            if col.dtype.kind == "f" and isinstance(value, (int, float)):
                m &= np.isclose(col, value, rtol=1e-12, atol=0)
            else:
                m &= col == value
        return m

    def select(self, **where) -> dict:
        """The columns restricted to the rows matching ``where`` (see :meth:`mask`)."""
        m = self.mask(**where)
        return {k: v[m] for k, v in self.columns.items()}

    def grid(self, metric: str, x: str, y: str, controller: str, **where):
        """(xs, ys, Z) with Z[i, j] the metric at (xs[j], ys[i]) for one controller; NaN where the
        rollout did not finish ok."""
        rows = self.select(controller=controller, **where)
        xs, ys = np.unique(rows[x]), np.unique(rows[y])
        z = np.full((len(ys), len(xs)), np.nan)
        ok = rows["status"] == "ok"
        for xv, yv, v, good in zip(rows[x], rows[y], rows[metric], ok):
            if good:
                z[np.searchsorted(ys, yv), np.searchsorted(xs, xv)] = v
        return xs, ys, z


def _column_name(key: str, columns: dict) -> str:
    if key in columns:
        return key
    dotted = key.replace("__", ".")
    if dotted in columns:
        return dotted
    raise KeyError(f"no column {key!r}; columns: {', '.join(columns)}")


def _column(name: str, values: list[str]) -> np.ndarray:
    if name in METRIC_NAMES:
        return np.array([float(v) if v != "" else np.nan for v in values])
    if name == "index":
        return np.array([int(v) for v in values])
    try:
        return np.array([float(v) for v in values])
    except ValueError:
        return np.array(values, dtype=object)


def load(name_or_dir: str | Path, results_dir: Optional[Path] = None) -> SweepResults:
    """The outputs of ``tabjax sweep NAME`` from results/NAME (or any directory)."""
    path = Path(name_or_dir)
    if not (path / "metrics.csv").exists():
        path = Path(results_dir or RESULTS_DIR) / str(name_or_dir)
    if not (path / "metrics.csv").exists():
        raise FileNotFoundError(f"no sweep results at {name_or_dir!r} (looked for metrics.csv in {path})")
    return SweepResults(path)
