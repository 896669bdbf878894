"""How a command that runs a named definition file starts (``tabjax tune``, ``worst``, ``rare``,
``compare``): its parser, ``--list``, the checks of NAME and ``--seed``, and the output directory
checked writable before anything runs."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, NamedTuple, Optional

from tabjax import cli
from tabjax.definitions import _reading as reading
from tabjax._util import files


class Start(NamedTuple):
    """What a started command reads: its parsed ``args``, ``quick`` (the flag or TABJAX_QUICK=1)
    and the ``--set`` overrides, parsed."""

    args: Any
    quick: bool
    overrides: list


def parser(command: str, kind: str, default_out: str, seed_help: str, description: str) -> argparse.ArgumentParser:
    """The command's parser with NAME, --out, --quick, --list, --seed and --set; add the
    command's own arguments to it before :func:`start`."""
    built = argparse.ArgumentParser(prog=cli.prog(command), description=description)
    cli.add_definition(built, kind, default_out, seed_help)
    return built


def start(built: argparse.ArgumentParser, argv, command: str, kind: str,
          default_name: Optional[str] = None) -> Optional[Start]:
    """Parse ``argv`` (with --progress added last); None once ``--list`` has printed the shipped
    definitions of ``command``; a UsageError for a missing NAME or a negative --seed."""
    cli.add_progress(built)
    args = built.parse_args(argv)
    if args.list:
        print(reading.listing(command))
        return None
    if default_name and not args.name:
        args.name = default_name
    cli.check_definition_args(args, kind)
    return Start(args, args.quick or cli.quick_from_env(), reading.parse_set(args.set))


def output_directory(out: Optional[str], default: Path) -> Path:
    """``--out`` or the default, checked writable (an OSError, one line, before anything runs)."""
    path = Path(out or default)
    files.check_writable(path)
    return path
