import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))

import tabjax  # noqa: E402,F401  (enables float64 before any test builds arrays)


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: long-running test (runs in CI; deselect with -m 'not slow')")


@pytest.fixture(scope="session")
def paper_results():
    """The paper experiments at their converged settings: (metrics, settings, trajectories)."""
    from tabjax import paper

    return paper.run_all(progress=False)
