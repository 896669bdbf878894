"""``python -m tabjax.identify`` (the same as ``tabjax identify``): see :mod:`tabjax.studies.identify`."""
import sys

if __name__ == "__main__":
    from tabjax.cli import run_command

    sys.exit(run_command("identify", sys.argv[1:]))
