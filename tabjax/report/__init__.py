"""Reports: statistics, the paper's claims, loading results, figures, every study's report.md.

The public modules are ``results`` (a sweep's results as pandas and xarray), ``figures``,
``claims`` and ``stats``; the rest (a sweep's tables, every study's ``report.md``, the bench's
summary) is private. They are not imported here: ``from tabjax.report import figures`` imports
matplotlib only then."""
__all__ = ["claims", "figures", "results", "stats"]
