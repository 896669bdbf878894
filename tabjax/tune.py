"""``python -m tabjax.tune`` (the same as ``tabjax tune``): see :mod:`tabjax.studies.tune`."""
import sys

if __name__ == "__main__":
    from tabjax.cli import run_command

    sys.exit(run_command("tune", sys.argv[1:]))
