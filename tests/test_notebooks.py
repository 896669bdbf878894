"""The notebooks under notebooks/ execute without error in their quick mode (TABJAX_QUICK=1), run the
way ``jupyter lab notebooks/`` runs them (working directory notebooks/), write nothing under
results/, and are committed with their outputs stripped."""
import json
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
CELL_TIMEOUT_S = 900


def _snapshot(directory: Path) -> dict:
    """Every file under directory -> (size, mtime in ns)."""
    return {str(p.relative_to(directory)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(directory.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_is_committed_without_outputs(path):
    nb = json.loads(path.read_text())
    for i, cell in enumerate(nb["cells"]):
        if cell["cell_type"] == "code":
            assert cell.get("outputs") == [] and cell.get("execution_count") is None, (
                f"{path.name}: code cell {i} has outputs; clear them before committing "
                f"(jupyter nbconvert --clear-output --inplace {path.relative_to(ROOT)})")


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes_in_quick_mode(path, tmp_path, monkeypatch):
    import nbformat
    from nbclient import NotebookClient

    # the kernel inherits this environment: the quick mode, and temporary files under tmp_path
    monkeypatch.setenv("TABJAX_QUICK", "1")
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    before = {d: _snapshot(ROOT / d) for d in ("results", "notebooks")}
    nb = nbformat.read(str(path), as_version=4)
    client = NotebookClient(nb, kernel_name="python3", timeout=CELL_TIMEOUT_S,
                            resources={"metadata": {"path": str(path.parent)}})  # cwd: notebooks/
    start = time.perf_counter()
    client.execute()  # raises CellExecutionError naming the cell if any cell raises
    print(f"{path.name}: executed in {time.perf_counter() - start:.1f} s")
    for directory, files in before.items():
        assert _snapshot(ROOT / directory) == files, f"executing {path.name} changed files under {directory}/"
