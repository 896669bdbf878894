"""A robot's log for ``tabjax identify``: CSV or Parquet, checked row by row.

Columns: ``t_s`` [s], ``command_N`` (the controller's command, [N]) and the measured tip angle,
``angle_deg`` or ``angle_rad``; ``rate_deg_s`` and ``drive_force_N`` are optional (read, kept in
the record, not fitted). Any other column is refused, naming it: a unit the name does not give
is a unit tabjax cannot check. The sampling period is the control period, the median step of
``t_s``; time must increase strictly, every step must be within 1 % of the period, and a step
of more than 1.5 periods is a gap. Every value must be finite. Each problem is one line naming
the file and the row (1-based, after the header) or the column, raised as a DefinitionError.
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
from pathlib import Path

import numpy as np

from tabjax.errors import DefinitionError
from tabjax._util.units import RAD_TO_DEG

REQUIRED = ("t_s", "command_N")
ANGLES = {"angle_deg": 1.0, "angle_rad": RAD_TO_DEG}
OPTIONAL = ("rate_deg_s", "drive_force_N")
TOLERANCE = 0.01


@dataclasses.dataclass(frozen=True)
class Log:
    """t_s, command_N, angle_deg (n,) and the optional columns; period_s, the file and its hash."""

    path: str
    t_s: np.ndarray
    command_N: np.ndarray
    angle_deg: np.ndarray
    extra: dict
    period_s: float
    sha256: str

    @property
    def rows(self) -> int:
        return len(self.t_s)

    def head(self, duration_s: float) -> "Log":
        """The log's first ``duration_s`` seconds (all of it if shorter); the file's hash stays."""
        rows = min(self.rows, max(1, int(round(duration_s / self.period_s))))
        return dataclasses.replace(self, t_s=self.t_s[:rows], command_N=self.command_N[:rows],
                                   angle_deg=self.angle_deg[:rows],
                                   extra={k: np.asarray(v)[:rows] for k, v in self.extra.items()})

    def record(self) -> dict:
        """What identified.json says about the log."""
        return {"path": self.path, "sha256": self.sha256, "rows": self.rows, "period_s": self.period_s,
                "duration_s": float(self.t_s[-1] - self.t_s[0] + self.period_s),
                "columns": ["t_s", "command_N", "angle_deg", *self.extra]}


def _read_columns(path: Path) -> dict:
    name = str(path)
    if path.suffix.lower() in (".parquet", ".pq"):
        try:
            import pyarrow.parquet as pq
        except ImportError:
            raise DefinitionError(f"{name}: reading Parquet needs pyarrow (the 'analysis' extra)") from None
        try:
            table = pq.read_table(path)
        except Exception as exc:  # noqa: BLE001 - any unreadable file is one line
            raise DefinitionError(f"{name}: not a readable Parquet file: {str(exc).splitlines()[0]}") from None
        return {c: np.asarray(table.column(c).to_numpy(), dtype=object) for c in table.column_names}
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise DefinitionError(f"{name}: not a CSV text file") from None
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if not lines:
        raise DefinitionError(f"{name}: empty")
    header = [h.strip() for h in lines[0].split(",")]
    cells = [ln.split(",") for ln in lines[1:]]
    for i, row in enumerate(cells):
        if len(row) != len(header):
            raise DefinitionError(f"{name}: row {i + 1}: {len(row)} values for {len(header)} columns")
    return {h: np.asarray([row[j].strip() for row in cells], dtype=object) for j, h in enumerate(header)}


def _numbers(name: str, column: str, values: np.ndarray) -> np.ndarray:
    out = np.empty(len(values))
    for i, v in enumerate(values):
        try:
            out[i] = float(v)
        except (TypeError, ValueError):
            raise DefinitionError(f"{name}: row {i + 1}, column {column}: not a number: {str(v)[:40]!r}") from None
        if not math.isfinite(out[i]):
            raise DefinitionError(f"{name}: row {i + 1}, column {column}: {v} is not a finite number")
    return out


def read(path, min_rows: int = 0, columns: dict | None = None) -> Log:
    """The checked log at ``path`` (module docstring); ``min_rows``: the fewest rows it may have;
    ``columns``: {tabjax's name: the file's name} for a file that names its columns otherwise."""
    path = Path(path)
    name = str(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise DefinitionError(f"{name}: cannot read: {exc.strerror or exc}") from None
    renames = dict(columns or {})
    columns = _read_columns(path)
    for ours, theirs in renames.items():
        if theirs not in columns:
            raise DefinitionError(f"{name}: column {theirs!r} (log.columns.{ours}): not in the file")
        columns[ours] = columns.pop(theirs)
    known = set(REQUIRED) | set(ANGLES) | set(OPTIONAL)
    for column in columns:
        if column not in known:
            raise DefinitionError(f"{name}: column {column!r}: unknown column or unit; the columns are t_s, "
                                  f"command_N, angle_deg or angle_rad, and optionally {', '.join(OPTIONAL)}")
    for column in REQUIRED:
        if column not in columns:
            raise DefinitionError(f"{name}: column {column!r}: missing")
    angles = [c for c in ANGLES if c in columns]
    if len(angles) != 1:
        raise DefinitionError(f"{name}: column angle_deg or angle_rad: give exactly one, got {angles or 'none'}")
    values = {c: _numbers(name, c, v) for c, v in columns.items()}
    t = values["t_s"]
    if len(t) < 3:
        raise DefinitionError(f"{name}: {len(t)} rows; a log needs at least 3")
    steps = np.diff(t)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        raise DefinitionError(f"{name}: row {bad[0] + 2}, column t_s: time does not increase strictly "
                              f"({t[bad[0]]:.9g} s then {t[bad[0] + 1]:.9g} s)")
    period = float(np.median(steps))
    gaps = np.flatnonzero(steps > 1.5 * period)
    if gaps.size:
        raise DefinitionError(f"{name}: row {gaps[0] + 2}, column t_s: a gap of {steps[gaps[0]]:.6g} s after "
                              f"{t[gaps[0]]:.9g} s (the sampling period is {period:.6g} s)")
    uneven = np.flatnonzero(np.abs(steps - period) > TOLERANCE * period)
    if uneven.size:
        i = uneven[0]
        raise DefinitionError(f"{name}: row {i + 2}, column t_s: step {steps[i]:.6g} s differs from the sampling "
                              f"period {period:.6g} s by more than {TOLERANCE:.0%} (non-uniform sampling)")
    if len(t) < min_rows:
        raise DefinitionError(f"{name}: {len(t)} rows; fitting needs at least {min_rows} (10 per unknown)")
    angle = values[angles[0]] * ANGLES[angles[0]]
    extra = {c: values[c] for c in OPTIONAL if c in values}
    return Log(name, t, values["command_N"], angle, extra, period, hashlib.sha256(raw).hexdigest())
