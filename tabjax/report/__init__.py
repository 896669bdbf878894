"""Reports: atomic output files, statistics, the paper's claims, loading results, figures."""
