"""Definition files (TOML): one schema for ``[base]``, settings, axes and samplers, and one
thin reader per file kind, all private modules (``_schema.py``, ``_sweep.py``, ...). Each
study's module re-exports its kind's ``resolve`` (``tabjax.studies.sweep.resolve``); what a
user needs beside it is re-exported here."""
from tabjax.definitions._reading import DEFINITIONS_DIR, KIND_PREFIXES, listing, locate, parse_set, shipped

__all__ = ["DEFINITIONS_DIR", "KIND_PREFIXES", "listing", "locate", "parse_set", "shipped"]
