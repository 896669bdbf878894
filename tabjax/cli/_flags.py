"""The arguments every command shares (--out, --quick or TABJAX_QUICK=1, --list, --seed, --set,
--progress) and how a command's main runs: one-line errors with exit status 2, SIGINT and SIGTERM
stopping it after its ``finally`` blocks ran."""
from __future__ import annotations

import argparse
import os
import signal
import sys
import threading

from tabjax.errors import UsageError


def quick_from_env() -> bool:
    """True when TABJAX_QUICK is set to a true value (1, true, yes)."""
    return os.environ.get("TABJAX_QUICK", "").strip().lower() in ("1", "true", "yes", "on")


def add_common(parser: argparse.ArgumentParser, default_out: str) -> None:
    """--out DIR and --quick."""
    parser.add_argument("--out", default=None, metavar="DIR", help=f"output directory (default: {default_out})")
    parser.add_argument("--quick", action="store_true",
                        help="a small run of the same code (also set by TABJAX_QUICK=1)")


def add_definition(parser: argparse.ArgumentParser, kind: str, default_out: str, seed_help: str) -> None:
    """The arguments of a command that runs a named definition file: NAME (shipped or a TOML
    path), --out, --quick, --list, --seed S and --set KEY=VALUE."""
    parser.add_argument("name", nargs="?", help=f"a shipped {kind} (see --list) or a TOML file")
    add_common(parser, default_out)
    parser.add_argument("--list", action="store_true", help=f"list the shipped {kind}s and exit")
    parser.add_argument("--seed", type=int, default=None, metavar="S", help=seed_help)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a key of the file")


def add_progress(parser: argparse.ArgumentParser) -> None:
    """--progress / --no-progress: draw the progress bars (tabjax._util.progress) or not; by
    default (None) TABJAX_PROGRESS=1/0 decides, else whether stderr is a terminal."""
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                        help="show progress bars (rollouts done, rate, ETA) on stderr; default: when stderr is a "
                             "terminal (or TABJAX_PROGRESS=1/0)")


def check_definition_args(args, kind: str) -> None:
    """UsageError for a missing NAME or a negative --seed (after --list has been handled)."""
    if not args.name:
        raise UsageError(f"NAME: missing; give a shipped {kind} (see --list) or a TOML file")
    if args.seed is not None and args.seed < 0:
        raise UsageError(f"--seed: must be an integer >= 0, got {args.seed}")


def prog(command: str) -> str:
    """The program name a command's usage line shows."""
    return f"tabjax {command}"


class Terminated(BaseException):
    """SIGTERM, raised in the main thread so that every ``finally`` runs (locks, staging)."""


def _terminate(signum, frame):
    raise Terminated()


def main_wrapper(run, argv=None) -> int:
    """Run ``run(argv)``: a UsageError, or an OS error on a file (a path that cannot be created,
    a read-only file system, permission denied, disk full), becomes one line on stderr and exit
    status 2; SIGINT and SIGTERM stop it with 130 and 143, after the ``finally`` blocks ran
    (resumable state stays, partial outputs do not)."""
    previous = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    in_main = threading.current_thread() is threading.main_thread()
    if in_main:
        signal.signal(signal.SIGTERM, _terminate)
        # explicitly: a process started in the background inherits SIGINT ignored, and would
        # otherwise run on through `kill -INT`
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        run(argv)
    except UsageError as exc:
        print(f"tabjax: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"tabjax: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("tabjax: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130
    except Terminated:
        print("tabjax: terminated; rerun the same command to resume", file=sys.stderr)
        return 143
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, previous[0])
            if previous[1] is not None:  # (None: a handler not installed from Python)
                signal.signal(signal.SIGINT, previous[1])
    return 0
