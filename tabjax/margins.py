"""``python -m tabjax.margins`` (the same as ``tabjax margins``): see :mod:`tabjax.studies.margins`."""
import sys

if __name__ == "__main__":
    from tabjax.cli import run_command

    sys.exit(run_command("margins", sys.argv[1:]))
