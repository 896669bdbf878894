"""Where the suite's time goes: an opt-in pytest plugin and its summary (docs/testing.md).

    TABJAX_SUITE_PROFILE=/tmp/profile python -m pytest -q   # one JSON per worker (tests/conftest.py loads this)
    python tests/suite_profile.py /tmp/profile              # the summary
    python tests/suite_profile.py /tmp/profile --record results/suite/DATE.json --wall S --ci-run S
                                                            # the dated record docs/testing.md cites

Per test: its wall time and JAX's compile events (``jax.monitoring``: tracing, lowering, XLA's
backend compiling, the persistent cache's hits). Per program built (compiled, or loaded from
the persistent cache), where JAX still has the function this wraps
(``jax._src.compiler.compile_or_get_cached``, a private name of jax 0.10; without it only the
events are recorded): the module's name, its time, its device, a hash of its text and a hash
of its text with every number replaced (shapes, step counts, constants folded into the
program), which say how many builds were the same program on another device, and how many
structures they were. The commands' own subprocesses are not profiled.
"""
import collections
import hashlib
import json
import os
import re
import time

import pytest

_current = {"test": "<collection>"}
_events = collections.defaultdict(lambda: collections.defaultdict(float))
_compilations = []
_NUMBER = re.compile(r"\d+")


def _on_event(event, duration, **_):
    _events[_current["test"]][event] += duration
    _events[_current["test"]][event + "#n"] += 1


def _recording(compile_or_get_cached):
    def wrapped(backend, computation, devices, *args, **kwargs):
        start = time.perf_counter()
        executable = compile_or_get_cached(backend, computation, devices, *args, **kwargs)
        seconds = time.perf_counter() - start
        text = str(computation)
        _compilations.append({
            "test": _current["test"], "module": str(computation.operation.attributes["sym_name"]),
            "s": seconds, "device": str(devices.flat[0]) if getattr(devices, "size", 0) else "",
            "text": hashlib.sha1(text.encode()).hexdigest()[:16],
            "structure": hashlib.sha1(_NUMBER.sub("#", text).encode()).hexdigest()[:16]})
        return executable

    return wrapped


def pytest_configure(config):
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_on_event)
    try:
        from jax._src import compiler
        from jax._src.interpreters import pxla
    except ImportError:  # another jax's layout: the events only
        return
    if hasattr(compiler, "compile_or_get_cached") and getattr(pxla, "compiler", None) is compiler:
        compiler.compile_or_get_cached = _recording(compiler.compile_or_get_cached)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _current["test"] = item.nodeid
    start = time.perf_counter()
    yield
    _events[item.nodeid]["wall_s"] += time.perf_counter() - start
    _events[item.nodeid]["slow"] = int(item.get_closest_marker("slow") is not None)
    _current["test"] = "<between tests>"


def pytest_unconfigure(config):
    out = os.environ.get("TABJAX_SUITE_PROFILE")
    if not out:
        return
    os.makedirs(out, exist_ok=True)
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    with open(os.path.join(out, f"{worker}.json"), "w") as f:
        json.dump({"tests": {k: dict(v) for k, v in _events.items()}, "compilations": _compilations}, f)


BACKEND = "/jax/core/compile/backend_compile_duration"
EVENTS = {"XLA backend (incl. cache loads)": BACKEND, "tracing": "/jax/core/compile/jaxpr_trace_duration",
          "lowering": "/jax/core/compile/jaxpr_to_mlir_module_duration",
          "saved by the cache": "/jax/compilation_cache/compile_time_saved_sec",
          "loading from the cache": "/jax/compilation_cache/cache_retrieval_time_sec"}


