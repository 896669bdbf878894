"""``python -m tabjax.paper`` (the same as ``tabjax paper``): see :mod:`tabjax.studies.paper`."""
import sys

if __name__ == "__main__":
    from tabjax.cli import run_command

    sys.exit(run_command("paper", sys.argv[1:]))
