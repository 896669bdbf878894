"""Sweeps on a Dask cluster (``--executor dask``): the same files as a local run, a worker killed
mid-sweep (the engine re-runs its chunk), a killed driver resuming from its chunks, a worker that
runs another tabjax refused, and the cluster's faults in one line."""
import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

import extras

distributed = extras.require("distributed", "dask")  # fails under CI=true where missing

from tabjax import cli  # noqa: E402
from tabjax.definitions import _sweep as sweepdef  # noqa: E402
from tabjax.studies import _cluster as cluster, _run_state as run_state, sweep  # noqa: E402
from definition_files import DROP, edit  # noqa: E402
from sweep_helpers import ROOT, TINY, files, run_cli, write  # noqa: E402

# the AFSMC (its 20 us loop makes a chunk last long enough to kill a worker inside it), 6 parts
# of 16 rollouts: 6 chunks of one job each
PARTS = [{"name": f"p{j}", "axis": [{"leaf": "friction.amplitude", "linspace": [0.0, 3.0, 16]},
                                   {"leaf": "friction.frequency_rad_s", "values": [0.5 + j]}]} for j in range(6)]
SIX_CHUNKS = edit(TINY, {"controllers": ["afsmc"], "base.final_time_s": 2.0, "axis": DROP, "part": PARTS,
                         "figures": {"metrics": ["iae"]}})
ONE_WORKER_DEVICE = {"XLA_FLAGS": "--xla_force_host_platform_device_count=1"}


@pytest.fixture(scope="module")
def local_cluster():
    """Two worker processes (one thread, one host device each), as `dask worker` would run them."""
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                                  env=ONE_WORKER_DEVICE, silence_logs=50) as c:
        yield c


@pytest.fixture(scope="module")
def six_chunks(tmp_path_factory):
    """The six-chunk sweep and its files from a local run."""
    tmp = tmp_path_factory.mktemp("six")
    path = write(tmp, SIX_CHUNKS)
    local = run_cli(path, "--out", tmp / "local", "--chunk-size", "16")
    assert local.returncode == 0, local.stderr
    return path, files(tmp / "local")


def _run(path, out, address, **kw):
    with cluster.Cluster.connect(address, worker_timeout_s=kw.pop("worker_timeout_s", 120.0)) as executor:
        return sweep.run(sweepdef.resolve(str(path)), out, chunk=16, progress=False, executor=executor, **kw)


@pytest.mark.slow
def test_a_cluster_started_by_the_cli_writes_the_local_files(tmp_path):
    path = write(tmp_path)
    local = run_cli(path, "--out", tmp_path / "local", "--chunk-size", "8")
    remote = run_cli(path, "--out", tmp_path / "dask", "--chunk-size", "8", "--executor", "dask", "--workers", "2",
                     process=True)
    assert local.returncode == 0 and remote.returncode == 0, (local.stderr, remote.stderr)
    assert "on a Dask cluster started here (2 worker(s))" in remote.stderr
    assert files(tmp_path / "local") == files(tmp_path / "dask")
    manifest = json.loads((tmp_path / "dask" / "manifest.json").read_text())
    assert manifest["executor"]["kind"] == "dask" and manifest["chunks_run"] == 2


@pytest.mark.slow
def test_a_worker_killed_mid_sweep_and_the_sweep_still_completes_identically(tmp_path, local_cluster, six_chunks):
    path, expected = six_chunks
    out = tmp_path / "out"
    with distributed.Client(local_cluster) as client:
        pids = client.run(os.getpid)
        killed = []

        def kill_a_busy_worker():
            deadline = time.time() + 300
            while time.time() < deadline and not killed:
                if list((out / run_state.STATE_DIR).glob("job*_chunk*.npz")):   # programs compiled, chunks flowing
                    busy = [w for w, keys in client.processing().items() if keys and w in pids]
                    if busy:
                        os.kill(pids[busy[0]], signal.SIGKILL)
                        killed.append(busy[0])
                time.sleep(0.01)

        watcher = threading.Thread(target=kill_a_busy_worker, daemon=True)
        watcher.start()
        info = _run(path, out, local_cluster.scheduler_address)
        watcher.join(timeout=5)
    assert killed, "no worker was busy while the sweep ran"
    assert files(out) == expected
    assert info["chunks_run"] == 6
    # the killed worker's chunk ran again, on the other worker or on the one its nanny restarted
    assert len(info["executor"]["workers_seen"]) >= 2


