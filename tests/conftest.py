import json
import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, os.path.dirname(__file__))

# TABJAX_SUITE_PROFILE=DIR: where the time goes, per test and per compilation (tests/suite_profile.py)
pytest_plugins = ["suite_profile"] if os.environ.get("TABJAX_SUITE_PROFILE") else []

import tempfile  # noqa: E402

# one persistent compilation cache for the suite's processes (both xdist workers and the command
# subprocesses the tests start, which inherit the environment): the tests compile the same
# programs many times, and a cached program is the same executable, so results do not change
CACHE = os.path.join(tempfile.gettempdir(), f"tabjax-test-jax-cache-{os.getuid()}")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", CACHE)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

from tabjax.cli import configure_process  # noqa: E402

# the tests run in the process the commands run in: the CPU's XLA options and 64-bit mode, set
# before any test builds an array (importing tabjax sets neither)
configure_process()


def _file_times(key: str = "wall_s") -> dict:
    """Each test file's time [s] in the latest dated record of the suite (results/suite/): all its
    tests (``wall_s``) or those not marked slow (``not_slow_s``, where the record has it)."""
    records = sorted((Path(__file__).resolve().parents[1] / "results" / "suite").glob("*.json"))
    rows = json.loads(records[-1].read_text())["by_file"] if records else {}
    return {name: row.get(key, row["wall_s"]) for name, row in rows.items()}


def pytest_collection_modifyitems(session, config, items):
    """The longest files first, by the latest record (for ``-m "not slow"``, by the time of their
    fast tests): the two workers take files in this order (--dist loadfile), so they finish
    together instead of one waiting on a long file started last. A file's tests keep their order;
    a file not in the record runs after those that are."""
    fast_only = (config.getoption("markexpr", "") or "").strip() == "not slow"
    times = _file_times("not_slow_s" if fast_only else "wall_s")
    items.sort(key=lambda item: -times.get(item.nodeid.split("::")[0], 0.0))


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: long-running test (runs in CI; deselect with -m 'not slow')")


@pytest.fixture(scope="session")
def paper_results():
    """The paper experiments at their converged settings: (metrics, settings, trajectories)."""
    from tabjax.studies import paper

    return paper.run_all(progress=False)
