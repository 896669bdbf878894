"""The notebooks under notebooks/ are committed with their outputs stripped. They are executed
once in the suite, in their quick mode (TABJAX_QUICK=1), by the docs build: mkdocs-jupyter runs
each from notebooks/ while building the site, and tests/project/test_docs.py checks each built page for
its figures, for error outputs, and that nothing was written under results/ or notebooks/."""
import json

import pytest

from cli_helpers import ROOT  # noqa: E402  (the repository, one definition)
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def test_there_are_notebooks():
    assert len(NOTEBOOKS) == 6, [p.name for p in NOTEBOOKS]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_is_committed_without_outputs(path):
    nb = json.loads(path.read_text())
    for i, cell in enumerate(nb["cells"]):
        if cell["cell_type"] == "code":
            assert cell.get("outputs") == [] and cell.get("execution_count") is None, (
                f"{path.name}: code cell {i} has outputs; clear them before committing "
                f"(jupyter nbconvert --clear-output --inplace {path.relative_to(ROOT)})")
