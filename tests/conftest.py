import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))

from tabjax.cli import configure_process  # noqa: E402

# the tests run in the process the commands run in: the CPU's XLA options and 64-bit mode, set
# before any test builds an array (importing tabjax sets neither)
configure_process()


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: long-running test (runs in CI; deselect with -m 'not slow')")


@pytest.fixture(scope="session")
def paper_results():
    """The paper experiments at their converged settings: (metrics, settings, trajectories)."""
    from tabjax.studies import paper

    return paper.run_all(progress=False)