def summary(directory: str) -> str:
    tests, compilations = {}, []
    for name in sorted(os.listdir(directory)):
        if name.endswith(".json"):
            with open(os.path.join(directory, name)) as f:
                data = json.load(f)
            tests.update(data["tests"])
            compilations += data["compilations"]
    total = collections.Counter()
    files = collections.defaultdict(collections.Counter)
    for test, events in tests.items():
        total.update(events)
        files[test.split("::")[0]].update(events)
    lines = [f"tests' own time: {total['wall_s']:.0f} s ({len(tests)} entries)"]
    lines += [f"  {label}: {total[event]:.0f} s in {total[event + '#n']:.0f} events" for label, event in EVENTS.items()]
    if compilations:
        first, other_device, same_device, by_structure = {}, 0.0, 0.0, collections.defaultdict(dict)
        for c in sorted(compilations, key=lambda c: -c["s"]):
            seen = first.setdefault(c["text"], c)
            if seen is not c:
                other_device += c["s"] * (c["device"] != seen["device"])
                same_device += c["s"] * (c["device"] == seen["device"])
            by_structure[(c["structure"], c["device"])].setdefault(c["text"], c["s"])
        shared = sum(sum(sorted(texts.values())[:-1]) for texts in by_structure.values())
        lines += [f"programs built (compiled, or loaded from the cache): {len(compilations)}, "
                  f"{sum(c['s'] for c in compilations):.0f} s; "
                  f"{len(first)} distinct programs, {len({c['structure'] for c in compilations})} structures",
                  f"  the same program again: on another device {other_device:.0f} s, on the same device "
                  f"{same_device:.0f} s",
                  f"  one program per structure (numbers as arguments) would save at most {shared:.0f} s more"]
    lines.append("by file (wall s, backend s, tracing s):")
    for name, c in sorted(files.items(), key=lambda kv: -kv[1]["wall_s"]):
        lines.append(f"  {c['wall_s']:7.1f} {c[BACKEND]:7.1f} {c[EVENTS['tracing']]:6.1f}  {name}")
    return "\n".join(lines)


def _read(directory: str) -> dict:
    tests = {}
    for name in sorted(os.listdir(directory)):
        if name.endswith(".json"):
            with open(os.path.join(directory, name)) as f:
                tests.update(json.load(f)["tests"])
    return tests


def record(directory: str, suite_wall_s: float, ci_run_s: float | None = None, slowest: int = 15) -> dict:
    """The dated record of one suite run: the machine, the wall times (the suite, and the whole
    `.ci/run` where given), the tests' own time per file (wall, XLA backend, and the wall of its
    tests not marked slow) and the slowest tests, from the profile's JSON files."""
    import datetime
    import platform
    import subprocess

    tests = _read(directory)
    files = collections.defaultdict(collections.Counter)
    for test, events in tests.items():
        wall = events.get("wall_s", 0.0)
        files[test.split("::")[0]].update({"wall_s": wall, "backend_s": events.get(BACKEND, 0.0),
                                           "not_slow_s": 0.0 if events.get("slow") else wall})
    cpu = ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), "")
    except OSError:
        pass
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    return {"date": datetime.date.today().isoformat(), "commit": commit,
            "machine": {"cpu": cpu or platform.processor(), "cores": os.cpu_count()},
            "suite_wall_s": suite_wall_s, "ci_run_s": ci_run_s, "tests": len(tests),
            "test_time_s": round(sum(c["wall_s"] for c in files.values()), 1),
            "by_file": {name: {k: round(v, 1) for k, v in c.items()}
                        for name, c in sorted(files.items(), key=lambda kv: -kv[1]["wall_s"])},
            "slowest_tests": [{"test": t, "wall_s": round(e.get("wall_s", 0.0), 1)}
                              for t, e in sorted(tests.items(), key=lambda kv: -kv[1].get("wall_s", 0.0))[:slowest]]}


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="the suite profile's summary, or its dated record")
    parser.add_argument("directory")
    parser.add_argument("--record", metavar="FILE", help="write the dated record (JSON) here")
    parser.add_argument("--wall", type=float, metavar="S", help="the suite's wall time [s] (with --record)")
    parser.add_argument("--ci-run", type=float, default=None, metavar="S", help="the whole .ci/run's wall time [s]")
    args = parser.parse_args()
    if args.record:
        if args.wall is None:
            parser.error("--record needs --wall")
        with open(args.record, "w") as f:
            json.dump(record(args.directory, args.wall, args.ci_run), f, indent=1)
            f.write("\n")
    else:
        print(summary(args.directory))
