"""The persisted state of a sweep run, in ``OUT/.chunks``: what lets a killed run resume to the
same files, and keeps two runs out of one directory.

- One run per output directory: ``OUT/.lock`` names the pid and host of the run that holds it.
  A second run is refused naming that pid; a lock whose process is gone is taken over.
- ``state.json``: the definition's digest and the chunk size, with a checksum of its content.
- One ``.npz`` file per finished chunk, carrying the SHA-256 of its arrays. A rerun verifies
  every chunk it reuses: a truncated or corrupted one is recomputed, and the run says so.
- Every file is written to a temporary name, fsynced, then renamed (tabjax._util.files); the
  temporary files and staging directories a killed run leaves are removed by the next run.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import socket
import time
import zipfile
from pathlib import Path
from typing import Optional

import numpy as np

from tabjax.errors import UsageError
from tabjax._util import files
from tabjax._util.text import say

STATE_DIR = files.STATE_DIR
STATE_FILE = "state.json"
LOCK_FILE = ".lock"
CHECKSUM_KEY = "sha256"


def arrays_digest(arrays: dict) -> str:
    """SHA-256 of named arrays: names, dtypes, shapes and bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def write_chunk(path: Path, arrays: dict) -> None:
    """One chunk's outputs, with their checksum, written atomically."""
    files.write_npz(path, {**arrays, CHECKSUM_KEY: np.asarray(arrays_digest(arrays))})


def read_chunk(path: Path, rows: int, keys=()) -> tuple[Optional[dict], str]:
    """(arrays, "") of a chunk file that is whole: readable, its checksum matching, every array
    ``rows`` long and the ``keys`` present; (None, why) otherwise."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        return None, f"unreadable ({type(exc).__name__})"
    stored = arrays.pop(CHECKSUM_KEY, None)
    if stored is None or str(stored) != arrays_digest(arrays):
        return None, "checksum mismatch"
    missing = [k for k in keys if k not in arrays]
    if missing:
        return None, f"missing {', '.join(missing)}"
    if any(np.shape(a)[:1] != (rows,) for a in arrays.values()):
        return None, f"not {rows} rows"
    return arrays, ""


def _state_checksum(content: dict) -> str:
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()


def write_state(path: Path, content: dict) -> None:
    """state.json with the checksum of its content."""
    files.write_json(path, {**content, "checksum": _state_checksum(content)})


def read_state(path: Path) -> Optional[dict]:
    """The content of a state.json that is whole (its checksum matching), else None."""
    try:
        stored = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(stored, dict):
        return None
    checksum = stored.pop("checksum", None)
    return stored if checksum == _state_checksum(stored) else None


def remove_temporaries(out_dir: Path) -> int:
    """Remove what a killed run leaves: staging directories in ``out_dir`` and temporary files
    (names starting with a dot) in its state directory. Returns how many were removed."""
    removed = 0
    for stage in Path(out_dir).glob(".staging-*"):
        shutil.rmtree(stage, ignore_errors=True)
        removed += 1
    for tmp in (Path(out_dir) / STATE_DIR).glob(".*"):
        with contextlib.suppress(OSError):
            tmp.unlink()
            removed += 1
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


@contextlib.contextmanager
def lock(out_dir: Path):
    """Hold ``out_dir/.lock`` for the duration: UsageError naming the pid if a live run on this
    host holds it; a lock whose process is gone (or unreadable) is taken over."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / LOCK_FILE
    mine = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time()}
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                holder = json.loads(path.read_text())
                pid, host = int(holder["pid"]), str(holder["host"])
            except (OSError, ValueError, KeyError, TypeError):
                pid, host = None, None
            if pid is not None and host == mine["host"] and _alive(pid):
                raise UsageError(f"--out {out_dir}: in use by the run of pid {pid} (its lock: {path})") from None
            if pid is not None and host != mine["host"]:
                raise UsageError(f"--out {out_dir}: in use by pid {pid} on host {host} (remove {path} if that run "
                                 "is gone)") from None
            say(f"{out_dir}: taking over the lock of pid {pid} (no such process)")
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            continue
        with os.fdopen(fd, "w") as handle:
            handle.write(json.dumps(mine))
        break
    else:  # pragma: no cover - another run took it between our unlink and create
        raise UsageError(f"--out {out_dir}: in use by another run (its lock: {path})")
    try:
        yield path
    finally:
        with contextlib.suppress(OSError, ValueError):
            if json.loads(path.read_text()).get("pid") == mine["pid"]:
                path.unlink()
