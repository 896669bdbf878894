"""``python -m tabjax.compare`` (the same as ``tabjax compare``): see :mod:`tabjax.studies.compare`."""
import sys

if __name__ == "__main__":
    from tabjax.cli import run_command

    sys.exit(run_command("compare", sys.argv[1:]))
