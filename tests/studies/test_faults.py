"""Faults on a sweep's output: OS errors (one line, exit 2, nothing partial), corrupt chunks and
state (detected, recomputed, said), temporary files of a killed run (removed), one run per
output directory (a lock naming the pid, a stale one taken over), and SIGTERM / SIGINT (a rerun
completes to identical files)."""
import errno
import json
import os
import signal
import subprocess
import sys

import pytest

from tabjax import cli
from tabjax._util import files as report_files
from tabjax.studies import _run_state as run_state, sweep
from definition_files import DROP, edit
from sweep_helpers import ROOT, TINY, files, run_cli, write

# pid only (its continuous loop runs fast), 6 parts of 16 rollouts: 6 chunks
PARTS = [{"name": f"p{j}", "axis": [{"leaf": "friction.amplitude", "linspace": [0.0, 3.0, 16]},
                                   {"leaf": "friction.frequency_rad_s", "values": [0.5 + j]}]} for j in range(6)]
SIX_CHUNKS = edit(TINY, {"controllers": ["pid"], "base.final_time_s": 10.0, "axis": DROP, "part": PARTS,
                         "figures": {"metrics": ["iae"]}})


def _main(*args):
    return cli.main_wrapper(sweep.main, [str(a) for a in args])


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The six-chunk sweep run once without faults: (definition path, its output files)."""
    tmp = tmp_path_factory.mktemp("reference")
    path = write(tmp, SIX_CHUNKS)
    assert _main(path, "--out", tmp / "out") == 0
    return path, files(tmp / "out")


@pytest.mark.slow
@pytest.mark.parametrize("error", [errno.ENOSPC, errno.EROFS, errno.EACCES])
def test_os_errors_on_output_are_one_line_exit_2_and_nothing_partial(tmp_path, monkeypatch, capsys, reference, error):
    path, expected = reference
    out = tmp_path / "out"
    real = report_files.write_text

    def failing(target, text):  # the disk fills up (or turns read-only) when metrics.csv is written
        if target.name == "metrics.csv":
            raise OSError(error, os.strerror(error), str(target))
        return real(target, text)

    monkeypatch.setattr(report_files, "write_text", failing)
    assert _main(path, "--out", out) == 2
    lines = capsys.readouterr().err.strip().splitlines()  # progress lines, then the one error line
    assert [line for line in lines if "error" in line] == [lines[-1]] and "Traceback" not in "".join(lines)
    assert lines[-1] == f"tabjax: error: {out / 'metrics.csv'}: {os.strerror(error)}"
    assert not (out / "metrics.csv").exists() and not list(out.glob(".staging-*")) and not (out / ".lock").exists()
    # the chunks survived: the rerun (disk freed) reuses them and writes the reference's files
    monkeypatch.setattr(report_files, "write_text", real)
    assert _main(path, "--out", out) == 0
    assert files(out) == expected


@pytest.mark.slow
def test_unwritable_places_are_refused_before_any_work(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("keep")
    for out in ("/proc/tabjax-x", blocker / "x"):
        proc = run_cli(write(tmp_path), "--out", out)
        assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert blocker.read_text() == "keep"


def _interrupted_state(path, out, monkeypatch):
    """Run the sweep to the end of its chunks, then stop it (as a kill would) before it merges."""
    def stop(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep.sweep_tables, "write_results", stop)
    assert _main(path, "--out", out) == 130
    monkeypatch.undo()
    chunks = sorted((out / run_state.STATE_DIR).glob("job*_chunk*.npz"))
    assert len(chunks) == 6 and not (out / ".lock").exists()
    return chunks


@pytest.mark.slow
def test_corrupt_chunks_are_recomputed_and_said(tmp_path, monkeypatch, capsys, reference):
    path, expected = reference
    out = tmp_path / "out"
    chunks = _interrupted_state(path, out, monkeypatch)
    data = chunks[1].read_bytes()
    chunks[1].write_bytes(data[: len(data) // 2])                          # truncated
    flipped = bytearray(chunks[3].read_bytes())
    flipped[len(flipped) // 2] ^= 0xFF                                       # one byte changed
    chunks[3].write_bytes(bytes(flipped))
    (out / run_state.STATE_DIR / ".job000_chunk00000.npz.x7").write_bytes(b"half")   # a killed write
    (out / ".staging-dead").mkdir()
    capsys.readouterr()
    assert _main(path, "--out", out) == 0
    err = capsys.readouterr().err
    assert f"{chunks[1].name}: " in err and f"{chunks[3].name}: " in err and err.count("recomputing it") == 2
    assert "removed 2 temporary file(s)" in err
    assert files(out) == expected
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["chunks_reused"] == 4 and manifest["chunks_run"] == 2


@pytest.mark.slow
def test_a_corrupt_state_file_is_discarded_with_its_chunks(tmp_path, monkeypatch, capsys, reference):
    path, expected = reference
    out = tmp_path / "out"
    _interrupted_state(path, out, monkeypatch)
    marker = out / run_state.STATE_DIR / run_state.STATE_FILE
    marker.write_text(marker.read_text().replace('"chunk_size": 16', '"chunk_size": 32'))  # checksum no longer matches
    capsys.readouterr()
    assert _main(path, "--out", out) == 0
    assert "state.json: corrupt" in capsys.readouterr().err
    assert files(out) == expected and json.loads((out / "manifest.json").read_text())["chunks_reused"] == 0


@pytest.mark.slow
def test_one_run_per_output_directory(tmp_path, capsys, reference):
    path, expected = reference
    out = tmp_path / "out"
    out.mkdir()
    import socket

    (out / ".lock").write_text(json.dumps({"pid": os.getpid(), "host": socket.gethostname()}))
    assert _main(path, "--out", out) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1].startswith("tabjax: error: --out") and f"in use by the run of pid {os.getpid()}" in err
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (out / ".lock").write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname()}))
    assert _main(path, "--out", out) == 0
    assert f"taking over the lock of pid {dead.pid}" in capsys.readouterr().err
    assert files(out) == expected and not (out / ".lock").exists()


@pytest.mark.slow
@pytest.mark.parametrize("signum,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signals_leave_a_state_a_rerun_completes(tmp_path, reference, signum, code):
    path, expected = reference
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "tabjax.sweep", str(path), "--out", str(out)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    state = out / run_state.STATE_DIR
    seen = []
    # signalled on the first chunk's line, printed once its file is written, with five to go (with
    # a poll of the state directory instead, one CI run's signal had no effect: the run finished
    # its six chunks of 0.2 s and exited 0)
    for line in proc.stderr:
        seen.append(line)
        if line.startswith("[1/"):
            break
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=300)
    err = "".join(seen) + err
    assert proc.returncode == code, err
    assert "rerun the same command to resume" in err
    assert not (out / "metrics.csv").exists() and not (out / ".lock").exists() and not list(out.glob(".staging-*"))
    done = len(list(state.glob("job*_chunk*.npz")))
    assert 1 <= done < 6
    again = run_cli(path, "--out", out)
    assert again.returncode == 0, again.stderr
    assert files(out) == expected
    assert json.loads((out / "manifest.json").read_text())["chunks_reused"] == done
