"""The documentation: the MkDocs site builds in strict mode, the README keeps its front-door
shape (length, the two set-up commands first), and every relative link in README.md and docs/
points to a file that exists."""
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SETUP_COMMANDS = [
    "python -m pip install -e . && python -m tabjax.sweep",
    'python -m pip install -e ".[test,docs]" && python -m pytest -q',
]
# [text](target) and [text]: target; images too. Code spans and fenced blocks are removed first.
INLINE_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
REFERENCE_LINK = re.compile(r"^\s*\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+.*)?$", re.MULTILINE)
FENCE = re.compile(r"^(```|~~~).*?^\1\s*$", re.MULTILINE | re.DOTALL)
CODE_SPAN = re.compile(r"(`+)(?:(?!\1).)+?\1", re.DOTALL)


@pytest.mark.slow
def test_mkdocs_build_strict(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stdout}\n{proc.stderr}"


def test_readme_is_a_front_door():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    lines = text.splitlines()
    assert len(lines) <= 220, f"README.md has {len(lines)} lines (at most 220)"
    assert lines[0] == "# tabjax", lines[0]
    block = re.search(r"^```bash[ \t]*\n(.*?)^```[ \t]*$", text, re.MULTILINE | re.DOTALL)
    assert block, "README.md has no fenced bash block"
    first = [line for line in block.group(1).splitlines() if line.strip()]
    assert first == SETUP_COMMANDS, f"the first bash block holds {first}"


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
