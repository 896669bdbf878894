"""The studies, one module per command: sweep, paper, tune, worst, margins."""
