"""A sweep's chunks on the workers of a Dask distributed cluster (``tabjax sweep --executor dask``).

Why Dask: its scheduler re-runs a task whose worker died (``distributed.scheduler.allowed-failures``),
its nanny restarts the worker, a worker process lives across tasks (so it keeps its compiled
programs), and a cluster is plain Python processes: ``dask scheduler`` and ``dask worker`` on
each machine, or ``distributed.LocalCluster`` on one. Ray would do the same with a heavier
runtime (its own object store and raylet) than a few hundred chunks of numbers need.

The driver (the ``tabjax sweep`` process) owns the output directory: it takes the lock, submits
the missing chunks, writes each chunk file as its result arrives (so a restarted driver resumes
from them, as a local run does) and merges them into the same files as a local run. A worker
computes a chunk with the same functions as a local run (:func:`tabjax.studies._chunks.compute_chunk`)
and the same per-device program shape, so the files are byte-identical. Every task carries the
driver's fingerprint (tabjax's code, jax, jaxlib and numpy versions) and chunk size; a worker that
runs another tabjax refuses it and the run stops with one line naming the worker.
"""
from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import sys
import time
from pathlib import Path

import jax
import jaxlib
import numpy as np

from tabjax.errors import UsageError
from tabjax._util import progress as report_progress
from tabjax.studies import _run_state as run_state
from tabjax.sim import _batch as batch
from tabjax.studies import _chunks as chunks, _job_units as job_units
from tabjax import _registry as registry
from tabjax import cli

INSTALL_HINT = "pip install 'tabjax[dask]'"
DEFAULT_WORKERS = 2
CONNECT_TIMEOUT_S = 30.0
_COMPILED: dict = {}   # on a worker: (plan digest, layout, share, devices, job index) -> its compiled program
_FINGERPRINT: dict = {}
_PLANS: dict = {}      # on a worker: the plan of the sweep it serves, by digest


class WorkerMismatch(RuntimeError):
    """A worker runs another tabjax (or jax, jaxlib, numpy) than the driver, or another chunk size."""


def fingerprint() -> dict:
    """What a worker must share with the driver for its chunks to be the driver's: the SHA-256 of
    tabjax's source files and the versions of jax, jaxlib and numpy."""
    if not _FINGERPRINT:
        root = Path(__file__).resolve().parents[1]
        h = hashlib.sha256()
        for path in sorted(root.rglob("*.py")):
            h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
        _FINGERPRINT.update(tabjax=h.hexdigest()[:16], jax=jax.__version__, jaxlib=jaxlib.__version__,
                            numpy=np.__version__)
    return dict(_FINGERPRINT)


def _need_distributed():
    try:
        import distributed
    except ImportError:
        raise UsageError(f"--executor dask needs the Dask distributed package: {INSTALL_HINT}") from None
    return distributed


def shippable(plan) -> bytes:
    """The plan and the user's components registered in this process, as cloudpickle bytes; the
    modules loaded from the user's files (which a worker cannot import) go by value, so a worker
    runs the driver's copy of them."""
    import cloudpickle

    for name, module in list(sys.modules.items()):
        if name.startswith(registry.USER_MODULE_PREFIX):
            cloudpickle.register_pickle_by_value(module)
    return cloudpickle.dumps((plan, registry.registered()))


def _plan(shipped: bytes, digest: str):
    if digest not in _PLANS:
        import cloudpickle

        plan, found = cloudpickle.loads(shipped)
        registry.adopt(found)   # the definition names them: register them here as the driver did
        _PLANS.clear()   # one sweep at a time: the previous sweep's arrays go
        _PLANS[digest] = plan
    return _PLANS[digest]


