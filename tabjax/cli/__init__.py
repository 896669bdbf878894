"""The command line: ``tabjax <command>`` and ``python -m tabjax.<command>`` (the same flags):
the table of commands, the process configured before a command runs, and the console script.
The arguments every command shares and the wrapper that turns errors into exit statuses are in
:mod:`tabjax.cli._flags`, re-exported here (a study's main reads them as ``cli.add_definition``).

A command configures the process before JAX starts: the CPU's XLA options
(:func:`tabjax.sim._runtime.configure_cpu`) and JAX's 64-bit mode, in which the studies compute
their float64 references. Importing tabjax does neither.
"""
from __future__ import annotations

import importlib
import sys

from tabjax.cli._flags import (  # noqa: F401  (re-exported: the flags every command shares)
    Terminated, add_common, add_definition, add_progress, check_definition_args, main_wrapper, prog, quick_from_env,
)
from tabjax.errors import DefinitionError, OutputError, UsageError  # noqa: F401  (re-exported)

__all__ = [
    "COMMANDS", "configure_process", "run_command", "usage", "main", "Terminated", "add_common", "add_definition",
    "add_progress", "check_definition_args", "main_wrapper", "prog", "quick_from_env", "DefinitionError",
    "OutputError", "UsageError",
]

COMMANDS = {
    "sweep": ("tabjax.studies.sweep", "thousands of rollouts of a named sweep, with statistics (the main job)"),
    "paper": ("tabjax.studies.paper", "the paper's section 5: five experiments, Figures 4-8, the claims"),
    "tune": ("tabjax.studies.tune", "refine a controller's gains by gradient through the loop"),
    "worst": ("tabjax.studies.worst", "worst case over an uncertainty set, and sensitivities"),
    "margins": ("tabjax.studies.margins", "empirical stability margins, checked against a baseline"),
    "compare": ("tabjax.studies.compare", "every controller tuned alike, compared on held-out draws"),
    "identify": ("tabjax.studies.identify", "the model that explains a robot's log, with its uncertainty"),
    "rare": ("tabjax.studies.rare", "failure probabilities too small for Monte Carlo (subset simulation, CE-IS)"),
    "bench": ("tabjax.bench", "throughput against a NumPy loop of the same step"),
}


def configure_process() -> None:
    """What every command does before JAX starts: the CPU's XLA options and 64-bit mode."""
    from tabjax.sim import _runtime as runtime

    runtime.configure_cpu()
    import jax

    jax.config.update("jax_enable_x64", True)


def run_command(command: str, argv=None) -> int:
    """Configure the process, then run ``command``'s main with ``argv``; returns the exit status."""
    configure_process()
    module = importlib.import_module(COMMANDS[command][0])
    return main_wrapper(module.main, argv)


def usage() -> str:
    """The console script's help: one line per command."""
    width = max(map(len, COMMANDS))
    lines = ["usage: tabjax <command> [options]   (the same as python -m tabjax.<command>)", "", "commands:"]
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    lines += ["", "tabjax <command> --help shows a command's options."]
    return "\n".join(lines)


def main(argv=None) -> int:
    """The console script ``tabjax``: ``tabjax <command> [options]``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0
    if argv[0] == "--list":
        print("\n".join(COMMANDS))
        return 0
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        print(f"tabjax: error: unknown command {command!r}; commands: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    return run_command(command, rest)
