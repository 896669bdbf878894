"""Reports: atomic output files, statistics, the paper's claims, loading results, figures.

The public modules are ``results`` (a sweep's results as pandas and xarray), ``figures``,
``claims`` and ``stats``; the rest (files, progress, every study's ``report.md``) is private.
They are not imported here: ``from tabjax.report import figures`` imports matplotlib only then."""
__all__ = ["claims", "figures", "results", "stats"]
