"""Output files, written so that a reader never sees half of one: atomic writes (a temporary
file in the same directory, fsynced, then renamed), staged output directories (every file of a
run moved into place only on success), and one JSON encoding of floats for every report.

JSON has no infinities or NaN: every report writes +-inf as the strings ``"inf"`` / ``"-inf"``
(a margin that never failed, a settling time never reached) and NaN as ``null`` (a metric that
does not apply).
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from tabjax.errors import OutputError

STATE_DIR = ".chunks"   # a sweep run's chunks and state, inside its output directory (tabjax.studies._run_state)


def jsonable(obj):
    """``obj`` with NumPy scalars and arrays as Python values, +-inf as "inf"/"-inf", NaN as None,
    and dict keys that start with "_" (private working values) left out."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items() if not str(k).startswith("_")}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        if math.isnan(v):
            return None
        return v if math.isfinite(v) else ("inf" if v > 0 else "-inf")
    return obj


def _atomic(path: Path, write, mode: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600 files
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_text(path: Path, text: str) -> None:
    """Write text atomically."""
    _atomic(path, lambda handle: handle.write(text), "w")


def write_bytes(path: Path, data: bytes) -> None:
    """Write bytes atomically."""
    _atomic(path, lambda handle: handle.write(data), "wb")


def write_json(path: Path, obj) -> None:
    """Write ``jsonable(obj)`` as indented JSON, atomically."""
    write_text(path, json.dumps(jsonable(obj), indent=2, sort_keys=False, allow_nan=False) + "\n")


def write_npz(path: Path, arrays: dict) -> None:
    """Write arrays as an .npz file, atomically."""
    _atomic(path, lambda handle: np.savez(handle, **arrays), "wb")


def check_writable(out_dir: Path) -> None:
    """OutputError unless out_dir exists as a writable directory or can be created: the nearest
    existing ancestor must be a directory in which a file can be created (tried, then removed)."""
    probe = Path(out_dir)
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise OutputError(f"--out: {probe} exists and is not a directory")
    try:  # a real write: os.access says yes to root on read-only file systems and in /proc
        fd, tmp = tempfile.mkstemp(prefix=".tabjax-probe-", dir=probe)
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise OutputError(f"--out: {out_dir}: cannot write in {probe} ({exc.strerror or exc})") from None


@contextlib.contextmanager
def staged_output(out_dir: Path):
    """Yield a staging directory; on success move every file in it into out_dir (each by an
    atomic rename), on failure delete it and leave out_dir untouched."""
    out_dir = Path(out_dir)
    check_writable(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".staging-", dir=out_dir))
    try:
        try:
            yield stage
        except OSError as exc:  # name the file the user asked for, not its staging copy
            if exc.filename and str(exc.filename).startswith(str(stage)):
                exc.filename = str(out_dir / Path(exc.filename).relative_to(stage))
            raise
        for path in sorted(stage.rglob("*")):
            if path.is_file():
                target = out_dir / path.relative_to(stage)
                target.parent.mkdir(parents=True, exist_ok=True)
                os.replace(path, target)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
