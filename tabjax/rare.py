"""``python -m tabjax.rare`` (the same as ``tabjax rare``): see :mod:`tabjax.studies.rare`."""
import sys

if __name__ == "__main__":
    from tabjax.cli import run_command

    sys.exit(run_command("rare", sys.argv[1:]))
