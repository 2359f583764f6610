"""Executing a study on Dask: a ``LocalCluster`` by default, or an existing cluster, through the same code.

:func:`dask_client` yields a ``distributed.Client``: connected to the scheduler given (``tcp://host:8786``,
or the environment variable :data:`SCHEDULER_ENV`), with a short connect timeout so that an unreachable
address is a clear :class:`SchedulerUnreachableError` within seconds; otherwise on a fresh ``LocalCluster``
with one single-threaded worker PROCESS per usable core and the BLAS/OpenMP thread counts of every worker set
to 1 (:data:`WORKER_ENV`), so CasADi and NumPy do not oversubscribe the cores.

:func:`run_study` opens the study's Parquet store (:mod:`quadlib.simulation.studies.store`), submits every
run not stored yet as one task (:func:`quadlib.simulation.studies.kinds.execute_run`, the run kind object
shipped with it), collects the results as they complete (progress bar: ``tqdm.auto``, a widget in a
notebook), and writes them partition by partition.  A run that raises is a row with ``success=False``; a task
the CLUSTER loses (a worker killed, a package missing on a worker) is not stored and is retried by the next
rerun.  An interruption (Ctrl-C, an exception) writes the rows already received, cancels the rest and leaves
a consistent store.
"""
from __future__ import annotations

import contextlib
import importlib.util
import logging
import os
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

from quadlib.core.validate import positive, positive_int
from quadlib.simulation.studies.design import StudyDefinition
from quadlib.simulation.studies.kinds import RunRecord, execute_run
from quadlib.simulation.studies.store import StudyStore, check_store, stored_run_ids

log = logging.getLogger(__name__)

#: Environment variable naming the scheduler of an existing Dask cluster (``tcp://host:8786``).
SCHEDULER_ENV = "QUADLIB_DASK_SCHEDULER"
#: Seconds to wait for an existing scheduler before giving up.
CONNECT_TIMEOUT_S = 5.0
#: Thread counts of every LocalCluster worker process (one single-threaded process per core).
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "VECLIB_MAXIMUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1"}
#: Default partition size: rows are written every ``FLUSH_ROWS`` results or every ``FLUSH_SECONDS``.
FLUSH_ROWS = 25
FLUSH_SECONDS = 30.0


class SchedulerUnreachableError(ValueError):
    """The Dask scheduler given does not answer (the message names the address)."""


def usable_cores() -> int:
    """Cores this process may run on (the affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def dashboard_available() -> bool:
    """The Dask dashboard needs bokeh (``pip install 'quadlib[dashboard]'``)."""
    return importlib.util.find_spec("bokeh") is not None


def scheduler_address(scheduler: str | None = None) -> str | None:
    """The scheduler to use: ``scheduler``, else :data:`SCHEDULER_ENV`, else ``None`` (a LocalCluster)."""
    address = scheduler if scheduler is not None else os.environ.get(SCHEDULER_ENV, "")
    if not isinstance(address, str):
        raise ValueError(f"scheduler must be an address string such as 'tcp://host:8786', got {address!r}")
    return address.strip() or None


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, n_workers: int | None = None,
                connect_timeout: float = CONNECT_TIMEOUT_S, dashboard_address: str | None = ":8787") -> Iterator:
    """A ``distributed.Client`` on the scheduler given (see :func:`scheduler_address`) or on a new LocalCluster
    of ``n_workers`` (default: :func:`usable_cores`) single-threaded worker processes; closed on exit (the
    LocalCluster too, an existing cluster is left running).  ``dashboard_address`` of the LocalCluster: the
    conventional ``':8787'`` (another free port if taken), ``':0'`` any free port, ``None`` no dashboard (the
    scheduler's HTTP server still takes 8787 or another port); without bokeh there is no dashboard anyway."""
    from distributed import Client, LocalCluster

    address = scheduler_address(scheduler)
    timeout = positive("connect_timeout", connect_timeout)
    if address is not None:
        if n_workers is not None:
            log.warning("n_workers=%s ignored: the cluster at %s has its own workers", n_workers, address)
        try:
            client = Client(address, timeout=timeout)
        except ValueError as exc:
            raise ValueError(f"scheduler address {address!r} is not valid: {exc}") from None
        except (OSError, TimeoutError) as exc:
            raise SchedulerUnreachableError(f"cannot reach the Dask scheduler at {address!r} within {timeout:g} s "
                                            f"({exc}); start it with 'dask scheduler' or check the address "
                                            f"(--scheduler / {SCHEDULER_ENV})") from None
        try:
            yield client
        finally:
            client.close()
        return
    n = usable_cores() if n_workers is None else positive_int("n_workers", n_workers)
    dashboard = dashboard_address if dashboard_available() else None
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, env=dict(WORKER_ENV),
                           dashboard_address=dashboard, silence_logs=logging.WARNING)
    try:
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
    finally:
        cluster.close()


