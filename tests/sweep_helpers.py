"""Small sweep definitions and runners shared by the sweep tests."""
import os
import subprocess
import sys
from pathlib import Path

import definition_files
from cli_helpers import ROOT, run_command

TINY = {
    "description": "tiny test sweep", "controllers": ["afsmc", "pid"], "seed": 3,
    "base": {"experiment": "tracking_step", "final_time_s": 0.4, "dtype": "float32",
             "settings": {"afsmc": {"control_period_s": 2e-5, "plant_step_s": 2e-5}}},
    "axis": [{"leaf": "friction.amplitude", "linspace": [0.0, 3.0, 4]},
             {"leaf": "friction.frequency_rad_s", "logspace": [0.5, 50.0, 6]}],
}


def write(tmp_path, definition=TINY, name="tiny.toml"):
    """A definition (a dict, or TOML text) written as ``tmp_path/name``."""
    return definition_files.write(tmp_path, definition, name)


def run_cli(*args, env=None, timeout=600, process=False):
    """``tabjax sweep *args``: in this process (:func:`cli_helpers.run_command`), or with
    ``process=True`` as ``python -m tabjax.sweep`` in a process of its own."""
    if not process:
        return run_command("sweep", *args, env=env)
    return subprocess.run([sys.executable, "-m", "tabjax.sweep", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, env={**os.environ, **(env or {})}, timeout=timeout)


def files(directory):
    """name -> bytes of the deterministic outputs (the manifest holds timings)."""
    d = Path(directory)
    return {p.name: p.read_bytes() for p in sorted(d.iterdir()) if p.is_file() and p.name != "manifest.json"}
