"""The bench: tabjax's batch runner timed against a NumPy loop of the same step.
``python -m tabjax.bench`` (``tabjax bench``) runs it; its modules are private."""
from tabjax.bench._run import main, run

__all__ = ["main", "run"]
