"""The documentation: the MkDocs site builds in strict mode, with the notebooks executed in it
(their figures in their pages, no error output, nothing written under results/ or notebooks/),
the README keeps its front-door shape (length, the two set-up commands first), `.ci/run` runs the
README's test command, and every relative link in README.md and docs/ points to a file that exists."""
import json
import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cli_helpers import ROOT  # noqa: E402  (the repository, one definition)
SETUP_COMMANDS = [
    "python -m pip install -e . && python -m tabjax.sweep",
    'python -m pip install -e ".[test,docs]" && python -m pytest -q',
]
# [text](target) and [text]: target; images too. Code spans and fenced blocks are removed first.
INLINE_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
REFERENCE_LINK = re.compile(r"^\s*\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+.*)?$", re.MULTILINE)
FENCE = re.compile(r"^(```|~~~).*?^\1\s*$", re.MULTILINE | re.DOTALL)
CODE_SPAN = re.compile(r"(`+)(?:(?!\1).)+?\1", re.DOTALL)


NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
# a figure in a page built by mkdocs-jupyter: nbconvert embeds each image output as base64 PNG
FIGURE = re.compile(r'<img[^>]+src="data:image/png;base64,')
# an error output: IPython's traceback, whose first line is a rule of dashes in red
ERROR_OUTPUT = re.compile(r"Traceback \(most recent call last\)|ansi-red-fg\">-{20,}")


def _snapshot(directory: Path) -> dict:
    """Every file under directory -> (size, mtime in ns)."""
    return {str(p.relative_to(directory)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(directory.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """The site built once with --strict, the notebooks executed in it (mkdocs-jupyter) in their
    quick mode: the suite's one execution of the notebooks."""
    tmp = tmp_path_factory.mktemp("docs")
    before = {d: _snapshot(ROOT / d) for d in ("results", "notebooks")}
    # the kernels inherit this environment: the quick mode, temporary files under tmp
    env = {**os.environ, "TABJAX_QUICK": "1", "TMPDIR": str(tmp), "TABJAX_PROGRESS": "0",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp / "site")],
                          cwd=ROOT, capture_output=True, text=True, timeout=1200, env=env)
    print(f"mkdocs build --strict with the notebooks executed: {time.perf_counter() - start:.1f} s")
    return proc, tmp / "site", before


@pytest.mark.slow
def test_mkdocs_build_strict(site):
    proc, _, before = site
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stdout[-6000:]}\n{proc.stderr[-6000:]}"
    for directory, files in before.items():
        assert _snapshot(ROOT / directory) == files, f"building the site (executing the notebooks) changed files under {directory}/"