def worker_chunk(shipped: bytes, digest: str, expected: dict, chunk: int, job_index: int, lo: int, hi: int, n_devices,
                 share: bool):
    """On a worker: rows lo..hi of job ``job_index`` of the plan ``shipped`` (:func:`shippable`;
    ``digest``: its definition's). Returns (columns -> arrays, run s, compile s, worker name,
    devices). The worker's compiled programs are kept across chunks."""
    mine = fingerprint()
    if mine != expected:
        field = next(k for k in sorted(set(mine) | set(expected)) if mine.get(k) != expected.get(k))
        raise WorkerMismatch(f"runs {field} {mine.get(field)}, the driver {expected.get(field)}")
    if hi - lo > chunk or lo % chunk:
        raise WorkerMismatch(f"was sent rows {lo}-{hi - 1}, not a chunk of {chunk}")
    cli.configure_process()   # XLA options and 64-bit mode, as in the driver (before the first computation)

    devices = n_devices or len(jax.local_devices())
    mesh = batch.mesh_of(devices) if devices > 1 else None
    plan = _plan(shipped, digest)
    job = plan.jobs[job_index]
    key = (plan.digest, job_units.layout(plan), share, devices, job_index)
    compile_s = 0.0
    if key not in _COMPILED:
        compiled, timing = chunks.compile_jobs(plan, mesh, {job_index}, share=share)
        for index, program in compiled.items():
            _COMPILED[key[:-1] + (index,)] = program
        compile_s = timing["wall_s"]
    start = time.perf_counter()
    out = chunks.compute_chunk(_COMPILED[key], job, lo, hi, chunks.call_rows(plan, mesh))
    name = _worker_name()
    return out, time.perf_counter() - start, compile_s, name, [f"{name} {d}" for d in jax.local_devices()[:devices]]


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):
        return f"pid {os.getpid()}"


