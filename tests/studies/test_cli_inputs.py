"""Bad input on the command lines of ``tabjax margins`` and ``tabjax bench``: every case exits
with status 2 and exactly one line on stderr (``tabjax: error: ...``, no traceback), before any
simulation, and writes nothing. The commands run in this process (``tabjax.cli.run_command``, what
``python -m tabjax.<command>`` runs); ``test_runtime`` checks the entry points themselves."""
from pathlib import Path

import pytest

from cli_helpers import run_command


def _files(root: Path) -> dict:
    return {p: p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _check_all(tmp_path: Path, cases: list) -> None:
    """Run every (module, args, expected text); each must fail cleanly and write nothing."""
    before = _files(tmp_path)
    for module, args, expected in cases:
        proc = run_command(module, *args)
        out, err = proc.stdout, proc.stderr
        lines = err.strip().splitlines()
        where = f"tabjax.{module} {' '.join(map(str, args))}: {err!r}"
        assert proc.returncode == 2, where
        assert len(lines) == 1 and err.count("\n") == 1 and "error" in lines[0], where
        assert "Traceback" not in err and expected in lines[0], where
        assert not out.strip(), where
    assert _files(tmp_path) == before  # nothing written, nothing overwritten
    assert not (tmp_path / "out").exists()


@pytest.fixture
def blocker(tmp_path):
    """A file where an output directory would go."""
    path = tmp_path / "blocker"
    path.write_text("keep")
    return path


@pytest.mark.slow
def test_margins_bad_input(tmp_path, blocker):
    out = tmp_path / "out"
    not_toml = tmp_path / "not_toml.toml"
    not_toml.write_text("description = [unclosed\n")   # text: a file that is not TOML
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00 not text")
    bad_baseline = tmp_path / "baseline.json"
    bad_baseline.write_text('{"margins": [1, 2]}')
    _check_all(tmp_path, [
        ("margins", ["--set", "nosuch=1", "--out", out], "top level: unknown key 'nosuch'"),
        ("margins", ["--definition", tmp_path / "missing" / "margins.toml", "--out", out], "cannot read"),
        ("margins", ["--definition", not_toml, "--out", out], "not valid TOML"),
        ("margins", ["--definition", binary, "--out", out], "not UTF-8"),
        ("margins", ["--out", blocker / "x"], "not a directory"),
        ("margins", ["--set", 'margins=["mass_ratio_uper"]', "--out", out], "did you mean 'mass_ratio_upper'?"),
        ("margins", ["--check", "--baseline", bad_baseline, "--out", out], "not a margins baseline"),
        ("margins", ["--write-baseline", "--baseline", blocker / "b.json", "--out", out], "--baseline"),
        ("margins", ["--rounds", "3", "--out", out], "unrecognized arguments: --rounds"),
    ])


@pytest.mark.slow
def test_bench_bad_input(tmp_path, blocker):
    _check_all(tmp_path, [
        ("bench", ["--quick=yes", "--out", tmp_path / "out"], "argument --quick: ignored explicit argument 'yes'"),
        ("bench", ["--out"], "argument --out: expected one argument"),
        ("bench", ["--out", ""], "--out: must be a directory path"),
        ("bench", ["--out", blocker / "x"], "not a directory"),
    ])