@pytest.mark.slow
@pytest.mark.parametrize("notebook", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_page_is_executed_with_its_figures(site, notebook):
    """Each notebook's page holds its outputs: at least one figure per cell that shows one, and no
    error output (the build also stops on a cell's error: allow_errors is false)."""
    proc, out, _ = site
    assert proc.returncode == 0, "the site did not build (test_mkdocs_build_strict says why)"
    page = out / "notebooks" / notebook.stem / "index.html"
    assert page.is_file(), f"no page for {notebook.name} in the site (mkdocs.yml's nav)"
    html = page.read_text(encoding="utf-8")
    cells = json.loads(notebook.read_text())["cells"]
    shows = sum(1 for c in cells if c["cell_type"] == "code" and "plt.show()" in "".join(c["source"]))
    figures = len(FIGURE.findall(html))
    assert shows and figures >= shows, f"{notebook.name}: {figures} figures in its page, {shows} cells show one"
    assert not ERROR_OUTPUT.search(html), f"{notebook.name}: its page has an error output"


# the docs' lists use "-" and "1."; a "+" or "*" at a line's start is the continuation of a formula
# in an indented code block (docs/tune.md's loss), not an item
LIST_ITEM = re.compile(r"^\s*(?:-|\d+\.)\s+\S", re.MULTILINE)
ARTICLE = re.compile(r'<article class="md-content__inner[^"]*">(.*?)</article>', re.DOTALL)


@pytest.mark.slow
@pytest.mark.parametrize("page", sorted((ROOT / "docs").glob("*.md")), ids=lambda p: p.stem)
def test_each_built_page_has_the_lists_its_source_has(site, page):
    """As a reader opens it: every list item of the source (outside code blocks) is a list item of
    the built page. Python-Markdown runs an item into its neighbour's paragraph when the item
    follows an indented paragraph without a blank line, and ends a list at a continuation indented
    by fewer than four spaces after a blank line."""
    proc, out, _ = site
    assert proc.returncode == 0, "the site did not build (test_mkdocs_build_strict says why)"
    built = out / ("index.html" if page.stem == "index" else f"{page.stem}/index.html")
    article = ARTICLE.search(built.read_text(encoding="utf-8"))
    assert article, f"{built}: no article in the page"
    source = FENCE.sub("", re.sub(r"<!--.*?-->", "", page.read_text(encoding="utf-8"), flags=re.DOTALL))
    built_items, source_items = article.group(1).count("<li"), len(LIST_ITEM.findall(source))
    if "\n::: " in source:  # mkdocstrings' generated sections carry lists of their own
        assert built_items >= source_items, page.name
    else:
        assert built_items == source_items, (page.name, built_items, source_items)


def test_the_api_page_documents_the_public_names_and_only_them():
    """docs/api.md renders every name of tabjax.__all__ (``::: tabjax.NAME``) and no internal
    module (``::: tabjax.sim._loop`` and the like)."""
    import tabjax

    page = (ROOT / "docs" / "api.md").read_text(encoding="utf-8")
    rendered = re.findall(r"^::: (\S+)", page, re.MULTILINE)
    assert sorted(r for r in rendered if r != "tabjax") == sorted(f"tabjax.{n}" for n in tabjax.__all__)


def test_readme_is_a_front_door():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    lines = text.splitlines()
    assert len(lines) <= 220, f"README.md has {len(lines)} lines (at most 220)"
    assert lines[0] == "# tabjax", lines[0]
    block = re.search(r"^```bash[ \t]*\n(.*?)^```[ \t]*$", text, re.MULTILINE | re.DOTALL)
    assert block, "README.md has no fenced bash block"
    first = [line for line in block.group(1).splitlines() if line.strip()]
    assert first == SETUP_COMMANDS, f"the first bash block holds {first}"


def _commands(script: str) -> list[list[str]]:
    """The simple commands a bash script runs, in order, each as its words: comments and blank
    lines dropped, a subshell's parentheses removed, ``&&`` and ``;`` chains split."""
    commands = []
    for line in script.splitlines():
        words = shlex.split(line, comments=True)
        current = []
        for word in words + [";"]:
            word = word.strip("()")
            if word in ("&&", ";", ""):
                if current:
                    commands.append(current)
                current = []
            else:
                current.append(word)
    return commands


def _runs(script: str, command_line: str) -> bool:
    """Whether ``script`` runs the commands of ``command_line`` one after another."""
    wanted, ran = _commands(command_line), _commands(script)
    return any(ran[i:i + len(wanted)] == wanted for i in range(len(ran) - len(wanted) + 1))


def test_ci_runs_the_readmes_test_command():
    """CI runs what the README tells a user to run for the tests (its second set-up command),
    under ``set -e`` so that a failure stops it."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    block = re.search(r"^```bash[ \t]*\n(.*?)^```[ \t]*$", text, re.MULTILINE | re.DOTALL)
    readme = [line for line in block.group(1).splitlines() if line.strip()][1]
    assert "pytest" in readme, readme
    script = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert ["set", "-euo", "pipefail"] in _commands(script)
    assert _runs(script, readme), f".ci/run does not run the README's test command {readme!r}"


def test_the_ci_parser_reads_what_bash_runs():
    command = 'python -m pip install -e ".[test,docs]" && python -m pytest -q'
    assert _commands(command) == [["python", "-m", "pip", "install", "-e", ".[test,docs]"],
                                  ["python", "-m", "pytest", "-q"]]
    assert _runs(f"set -e\n(cd x && {command})\necho done\n", command)
    assert not _runs(f"set -e\n# {command}\n", command)                      # a comment runs nothing
    assert not _runs(command.replace("-q", "-q -m 'not slow'"), command)       # other arguments
    assert not _runs('python -m pip install -e ".[test,docs]"\necho; python -m pytest -q', command)


def _links(path: Path) -> list[str]:
    text = path.read_text(encoding="utf-8")
    text = CODE_SPAN.sub("", FENCE.sub("", text))
    return INLINE_LINK.findall(text) + REFERENCE_LINK.findall(text)


def test_relative_links_point_to_existing_files():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    assert len(pages) > 1, "docs/ has no pages"
    broken = []
    for page in pages:
        for target in _links(page):
            if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target) or target.startswith("#"):
                continue  # http(s), mailto, ... and anchors within the page
            relative = target.split("#", 1)[0].split("?", 1)[0]
            if not relative:
                continue
            if not (page.parent / relative).exists():
                broken.append(f"{page.relative_to(ROOT)}: {target}")
    assert not broken, "links to missing files:\n" + "\n".join(broken)
