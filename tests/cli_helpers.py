"""The commands run in the test's own process: ``tabjax.cli.run_command`` (what ``python -m
tabjax.<command>`` and ``tabjax <command>`` call after starting Python), with stdout and stderr
captured and the environment and working directory set for the call.

A command run this way starts no interpreter and imports nothing again, and it reuses the
programs this process compiled before; the tests of what needs a process of its own (signals,
``kill -9``, a fresh interpreter's flags, the entry points themselves) start one instead.
"""
import contextlib
import io
import os
import subprocess
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def _environment(env, cwd):
    saved_env, saved_cwd = dict(os.environ), os.getcwd()
    os.environ.update({k: str(v) for k, v in (env or {}).items()})
    os.chdir(cwd)
    try:
        yield
    finally:
        os.chdir(saved_cwd)
        os.environ.clear()
        os.environ.update(saved_env)


def run_console_script(*args, env=None, cwd=ROOT):
    """``tabjax *args`` in this process: ``tabjax.cli.main``, the console script's function, as
    a CompletedProcess (see :func:`run_command`)."""
    from tabjax import cli

    return _captured(["tabjax"], cli.main, args, env, cwd)


def run_command(command, *args, env=None, cwd=ROOT):
    """``tabjax <command> *args`` in this process: a CompletedProcess with its exit status and
    captured output. An exception the command lets out becomes exit status 1 with its traceback
    on stderr, as Python would print it."""
    from tabjax import cli

    return _captured(["tabjax", command], lambda argv: cli.run_command(command, argv), args, env, cwd)


def _captured(name, call, args, env, cwd):
    argv = [str(a) for a in args]
    out, err = io.StringIO(), io.StringIO()
    with _environment(env, cwd), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = call(argv)
        except SystemExit as exc:  # argparse: --help (0) and usage errors (2)
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        except Exception:  # noqa: BLE001 - what an uncaught exception does to the process
            traceback.print_exc(file=err)
            code = 1
    return subprocess.CompletedProcess([*name, *argv], code, out.getvalue(), err.getvalue())