def dashboard_of(client, local: bool) -> str:
    """The dashboard address of ``client``'s scheduler, or why there is none.  A LocalCluster (``local``) has
    a dashboard only where bokeh is installed; an existing cluster's scheduler decides for itself."""
    if local and not dashboard_available():
        return "unavailable (bokeh is not installed: pip install 'quadlib[dashboard]')"
    if "dashboard" in client.scheduler_info(n_workers=1).get("services", {}):
        return client.dashboard_link
    return "unavailable (the scheduler serves no dashboard)"


@dataclass
class StudyReport:
    """What :func:`run_study` did.  ``compute_s``: first submission to last result [s]; ``wall_s``: the
    whole call (cluster start included) [s]."""

    name: str
    store: Path
    definition_hash: str
    n_runs: int
    n_already_stored: int
    n_executed: int
    n_failed: int
    n_lost: int
    scheduler: str | None
    n_workers: int
    dashboard: str | None
    compute_s: float
    wall_s: float

    @property
    def complete(self) -> bool:
        """Every run of the design is stored."""
        return self.n_already_stored + self.n_executed == self.n_runs

    def summary(self) -> str:
        rate = f", {self.n_executed / self.compute_s:.2f} runs/s" if self.n_executed and self.compute_s > 0 else ""
        return (f"study {self.name}: {self.n_runs} runs, {self.n_already_stored} already stored, "
                f"{self.n_executed} executed ({self.n_failed} failed, {self.n_lost} lost by the cluster) on "
                f"{self.n_workers} workers in {self.wall_s:.1f} s{rate}; store {self.store}")


def default_store(definition: StudyDefinition) -> Path:
    """``results/studies/<study name>/``."""
    from quadlib.core.paths import RESULTS_DIR

    return RESULTS_DIR / "studies" / definition.name


