"""``python -m tabjax <command>``: the same as the console script ``tabjax``."""
import sys

from tabjax.cli import main

sys.exit(main())
