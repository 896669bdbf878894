"""``python -m tabjax.bench`` (the same as ``tabjax bench``): see :mod:`tabjax.bench`."""
import sys

from tabjax.cli import run_command

sys.exit(run_command("bench", sys.argv[1:]))
