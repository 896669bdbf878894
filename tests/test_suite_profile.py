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