class Cluster:
    """A connection to a Dask cluster that runs sweeps' chunks (see the module's text)."""

    def __init__(self, client, address: str, started, worker_timeout_s: float, n_devices=None):
        self.client, self.address, self.started = client, address, started
        self.worker_timeout_s, self.n_devices = worker_timeout_s, n_devices

    @classmethod
    @contextlib.contextmanager
    def connect(cls, address: str | None = None, workers: int | None = None,
                worker_timeout_s: float = chunks.WORKER_TIMEOUT_S, n_devices: int | None = None):
        """The cluster at ``address`` (a scheduler's HOST:PORT or tcp://HOST:PORT), or, without one,
        a cluster of ``workers`` processes started on this machine (each with cores / workers host
        devices) and shut down on exit. UsageError when the scheduler cannot be reached."""
        distributed = _need_distributed()

        for name in ("distributed", "distributed.nanny", "distributed.scheduler", "distributed.worker"):
            logging.getLogger(name).setLevel(logging.ERROR)   # a killed worker is the engine's business
        cluster = None
        with contextlib.ExitStack() as stack:
            if address is None:
                n = workers or DEFAULT_WORKERS
                per_worker = max(1, (os.cpu_count() or 1) // n)
                env = {"XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} "
                                    f"--xla_force_host_platform_device_count={per_worker}".strip()}
                cluster = stack.enter_context(distributed.LocalCluster(
                    n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                    silence_logs=logging.ERROR, env=env))
                address = cluster.scheduler_address
            target = address if "://" in address else f"tcp://{address}"
            try:
                client = stack.enter_context(distributed.Client(target, timeout=CONNECT_TIMEOUT_S))
            except (OSError, TimeoutError) as exc:
                raise UsageError(f"--address {address}: no Dask scheduler answered within "
                                 f"{CONNECT_TIMEOUT_S:g} s ({type(exc).__name__})") from None
            yield cls(client, address, cluster, worker_timeout_s, n_devices)

    def describe(self) -> str:
        workers = len(self.client.scheduler_info().get("workers", {}))
        where = "started here" if self.started is not None else f"at {self.address}"
        return f"a Dask cluster {where} ({workers} worker(s))"

    def run_chunks(self, plan, state: Path, chunk: int, n_devices, progress: bool = True, share: bool = True,
                   bar: bool | None = None):
        """Compute the missing chunks of ``plan`` on the cluster, writing each chunk file into
        ``state`` as it arrives. Returns (timing as :func:`tabjax.studies._chunks.run_chunks`
        returns it, the executor's record for the manifest)."""
        distributed = _need_distributed()
        timing = chunks.RunTiming()
        label_of = {job.index: chunks.program_label(g) for g in chunks.programs(plan, share) for job in g}
        todo, timing.chunks_reused = chunks.missing_chunks(plan, state, chunk)
        record = {"kind": "dask", "address": None if self.started is not None else self.address,
                  "workers_seen": [], "devices": []}
        if not todo:
            return timing, record
        try:
            self.client.wait_for_workers(1, timeout=self.worker_timeout_s)
        except TimeoutError:
            raise UsageError(f"the Dask cluster at {self.address} has no worker "
                             f"(waited {self.worker_timeout_s:g} s, --worker-timeout)") from None
        shipped = self.client.scatter(shippable(plan), broadcast=True, hash=False)
        expected = fingerprint()
        pending = {}
        for order, (job, c, lo, hi) in enumerate(todo):
            future = self.client.submit(worker_chunk, shipped, plan.digest, expected, chunk, job.index, lo, hi,
                                        n_devices or self.n_devices, share, pure=False, priority=-order,
                                        key=f"tabjax-{plan.digest[:12]}-job{job.index:03d}-chunk{c:05d}-{os.getpid()}")
            pending[future] = (job, c, lo, hi)
        on = progress and report_progress.enabled(bar)
        missing = sum(hi - lo for _, _, lo, hi in todo)
        start = last = time.perf_counter()
        workers, devices, failed, n_done = set(), set(), 0, 0
        with report_progress.Progress(plan.total, desc=plan.name, enabled=on, initial=plan.total - missing) as shown:
            while pending:
                done, _ = distributed.wait(list(pending), timeout=self._wait_s(last), return_when="FIRST_COMPLETED")
                if not done:
                    self._stop(pending, f"no chunk finished for {self.worker_timeout_s:g} s (--worker-timeout)")
                for future in done:
                    job, c, lo, hi = pending.pop(future)
                    out, seconds, compile_s, worker, on_devices = self._result(future, pending, job, c)
                    run_state.write_chunk(chunks.chunk_path(state, job.index, c), out)
                    label = label_of[job.index]
                    timing.count(label, job, hi - lo, seconds)
                    if compile_s:
                        timing.compile_s[label] = max(timing.compile_s.get(label, 0.0), compile_s)
                    workers.add(worker)
                    devices.update(on_devices)
                    fails = int(np.count_nonzero(out["status"]))
                    failed, n_done, last = failed + fails, n_done + 1, time.perf_counter()
                    if shown.on:
                        shown.update(hi - lo)
                        shown.set_postfix_str(f"{failed} failed" if failed else "")
                    elif progress:
                        print(chunks.chunk_line(n_done, len(todo), plan, job, lo, hi, seconds, fails, f" on {worker}"),
                              file=sys.stderr, flush=True)
        timing.run_s = time.perf_counter() - start
        timing.compile_wall_s = max(timing.compile_s.values(), default=0.0)
        record["workers_seen"], record["devices"] = sorted(workers), sorted(devices)
        return timing, record

    def _wait_s(self, last: float) -> float:
        return max(0.0, self.worker_timeout_s - (time.perf_counter() - last))

    def _result(self, future, pending, job, c):
        distributed = _need_distributed()
        try:
            return future.result()
        except WorkerMismatch as exc:
            self._stop(pending, f"a worker {exc}: install the driver's tabjax on every worker", resumable=False)
        except distributed.client.FutureCancelledError:
            self._stop(pending, f"chunk {c} of {chunks.chunk_label(job)} was cancelled on the cluster")
        except distributed.KilledWorker as exc:
            self._stop(pending, f"chunk {c} of {chunks.chunk_label(job)} was lost with its worker more often than "
                                f"distributed.scheduler.allowed-failures allows ({exc})")
        except Exception as exc:  # noqa: BLE001 - the worker's error, on one line, the finished chunks kept
            first = (str(exc).strip().splitlines() or [""])[0]
            self._stop(pending, f"chunk {c} of {chunks.chunk_label(job)} failed on its worker: "
                                f"{type(exc).__name__}: {first}")

    def _stop(self, pending, why: str, resumable: bool = True):
        self.client.cancel(list(pending))
        then = "; rerun the same command to resume from the finished chunks" if resumable else ""
        raise UsageError(f"the Dask cluster at {self.address}: {why}{then}")
