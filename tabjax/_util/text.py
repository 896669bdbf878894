"""What a command prints as text: a line on stderr, and a message made one line."""
from __future__ import annotations

import sys


def say(line: str) -> None:
    """One line on stderr (what a command prints where no bar is drawn)."""
    print(line, file=sys.stderr, flush=True)


def one_line(text) -> str:
    """``text`` with every character that is not printable (line breaks, controls) escaped, so
    that a message that quotes the user's keys or values, or an exception's text, stays one line."""
    return "".join(ch if ch.isprintable() else ch.encode("unicode_escape").decode("ascii") for ch in str(text))
