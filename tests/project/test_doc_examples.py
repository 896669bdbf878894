"""Every Python and shell block of README.md and docs/*.md runs as written, in order, or is marked
``<!-- skip: next "reason" -->`` with its reason; and each command's ``--help`` examples are
accepted by the command they belong to.

The blocks are found and run by Sybil's Markdown parsers (the Python blocks of one page share a
namespace, in order). A page runs in a temporary directory of its own, with the repository's
``results/`` linked in for the blocks that read committed results. A shell block of plain
``tabjax ...`` lines runs each line in this process, through the console script's function; any
other shell block (a heredoc writing a file, then a command) runs as one ``bash -e -o pipefail``
script there, with this checkout's tabjax first on the path. What a
block asserts (a sweep's outcome in the recipe, a command's exit status) is the check: a block
that raises or exits non-zero fails its page, naming the file and line."""
import contextlib
import io
import os
import re
import shlex
import subprocess
import sys
import unittest
from pathlib import Path

import jax
import pytest
from sybil import Sybil
from sybil.parsers.markdown import CodeBlockParser, PythonCodeBlockParser, SkipParser

from cli_helpers import run_console_script
from tabjax import _registry as registry

from cli_helpers import ROOT  # noqa: E402  (the repository, one definition)
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
RUN_LANGUAGES = {"python", "bash"}
# fences that are shown, not run: a file's contents (toml), an error's text, a tree of files
SHOWN_LANGUAGES = {"toml", "text", ""}
FENCE = re.compile(r"^(```|~~~)([^\n`]*)$", re.MULTILINE)
SHELL_TIMEOUT_S = 600


SHELL_SYNTAX = re.compile(r"[|&;<>$`\\]")


def _tabjax_lines(code: str):
    """The argument lists of a block made only of plain ``tabjax ...`` command lines (comments
    aside), or None where anything else is in it (a heredoc, a pipe, another program)."""
    lines = []
    for line in code.splitlines():
        words = shlex.split(line, comments=True)
        if not words:
            continue
        if words[0] != "tabjax" or SHELL_SYNTAX.search(line.split("#", 1)[0]):
            return None
        lines.append(words[1:])
    return lines


def _shell(example):
    """A block of plain ``tabjax`` lines runs each in this process (the console script's
    function, tests/cli_helpers.py: no interpreter to start, the programs compiled so far reused);
    any other block runs as one ``bash -e -o pipefail`` script."""
    where = f"{Path(example.path).name}:{example.line}"
    commands = _tabjax_lines(example.parsed)
    if commands is not None:
        for args in commands:
            proc = run_console_script(*args, env={"TABJAX_PROGRESS": "0"}, cwd=os.getcwd())
            assert proc.returncode == 0, (f"{where}: `tabjax {' '.join(args)}` exits {proc.returncode}\n"
                                          f"{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
        return
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "TABJAX_PROGRESS": "0"}
    proc = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", example.parsed], cwd=os.getcwd(), env=env,
                          capture_output=True, text=True, timeout=SHELL_TIMEOUT_S)
    if proc.returncode:
        raise AssertionError(f"{where}: the shell block exits {proc.returncode}\n"
                             f"{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")


SYBIL = Sybil(parsers=[PythonCodeBlockParser(), CodeBlockParser("bash", evaluator=_shell), SkipParser()])


