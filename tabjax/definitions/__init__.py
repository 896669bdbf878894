"""Definition files (TOML): one schema for ``[base]``, settings, axes and samplers
(:mod:`tabjax.definitions.schema`), and one thin module per file kind."""
