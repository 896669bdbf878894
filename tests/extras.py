"""Optional extras in the tests: a check that needs one (diffrax, Dask, pandas, xarray, pyarrow)
is skipped where it is not installed, and fails under ``CI=true``, where the test extra
(``pip install -e ".[test,docs]"``) installs every one of them, so that a missing extra is
seen instead of turning the checks that need it into silent skips."""
from __future__ import annotations

import importlib
import os

import pytest


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() == "true"


def require(module: str, extra: str = "test"):
    """The module ``module`` (dotted), imported; where it is missing, the calling test (or the
    importing test file) is skipped, or under ``CI=true`` fails, naming the module and the extra."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        message = f"{module} is not installed (the {extra!r} extra): {exc}"
        if in_ci():
            pytest.fail(f"CI=true: {message}", pytrace=False)
        pytest.skip(message, allow_module_level=True)  # at a file's top too, as importorskip


def installed(module: str, extra: str = "test") -> bool:
    """Whether ``module`` imports, for a test that checks either case (with it, and the one-line
    refusal without it); under ``CI=true`` a missing module fails instead of answering False."""
    try:
        importlib.import_module(module)
        return True
    except ImportError as exc:
        if in_ci():
            pytest.fail(f"CI=true: {module} is not installed (the {extra!r} extra): {exc}", pytrace=False)
        return False
