"""tests/suite_profile.py's summary, on records whose answer is known: the same program again on
the other device, a second program of the same structure, and the events summed per file."""
import json

import suite_profile


def test_the_summary_counts_repeats_per_device_and_structures(tmp_path):
    def built(test, seconds, device, text, structure):
        return {"test": test, "module": "jit_local", "s": seconds, "device": device, "text": text,
                "structure": structure}

    a = "tests/test_a.py::test_one"
    compilations = [built(a, 3.0, "cpu:0", "p", "s"), built(a, 2.2, "cpu:1", "p", "s"),   # p again on cpu:1
                    built(a, 1.0, "cpu:0", "q", "s"),                                       # q: p's structure
                    built(a, 0.4, "cpu:0", "p", "s")]                                       # p again, cpu:0
    backend = suite_profile.BACKEND
    tests = {a: {"wall_s": 10.0, backend: 7.0, backend + "#n": 4},
             "tests/test_b.py::test_two": {"wall_s": 4.0}}
    (tmp_path / "gw0.json").write_text(json.dumps({"tests": tests, "compilations": compilations}))
    (tmp_path / "gw1.json").write_text(json.dumps({"tests": {"tests/test_b.py::test_three": {"wall_s": 1.0}},
                                                   "compilations": []}))
    lines = suite_profile.summary(str(tmp_path)).splitlines()
    assert lines[0] == "tests' own time: 15 s (3 entries)"
    assert "XLA backend (incl. cache loads): 7 s in 4 events" in lines[1]
    assert "programs built (compiled, or loaded from the cache): 4, 7 s; 2 distinct programs, 1 structures" in lines
    assert "  the same program again: on another device 2 s, on the same device 0 s" in lines   # 2.2 s, 0.4 s
    # per device, the structure's programs beyond its slowest: q (1.0 s) on cpu:0
    assert "  one program per structure (numbers as arguments) would save at most 1 s more" in lines
    files = lines[lines.index("by file (wall s, backend s, tracing s):") + 1:]
    assert files[0].split() == ["10.0", "7.0", "0.0", "tests/test_a.py"]
    assert files[1].split() == ["5.0", "0.0", "0.0", "tests/test_b.py"]


def test_the_record_sums_each_file_and_lists_the_slowest_tests(tmp_path):
    backend = suite_profile.BACKEND
    tests = {"tests/test_a.py::test_one": {"wall_s": 10.0, backend: 7.0, "slow": 1},
             "tests/test_a.py::test_two": {"wall_s": 2.5, "slow": 0},
             "tests/test_b.py::test_three": {"wall_s": 4.0, backend: 1.0}}
    (tmp_path / "gw0.json").write_text(json.dumps({"tests": tests, "compilations": []}))
    rec = suite_profile.record(str(tmp_path), suite_wall_s=20.0, ci_run_s=30.0, slowest=2)
    assert rec["tests"] == 3 and rec["test_time_s"] == 16.5 and rec["suite_wall_s"] == 20.0 and rec["ci_run_s"] == 30.0
    assert list(rec["by_file"]) == ["tests/test_a.py", "tests/test_b.py"]
    assert rec["by_file"]["tests/test_a.py"] == {"wall_s": 12.5, "backend_s": 7.0, "not_slow_s": 2.5}
    assert rec["by_file"]["tests/test_b.py"]["not_slow_s"] == 4.0   # not marked: counted as fast
    assert [t["test"] for t in rec["slowest_tests"]] == ["tests/test_a.py::test_one", "tests/test_b.py::test_three"]
    assert rec["machine"]["cores"] >= 1 and len(rec["date"]) == 10
