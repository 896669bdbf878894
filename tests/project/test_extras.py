"""tests/extras.py: a missing optional extra skips its checks, and fails them under CI=true; an
installed one is imported. The missing module is made so with ``sys.modules[name] = None``
(what makes ``import name`` raise ImportError)."""
import sys

import pytest

import extras

MISSING = "tabjax_extras_test_module"


@pytest.fixture
def missing(monkeypatch):
    monkeypatch.setitem(sys.modules, MISSING, None)
    return MISSING


@pytest.mark.parametrize("ci", [None, "false", "0", ""])
def test_a_missing_extra_skips_outside_ci(missing, monkeypatch, ci):
    if ci is None:
        monkeypatch.delenv("CI", raising=False)
    else:
        monkeypatch.setenv("CI", ci)
    with pytest.raises(pytest.skip.Exception, match=f"{missing} is not installed") as info:
        extras.require(missing, "bench")
    assert info.value.allow_module_level  # at a test file's top it skips the file, as importorskip did
    assert extras.installed(missing) is False


@pytest.mark.parametrize("ci", ["true", "TRUE", " true "])
def test_a_missing_extra_fails_under_ci(missing, monkeypatch, ci):
    monkeypatch.setenv("CI", ci)
    with pytest.raises(pytest.fail.Exception, match=f"CI=true: {missing} is not installed \\(the 'bench' extra\\)"):
        extras.require(missing, "bench")
    with pytest.raises(pytest.fail.Exception, match="CI=true"):
        extras.installed(missing)


@pytest.mark.parametrize("ci", [None, "true"])
def test_an_installed_module_is_returned(monkeypatch, ci):
    if ci is None:
        monkeypatch.delenv("CI", raising=False)
    else:
        monkeypatch.setenv("CI", ci)
    assert extras.require("json.decoder") is sys.modules["json.decoder"]
    assert extras.installed("json") is True
