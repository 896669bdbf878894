"""``python -m tabjax.worst`` (the same as ``tabjax worst``): see :mod:`tabjax.studies.worst`."""
import sys

if __name__ == "__main__":
    from tabjax.cli import run_command

    sys.exit(run_command("worst", sys.argv[1:]))
