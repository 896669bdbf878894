"""``python -m tabjax.sweep`` (the same as ``tabjax sweep``): see :mod:`tabjax.studies.sweep`."""
import sys

if __name__ == "__main__":
    from tabjax.cli import run_command

    sys.exit(run_command("sweep", sys.argv[1:]))