def _snapshot(directory: Path) -> dict:
    return {str(p.relative_to(directory)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(directory.rglob("*")) if p.is_file()}


def _fences(text: str) -> list[tuple[int, str]]:
    """(line, language) of each fenced block's opening line."""
    opened, out = None, []
    for m in FENCE.finditer(text):
        if opened is None:
            opened = m.group(1)
            out.append((text[:m.start()].count("\n") + 1, m.group(2).strip()))
        elif m.group(1) == opened and not m.group(2).strip():
            opened = None
    return out


@pytest.mark.parametrize("page", PAGES, ids=[p.relative_to(ROOT).as_posix() for p in PAGES])
def test_every_block_is_run_or_shown(page):
    """Each fence is Python or bash (run by Sybil) or a shown kind; none is missed by the parsers
    (a ```sh or ```py block would be)."""
    fences = _fences(page.read_text(encoding="utf-8"))
    unknown = [f"{page.name}:{line}: ```{lang}" for line, lang in fences if lang not in RUN_LANGUAGES | SHOWN_LANGUAGES]
    assert not unknown, "blocks of a language nothing runs (use python or bash, or toml/text for shown files):\n" + "\n".join(unknown)
    run = [line for line, lang in fences if lang in RUN_LANGUAGES]
    found = [e.line for e in SYBIL.parse(page) if isinstance(e.parsed, str)]   # code, not skip directives
    assert len(found) == len(run), f"{page.name}: the page has run blocks at lines {run}, Sybil found {found}"


def _run_page(page, tmp_path, monkeypatch):
    work = tmp_path / "work"
    work.mkdir()
    (work / "results").symlink_to(ROOT / "results")   # committed results, for the blocks that load them
    monkeypatch.chdir(work)
    monkeypatch.setenv("TABJAX_PROGRESS", "0")
    before = _snapshot(ROOT / "results")
    # a page's components (the recipe's law, extending.md's examples) are registered by name in
    # this process: they are dropped after the page, with the programs compiled under their names,
    # so that another page or test file may use the same names
    saved = [(r, dict(r._registered), dict(r._origins)) for r in registry.REGISTRIES]
    ran, skipped = 0, []
    try:
        for example in SYBIL.parse(page):
            try:
                example.evaluate()
            except unittest.SkipTest as reason:
                skipped.append(f"line {example.line}: {reason}")
                continue
            ran += 1
    finally:
        if any(r._registered != registered for r, registered, _ in saved):
            for r, registered, origins in saved:
                r._registered.clear()
                r._registered.update(registered)
                r._origins.clear()
                r._origins.update(origins)
            jax.clear_caches()
    assert _snapshot(ROOT / "results") == before, f"{page.name}'s blocks changed files under results/"
    print(f"{page.name}: {ran} examples run; skipped: {skipped}")


# pages whose blocks compile and run rollouts (README's and the index's simulate and batch, the
# recipe's sweep and margins, tune's CMA-ES run); the others (builds, --list, loading committed
# results) are fast
SLOW = {"README.md", "index.md", "recipe_my_robot.md", "tune.md"}


@pytest.mark.parametrize("page", [pytest.param(p, id=p.relative_to(ROOT).as_posix(),
                                               marks=[pytest.mark.slow] if p.name in SLOW else [])
                                  for p in PAGES])
def test_page_examples_run(page, tmp_path, monkeypatch):
    _run_page(page, tmp_path, monkeypatch)


# the --set examples each command's --help gives ("e.g. A or B"), and how a command resolves them
HELP_SET = re.compile(r"--set KEY=VALUE\s+override a key of the \w+, e\.g\.\s+(.*?)(?:\n  -|\Z)", re.DOTALL)


def _help(module) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        module.main(["--help"])
    return out.getvalue()


def _resolvers():
    from tabjax.definitions import _margins as margins, _sweep as sweep
    from tabjax.studies import margins as margins_study, sweep as sweep_study
    return {"sweep": (sweep_study, lambda o: sweep.resolve("friction_grid", overrides=o)),
            "margins": (margins_study, lambda o: margins.resolve(overrides=o))}


@pytest.mark.parametrize("command", ["sweep", "margins"])
def test_help_set_examples_are_accepted(command, monkeypatch):
    from tabjax.definitions import _reading as reading

    monkeypatch.setenv("COLUMNS", "200")   # one line per option in argparse's help
    module, resolve = _resolvers()[command]
    m = HELP_SET.search(_help(module))
    assert m, f"tabjax {command} --help gives no --set example"
    examples = [e.strip() for e in re.split(r"\s+or\s+", " ".join(m.group(1).split()))]
    assert examples and all("=" in e for e in examples), examples
    for example in examples:
        resolve(reading.parse_set([example]))   # raises the command's one-line error if the key is wrong


def test_sweeps_page_example_definition_resolves(tmp_path):
    """The sweep file shown on docs/sweeps.md (a toml block, shown rather than run) is a valid
    definition: the sweep's own reader accepts it as written."""
    from tabjax.definitions import _sweep as sweep

    text = (ROOT / "docs" / "sweeps.md").read_text(encoding="utf-8")
    blocks = [b for b in re.findall(r"^```toml\n(.*?)^```", text, re.MULTILINE | re.DOTALL) if "[[axis]]" in b]
    assert blocks, "docs/sweeps.md shows no sweep definition"
    for i, block in enumerate(blocks):
        path = tmp_path / f"example_{i}.toml"
        path.write_text(block, encoding="utf-8")
        sweep.resolve(str(path))   # raises the one-line DefinitionError on a drifted key
