"""Shared command-line plumbing: --quick (or TABJAX_QUICK=1), --out, one-line errors with exit 2,
progress lines, and atomic output (files are staged, then moved into place only on success)."""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path


class UsageError(ValueError):
    """Bad input from the command line or a definition file: reported as one line, exit 2."""


def quick_from_env() -> bool:
    """True when TABJAX_QUICK is set to a true value (1, true, yes)."""
    return os.environ.get("TABJAX_QUICK", "").strip().lower() in ("1", "true", "yes", "on")


def add_common(parser: argparse.ArgumentParser, default_out: str) -> None:
    """--out DIR and --quick."""
    parser.add_argument("--out", default=None, metavar="DIR", help=f"output directory (default: {default_out})")
    parser.add_argument("--quick", action="store_true",
                        help="a small run of the same code (also set by TABJAX_QUICK=1)")


def add_definition(parser: argparse.ArgumentParser, kind: str, default_out: str, seed_help: str) -> None:
    """The arguments of a CLI that runs a named definition file: NAME (shipped or a TOML path),
    --out, --quick, --list, --seed S and --set KEY=VALUE."""
    parser.add_argument("name", nargs="?", help=f"a shipped {kind} (see --list) or a TOML file")
    add_common(parser, default_out)
    parser.add_argument("--list", action="store_true", help=f"list the shipped {kind}s and exit")
    parser.add_argument("--seed", type=int, default=None, metavar="S", help=seed_help)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a key of the file")


def check_definition_args(args, kind: str) -> None:
    """UsageError for a missing NAME or a negative --seed (after --list has been handled)."""
    if not args.name:
        raise UsageError(f"NAME: missing; give a shipped {kind} (see --list) or a TOML file")
    if args.seed is not None and args.seed < 0:
        raise UsageError(f"--seed: must be an integer >= 0, got {args.seed}")


def main_wrapper(run, argv=None) -> int:
    """Run ``run(argv)``; a UsageError becomes one line on stderr and exit status 2."""
    try:
        run(argv)
    except UsageError as exc:
        prog = Path(sys.argv[0]).stem if sys.argv and sys.argv[0] else "tabjax"
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0


def check_writable(out_dir: Path) -> None:
    """UsageError unless out_dir exists as a writable directory or can be created (nothing is
    created here: the nearest existing ancestor must be a writable directory)."""
    probe = out_dir
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise UsageError(f"--out: {probe} exists and is not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise UsageError(f"--out: {probe} is not writable")


@contextlib.contextmanager
def staged_output(out_dir: Path):
    """Yield a staging directory; on success move every file in it into out_dir (each by an
    atomic rename), on failure delete it and leave out_dir untouched."""
    check_writable(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".staging-", dir=out_dir))
    try:
        yield stage
        for path in sorted(stage.rglob("*")):
            if path.is_file():
                target = out_dir / path.relative_to(stage)
                target.parent.mkdir(parents=True, exist_ok=True)
                os.replace(path, target)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def write_json(path: Path, obj) -> None:
    """Write JSON atomically (temporary file in the same directory, then rename)."""
    write_text(path, json.dumps(obj, indent=2, sort_keys=False, allow_nan=False) + "\n")


def write_text(path: Path, text: str) -> None:
    """Write text atomically (temporary file in the same directory, then rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w") as handle:
        handle.write(text)
    os.chmod(tmp, 0o644)  # mkstemp makes 0600 files
    os.replace(tmp, path)


class Progress:
    """Progress lines on stderr: ``[i/n] label  (elapsed s)``."""

    def __init__(self, total: int, label: str = ""):
        self.total, self.label, self.done, self.start = total, label, 0, time.perf_counter()

    def step(self, text: str = "") -> None:
        """Count one unit of work and print a line."""
        self.done += 1
        elapsed = time.perf_counter() - self.start
        print(f"[{self.done}/{self.total}] {self.label}{text}  ({elapsed:.1f} s)", file=sys.stderr, flush=True)
