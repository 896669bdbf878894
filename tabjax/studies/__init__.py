"""The studies, one public module per command (its ``main`` and its Python API: ``run``,
``resolve``, ...): ``sweep``, ``paper``, ``tune``, ``worst``, ``margins``, ``compare``,
``identify``, ``rare``. Their helpers are private modules (``_chunks.py``, ``_tune_evolve.py``,
...). Not imported here: a command imports its own study only."""
__all__ = ["sweep", "paper", "tune", "worst", "margins", "compare", "identify", "rare"]
