"""Step 1 (paper Sec. IV-A, trajectory optimisation) spread over a Dask cluster.

Run:
    python train.py collect --cluster local:2                # a LocalCluster: 2 worker processes here
    python train.py collect --cluster tcp://10.0.0.5:8786    # a running scheduler and its workers
    python train.py collect --robot fr3 --cluster local:2    # the FR3's throws

The unit of work is the sequential path's: one task, all of its runs in one Adam batch
(``collect.collect_task``), deterministic given the settings and the task's index. The robot
travels in the settings by name (``CollectConfig.robot``); each worker takes its description
from its own checkout's ``robots.py``. Units go to
Dask's distributed scheduler; the client writes each result to ``<workdir>/units`` as it
arrives (atomically), so a crash of the client, the scheduler or a worker loses only the units
in flight, and the next run skips every finished one. When a worker dies mid-unit, the
scheduler runs the unit again on another worker (a nanny, if any, restarts the dead one).
Since a unit is a pure function of (settings, task), the dataset is the same, bit for bit
(``trajopt.ThrowDataset.digest``), whatever the placement, the order of completion or the
retries, as long as every worker has the same hardware and software (another CPU may round
differently).

Workers must import this project: start them from the same checkout (or image), e.g.
``PYTHONPATH=/path/to/dmmp-throw dask worker tcp://HOST:8786 --nthreads 1``. The scheduler
need not: a plain ``dask scheduler`` (Dask, Torch) will do, since what it unpickles names no
module of this project (:func:`_on_worker`). One thread per worker: a unit already keeps a
core busy, so use one worker process per core.

Dask is imported only here, and only by ``train.py collect --cluster``; the default
in-process path does not need it. Units: s.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
from typing import Callable

import trajopt
from collect import CollectConfig, Log, Progress, collect_task, pending, task_grid, unit_path

ACCEPTED = "local:N (N >= 1 worker processes on this machine) or tcp://HOST:PORT (a running scheduler)"


@dataclasses.dataclass(frozen=True)
class ClusterAddress:
    """Where the units run: ``local`` (``workers`` processes here) or a scheduler at ``url``."""

    kind: str  # "local" or "tcp"
    workers: int = 0  # for "local"
    url: str = ""  # for "tcp"

    def __str__(self) -> str:
        return f"local:{self.workers}" if self.kind == "local" else self.url


class ClusterError(ValueError):
    """The cluster could not be reached or a unit could not be run; names the address."""


def parse_address(text: str) -> ClusterAddress:
    """'local:N' or 'tcp://HOST:PORT' -> :class:`ClusterAddress`; a ``ValueError`` naming the
    accepted forms for anything else."""
    if text.startswith("local:"):
        try:
            n = int(text[len("local:"):])
        except ValueError:
            n = 0
        if n >= 1:
            return ClusterAddress("local", workers=n)
    elif text.startswith("tcp://"):
        host, _, port = text[len("tcp://"):].rpartition(":")
        if host and port.isdigit() and 0 < int(port) < 65536:
            return ClusterAddress("tcp", url=text)
    raise ValueError(f"--cluster {text!r}: not a cluster address; accepted: {ACCEPTED}")


class _Connection:
    """A Dask client on ``address`` (and the LocalCluster it started, for ``local:N``)."""

    def __init__(self, address: ClusterAddress, timeout: float) -> None:
        import logging

        from distributed import Client, LocalCluster

        self.cluster = None
        if address.kind == "local":
            # processes=True: each worker its own interpreter (the GIL would serialise threads);
            # one thread each, so a worker runs one unit at a time on one core. Dask's sampling
            # profiler (every 10 ms, holding the GIL) slowed a unit by 9 %: off for our workers.
            import dask

            with dask.config.set({"distributed.worker.profile.enabled": False}):
                self.cluster = LocalCluster(n_workers=address.workers, threads_per_worker=1, processes=True,
                                            dashboard_address=None, silence_logs=logging.ERROR)
            self.client = Client(self.cluster, timeout=timeout)
            return
        # Client's own timeout covers a closed port, not a listener that is not a scheduler (its
        # handshake waits for ever): our own deadline covers both.
        result: dict = {}

        def connect():
            try:
                result["client"] = Client(address.url, timeout=timeout)
            except Exception as exc:  # reported below, with the address
                result["error"] = exc

        worker = threading.Thread(target=connect, daemon=True)
        worker.start()
        worker.join(timeout + 2.0)
        if "client" not in result:
            exc = result.get("error")
            why = f"{type(exc).__name__}: {exc}" if exc is not None else "no Dask handshake"
            raise ClusterError(f"cannot reach a Dask scheduler at {address.url} within {timeout:g} s "
                               f"({why}). Start one with `dask scheduler` and pass its address; "
                               f"accepted: {ACCEPTED}")
        self.client = result["client"]

    def workers(self) -> int:
        """How many workers the scheduler has now."""
        return len(self.client.scheduler_info(n_workers=-1).get("workers", {}))

    def close(self) -> None:
        """Close the client (and the LocalCluster this connection started)."""
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


_ONE_AT_A_TIME = threading.Lock()  # a worker with several threads still runs one unit at a time


@functools.cache  # once per worker process
def _tune_worker() -> None:
    """Undo what slows a unit down in a Dask worker process (measured: 1.8x on one unit).

    Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536. Setting it turns off glibc's
    dynamic mmap threshold, so every tensor above 128 KiB is mapped and unmapped again on each
    allocation. Put large thresholds back (glibc only; elsewhere nothing to undo).
    """
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return
    m_trim_threshold, m_mmap_threshold = -1, -3  # glibc's mallopt parameters
    libc.mallopt(m_mmap_threshold, 32 << 20)
    libc.mallopt(m_trim_threshold, 256 << 20)


def run_unit(task_index: int, settings: dict) -> trajopt.ThrowDataset:
    """On a worker: ``collect.collect_task`` for task ``task_index`` of ``CollectConfig(**settings)``.

    The settings travel as a dict: the scheduler unpickles the task's arguments, and it cannot
    import ``collect`` to rebuild a ``CollectConfig``.
    """
    cfg = CollectConfig(**settings)
    _tune_worker()
    with _ONE_AT_A_TIME:
        return collect_task(task_index, task_grid(cfg)[task_index], cfg, log=lambda *a, **k: None)


def _on_worker() -> Callable[[int, dict], trajopt.ThrowDataset]:
    """:func:`run_unit`, as a function that unpickles where this project cannot be imported.

    Dask's scheduler unpickles the task graph (since distributed 2023.4, dask/distributed#7564),
    and a module-level function pickles by reference: submitting ``run_unit`` itself would make
    the scheduler import ``cluster``, and a plain ``dask scheduler`` fails ("Error during
    deserialization of the task graph"). A local function cannot be pickled by reference, so
    Dask pickles the graph with cloudpickle, which stores this one by value: its code names no
    module, and it imports ``cluster`` only when it runs, on a worker.
    """
    def run(task_index: int, settings: dict):
        import cluster

        return cluster.run_unit(task_index, settings)

    return run


def collect(cfg: CollectConfig, workdir: str, address: ClusterAddress, log: Log = print,
            timeout: float = 5.0) -> None:
    """Run every unit of ``cfg`` that has no file in ``workdir`` on the cluster at ``address``,
    writing each as it arrives. Then ``collect.merge`` gives the same dataset as the sequential
    ``collect.collect``."""
    from distributed import as_completed

    done, todo = pending(cfg, workdir)
    if not todo:
        log(f"collect: all {len(done)} tasks already done in {workdir}", flush=True)
        return
    conn = _Connection(address, timeout)
    try:
        workers = conn.workers()
        log(f"collect: {len(done) + len(todo)} tasks of the {cfg.robot}, {len(done)} already done, "
            f"{cfg.runs_per_task} runs each, on the Dask cluster {address} ({workers} workers now), "
            f"into {workdir}", flush=True)
        if workers == 0:
            log("collect: the scheduler has no workers yet; the units wait until one joins", flush=True)
        settings = dataclasses.asdict(cfg)
        token = unit_token(settings)
        run = _on_worker()
        futures = {conn.client.submit(run, i, settings, key=f"dmmp-collect-{token}-task{i:03d}",
                                      retries=1): i for i in todo}
        progress = Progress(cfg, len(done), len(todo), log)
        failed = {}
        for future in as_completed(futures):
            i = futures.pop(future)
            try:
                unit = future.result()
            except Exception as exc:  # keep collecting: every unit that finishes is kept
                failed[i] = f"{type(exc).__name__}: {exc}"
                log(f"collect: task {i} failed on the cluster ({failed[i]}); the others go on", flush=True)
                continue
            unit.save(unit_path(workdir, i))
            future.release()
            progress.unit(i, unit)
        if failed:
            first = next(iter(failed.items()))
            raise ClusterError(f"{len(failed)} task(s) failed on the cluster {address}: "
                               f"{sorted(failed)} (task {first[0]}: {first[1]}); the "
                               f"{progress.finished} units that finished are kept in {workdir}/units, "
                               "and a rerun runs only the missing ones")
    finally:
        conn.close()


def unit_token(settings: dict) -> str:
    """A short hash of the collection settings: the scheduler's key of a unit is (settings, task),
    so two clients asking for the same unit share one computation."""
    import hashlib

    return hashlib.sha256(repr(sorted(settings.items())).encode()).hexdigest()[:12]
