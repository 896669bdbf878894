"""The bench: tabjax's batch runner timed against a NumPy loop of the same step (``run``,
``numpy_loop``). ``python -m tabjax.bench`` runs it."""