def run_study(definition: StudyDefinition, output: str | Path | None = None, *, scheduler: str | None = None,
              client=None, n_workers: int | None = None, progress: bool = True, flush_rows: int = FLUSH_ROWS,
              flush_seconds: float = FLUSH_SECONDS, connect_timeout: float = CONNECT_TIMEOUT_S,
              dashboard_address: str | None = ":8787",
              on_record: Callable[[RunRecord], None] | None = None) -> StudyReport:
    """Run every run of ``definition`` that ``output`` (default :func:`default_store`) does not hold yet.

    ``client``: an existing ``distributed.Client`` to use (else :func:`dask_client` with ``scheduler``,
    ``n_workers``, ``connect_timeout``, ``dashboard_address``).  ``on_record(record)`` is called for every
    result received, before it is written.  Returns a :class:`StudyReport`.
    """
    from distributed import as_completed

    if not isinstance(definition, StudyDefinition):
        raise ValueError(f"definition must be a StudyDefinition, got {type(definition).__name__}")
    flush_rows = positive_int("flush_rows", flush_rows)
    flush_seconds = positive("flush_seconds", flush_seconds)
    started = time.perf_counter()
    kind, runs = definition.kind, definition.runs()
    path = Path(output) if output is not None else default_store(definition)
    stored = stored_run_ids(path) if check_store(path, definition) else set()   # refuses a foreign store early
    report = StudyReport(definition.name, path, definition.definition_hash, len(runs), 0, 0, 0, 0,
                         scheduler_address(scheduler) if client is None else str(client.scheduler.address), 0, None,
                         0.0, 0.0)
    if all(r.run_id in stored for r in runs):
        log.info("study %s: all %d runs already stored in %s", definition.name, len(runs), path)
        report.n_already_stored = len(runs)
        report.wall_s = time.perf_counter() - started
        return report
    context = contextlib.nullcontext(client) if client is not None else dask_client(
        scheduler, n_workers, connect_timeout, dashboard_address)
    with context as c, StudyStore.open(path, definition) as store:    # connected first: a failure creates nothing
        stored = store.stored_run_ids()
        todo = [r for r in runs if r.run_id not in stored]
        report.n_already_stored = len(runs) - len(todo)
        report.n_workers = len(c.nthreads())
        report.dashboard = dashboard_of(c, local=client is None and report.scheduler is None)
        log.info("study %s: %d runs to do (%d stored) on %s, %d workers; Dask dashboard: %s", definition.name,
                 len(todo), report.n_already_stored, report.scheduler or "a LocalCluster", report.n_workers,
                 report.dashboard)
        if report.n_workers == 0:
            log.warning("the scheduler has no workers yet: the runs wait until a 'dask worker' connects")
        _collect(c, as_completed, definition, kind, todo, store, report, progress, flush_rows, flush_seconds,
                 on_record)
    report.wall_s = time.perf_counter() - started
    log.info("%s", report.summary())
    return report


def _collect(client, as_completed, definition, kind, todo, store, report, progress, flush_rows, flush_seconds,
             on_record) -> None:
    """Submit ``todo``, receive the results as they complete, write them partition by partition."""
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=report.n_runs, initial=report.n_already_stored, desc=f"study {definition.name}",
                   unit="run")
    t0 = time.perf_counter()
    attempt = uuid.uuid4().hex[:8]               # keys never collide with cancelled tasks of an interrupted attempt
    futures = [client.submit(execute_run, kind, r.run_id, r.factors, r.seed, definition.keep_series,
                             key=f"quadlib-run-{r.run_id}-{attempt}") for r in todo]
    buffer: list[RunRecord] = []
    received: set = set()
    last_flush = time.perf_counter()
    try:
        for future in as_completed(futures):
            received.add(future.key)
            if future.status != "finished":                 # the task itself failed: a worker died, a package
                report.n_lost += 1                           # is missing there, the task was cancelled ...
                log.warning("run %s lost by the cluster (%s; not stored, retried by the next rerun): %r", future.key,
                            future.status, future.exception() if future.status == "error" else None)
            else:
                record = future.result()
                buffer.append(record)
                report.n_executed += 1
                report.n_failed += not record.row["success"]
                if not record.row["success"]:
                    log.info("run %s failed: %s", record.row["run_id"], record.row["error"] or record.row["outcome"])
                if on_record is not None:
                    on_record(record)
            future.release()
            if bar is not None:
                bar.update(1)
            if len(buffer) >= flush_rows or (buffer and time.perf_counter() - last_flush >= flush_seconds):
                store.write_partition(buffer)
                buffer, last_flush = [], time.perf_counter()
        report.compute_s = time.perf_counter() - t0
    finally:
        store.write_partition(buffer)                   # what was received is kept, whatever stopped us
        pending = [f for f in futures if f.key not in received]
        if pending:
            client.cancel(pending)
            log.warning("study %s interrupted: %d runs not done; rerun to continue", definition.name, len(pending))
        if bar is not None:
            bar.close()