@pytest.mark.slow
def test_a_killed_driver_resumes_from_its_chunks(tmp_path, local_cluster, six_chunks):
    path, expected = six_chunks
    out = tmp_path / "out"
    command = [sys.executable, "-m", "tabjax.sweep", str(path), "--out", str(out), "--chunk-size", "16",
               "--executor", "dask", "--address", local_cluster.scheduler_address]
    proc = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    state = out / run_state.STATE_DIR
    deadline = time.time() + 300
    while time.time() < deadline and not list(state.glob("job*_chunk*.npz")) and proc.poll() is None:
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(list(state.glob("job*_chunk*.npz")))
    assert 1 <= done < 6
    again = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    assert "taking over the lock" in again.stderr   # the killed driver's lock
    assert files(out) == expected
    assert json.loads((out / "manifest.json").read_text())["chunks_reused"] >= done


@pytest.mark.slow
def test_a_worker_with_another_tabjax_is_refused_and_more_workers_than_chunks_work(tmp_path, local_cluster,
                                                                                 monkeypatch):
    path = write(tmp_path, edit(TINY, {"controllers": ["pid"]}))   # one chunk for two workers
    cluster.fingerprint()
    monkeypatch.setitem(cluster._FINGERPRINT, "tabjax", "0" * 16)   # the driver's code differs from the workers'
    with pytest.raises(cli.UsageError, match=r"a worker runs tabjax [0-9a-f]{16}, the driver 0{16}: install"):
        _run(path, tmp_path / "refused", local_cluster.scheduler_address)
    assert not (tmp_path / "refused" / "metrics.csv").exists() and not (tmp_path / "refused" / ".lock").exists()
    monkeypatch.undo()
    info = _run(path, tmp_path / "ok", local_cluster.scheduler_address)
    local = run_cli(path, "--out", tmp_path / "local")
    assert local.returncode == 0, local.stderr
    assert info["chunks_run"] == 1 and files(tmp_path / "ok") == files(tmp_path / "local")


@pytest.mark.slow
def test_a_users_components_from_files_run_on_the_workers(tmp_path, local_cluster):
    # the controller, friction family and channel stage of tests/project/test_user_components.py, named
    # by file: the workers cannot import those files, the driver (a fresh process, as a user's)
    # ships them by value
    import user_components as user

    user.write_components(tmp_path / "components")
    definition = write(tmp_path, user.SWEEP, "mine.toml")
    remote = run_cli(definition, "--out", tmp_path / "dask", "--executor", "dask", "--address",
                     local_cluster.scheduler_address, process=True)
    local = run_cli(definition, "--out", tmp_path / "local", process=True)
    assert remote.returncode == 0 and local.returncode == 0, (remote.stderr, local.stderr)
    assert files(tmp_path / "dask") == files(tmp_path / "local")


def test_a_chunk_of_another_size_is_refused_by_the_worker(tmp_path):
    plan = sweepdef.resolve(str(write(tmp_path)))
    with pytest.raises(cluster.WorkerMismatch, match="not a chunk of 16"):
        cluster.worker_chunk(cluster.shippable(plan), plan.digest, cluster.fingerprint(), 16, 0, 8, 24, 1, True)
    other = {**cluster.fingerprint(), "numpy": "0.0"}
    with pytest.raises(cluster.WorkerMismatch, match=r"runs numpy \S+, the driver 0.0"):
        cluster.worker_chunk(cluster.shippable(plan), plan.digest, other, 16, 0, 0, 16, 1, True)


@pytest.mark.slow
def test_cluster_faults_are_one_line(tmp_path, monkeypatch, capsys):
    path = write(tmp_path)
    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 1.0)
    code = cli.main_wrapper(sweep.main, [str(path), "--out", str(tmp_path / "a"), "--executor", "dask",
                                         "--address", "127.0.0.1:9"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err[-1].startswith("tabjax: error: --address 127.0.0.1:9: no Dask scheduler answered")
    assert not (tmp_path / "a").exists() or not list((tmp_path / "a").iterdir())
    with distributed.LocalCluster(n_workers=0, processes=False, dashboard_address=":0") as empty:
        code = cli.main_wrapper(sweep.main, [str(path), "--out", str(tmp_path / "b"), "--executor", "dask",
                                             "--address", empty.scheduler_address, "--worker-timeout", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and "has no worker (waited 1 s, --worker-timeout)" in err[-1]
    assert not (tmp_path / "b" / "metrics.csv").exists() and not (tmp_path / "b" / ".lock").exists()


@pytest.mark.parametrize("argv,message", [
    (["--workers", "0"], "--workers: must be an integer >= 1, got 0"),
    (["--address", "h:1"], "--address and --workers need --executor dask"),
    (["--workers", "2"], "--address and --workers need --executor dask"),
])
def test_executor_flags_are_checked(tmp_path, capsys, argv, message):
    code = cli.main_wrapper(sweep.main, [str(write(tmp_path)), "--out", str(tmp_path / "o"), *argv])
    assert code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
