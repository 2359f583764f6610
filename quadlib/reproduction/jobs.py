"""The reproduce run as a graph of jobs, executed in parallel on one Dask ``LocalCluster`` (or serially).

A job is one (notebook, profile) pair (:class:`Job`).  Its dependencies are the jobs of the notebooks its
:class:`~quadlib.reproduction.pipeline.NotebookSpec` lists in ``after`` (every profile of them), and with
``profiles_in_order`` the same notebook's run under the previous profile, restricted to the notebooks of this run: with ``--only 05`` notebook 05 reads the ``results/`` already published.

:func:`execute_jobs` drives the graph from the calling process: a job is submitted once every job it waits for
has finished and its outputs are merged (``prepare(job)`` makes its private staging then), the finished jobs'
outcomes are handed to ``finish(job, outcome)`` one at a time in the calling thread, and the first failure
cancels everything still queued or running (the cluster's worker processes are shut down with it, and each
notebook's kernel exits with its worker) before the error is raised.  The cluster is
:func:`quadlib.simulation.studies.engine.dask_client`'s LocalCluster, the same engine as the studies: one
single-threaded worker process per core; at most ``workers`` notebooks are submitted at once, those the most
others wait for first (:attr:`Job.priority`).  A notebook that sends
its own work to the cluster (``NotebookSpec.cluster_parameter``, e.g. notebook 07's study) receives the
scheduler's address and gives its worker slot back while it waits (``distributed.secede``), so its tasks and
the other notebooks share the same cores and the run cannot deadlock even on one worker.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

logger = logging.getLogger(__name__)

#: The profile every notebook runs by default (papermill's PROFILE is passed only when a notebook lists more).
DEFAULT_PROFILE = "as_written"
#: Dask event topic on which the workers announce that a job started.
START_TOPIC = "quadlib-reproduce-start"


@dataclass(frozen=True)
class Job:
    """One notebook run: ``notebook`` (its name) under ``profile``.

    ``key``: ``<notebook>`` for the default profile, ``<notebook>.<profile>`` otherwise (the executed notebook
    and its report are ``reports/<key>.ipynb`` and ``.html``); ``after``: keys of the jobs it waits for;
    ``pass_profile``: whether papermill gets ``PROFILE`` (the notebook lists profiles besides the default);
    ``cluster_parameter``: the parameter receiving the scheduler's address, if the notebook uses the cluster.
    """

    notebook: str
    profile: str = DEFAULT_PROFILE
    after: tuple[str, ...] = ()
    pass_profile: bool = False
    cluster_parameter: str | None = None
    priority: int = field(default=0, compare=False)

    @property
    def key(self) -> str:
        return self.notebook if self.profile == DEFAULT_PROFILE else f"{self.notebook}.{self.profile}"


def plan_jobs(specs: Sequence, selected: Sequence) -> list[Job]:
    """The jobs of the notebooks ``selected`` (``NotebookSpec``s) in a dependency order.

    ``specs``: every known notebook (to check ``after`` names).  Raises ``ValueError`` for an ``after`` naming
    no notebook, a notebook waiting for itself, or a cycle.  Dependencies outside ``selected`` are dropped.
    """
    known = {s.name for s in specs}
    chosen = {s.name: s for s in selected}
    for spec in specs:
        for dep in spec.after:
            if dep not in known:
                raise ValueError(f"NotebookSpec {spec.name!r}: after names {dep!r}, which is no notebook; "
                                 f"known: {sorted(known)}")
            if dep == spec.name:
                raise ValueError(f"NotebookSpec {spec.name!r}: after names the notebook itself")
    jobs_of = {name: [Job(name, p, pass_profile=spec.profiles != (DEFAULT_PROFILE,),
                          cluster_parameter=spec.cluster_parameter) for p in spec.profiles]
               for name, spec in chosen.items()}
    ordered, state = [], {}

    def visit(name: str, path: tuple[str, ...]) -> None:
        if state.get(name) == "done":
            return
        if state.get(name) == "visiting":
            raise ValueError(f"the notebooks' after dependencies form a cycle: {' -> '.join(path + (name,))}")
        state[name] = "visiting"
        for dep in chosen[name].after:
            if dep in chosen:
                visit(dep, path + (name,))
        state[name] = "done"
        ordered.append(name)

    for name in chosen:
        visit(name, ())
    waits = {name: tuple(j.key for dep in chosen[name].after if dep in chosen for j in jobs_of[dep])
             for name in chosen}
    dependents = {name: 0 for name in chosen}         # how many notebooks wait (transitively) for each one
    for name in ordered:
        for other in ordered:
            if _depends(chosen, other, name):
                dependents[name] += 1
    # a higher priority runs first: the notebooks others wait for, then the selection's order
    index = {name: i for i, name in enumerate(chosen)}
    def own_previous(name: str, i: int) -> tuple[str, ...]:     # NotebookSpec.profiles_in_order
        return (jobs_of[name][i - 1].key,) if i and chosen[name].profiles_in_order else ()

    return [Job(j.notebook, j.profile, waits[name] + own_previous(name, i), j.pass_profile, j.cluster_parameter,
                priority=100 * dependents[name] - index[name])
            for name in ordered for i, j in enumerate(jobs_of[name])]


def _depends(chosen: dict, name: str, on: str) -> bool:
    """Whether notebook ``name`` waits, directly or not, for ``on`` (within ``chosen``)."""
    stack, seen = [name], set()
    while stack:
        for dep in chosen[stack.pop()].after:
            if dep == on:
                return True
            if dep in chosen and dep not in seen:
                seen.add(dep)
                stack.append(dep)
    return False


def _ready(jobs: list[Job], done: set[str], started: set[str]) -> list[Job]:
    return [j for j in jobs if j.key not in started and all(k in done for k in j.after)]


def execute_jobs(jobs: list[Job], prepare: Callable[[Job], tuple], finish: Callable[[Job, dict], None],
                 task: Callable, workers: int | None = None, serial: bool = False) -> None:
    """Run ``task(job, *prepare(job), scheduler=address_or_None)`` for every job, dependencies first.

    ``serial``: one after another in this process (no cluster; for debugging).  Otherwise on a fresh
    LocalCluster of ``workers`` processes (default: the usable cores).  ``task`` returns an outcome dict,
    given to ``finish`` in this thread; the first exception of a task (or of ``finish``) cancels the rest and
    is raised.
    """
    if serial:
        done: set[str] = set()
        for job in jobs:
            logger.info("%s: started", job.key)
            finish(job, task(job, *prepare(job), scheduler=None))
            done.add(job.key)
        return
    from distributed import wait

    from quadlib.simulation.studies.engine import dashboard_of, dask_client

    t0 = time.perf_counter()
    with dask_client(scheduler="", n_workers=workers) as client:   # "": a LocalCluster, never $QUADLIB_DASK_...
        n = len(client.nthreads())
        logger.info("%d job(s) on a LocalCluster of %d worker(s); Dask dashboard: %s", len(jobs), n,
                    dashboard_of(client, local=True))
        client.subscribe_topic(START_TOPIC, lambda event: logger.info("%s: started", event[1]))
        address = client.scheduler.address
        done, started, running = set(), set(), {}
        try:
            while len(done) < len(jobs):
                for job in sorted(_ready(jobs, done, started), key=lambda j: -j.priority):
                    busy = sum(j.cluster_parameter is None for j in running.values())
                    if job.cluster_parameter is None and busy >= n:
                        continue                      # at most one notebook per worker, the highest priority first
                    args = prepare(job)
                    started.add(job.key)
                    running[client.submit(task, job, *args, scheduler=address, key=f"notebook-{job.key}",
                                          priority=job.priority, pure=False)] = job
                if not running:                       # cannot happen for a plan from plan_jobs
                    raise RuntimeError(f"no job can start; waiting: {sorted(set(j.key for j in jobs) - done)}")
                finished, _ = wait(list(running), return_when="FIRST_COMPLETED")
                for future in finished:
                    job = running.pop(future)
                    finish(job, future.result())          # raises the task's exception (NotebookExecutionError)
                    done.add(job.key)
                    future.release()
        except BaseException:
            if running:
                client.cancel(list(running), force=True)
                logger.warning("cancelled %d job(s) still queued or running: %s", len(running),
                               ", ".join(sorted(j.key for j in running.values())))
            raise
        finally:
            client.unsubscribe_topic(START_TOPIC)
    logger.info("%d job(s) done in %.1f s of wall time", len(jobs), time.perf_counter() - t0)


def announce_start(job: Job) -> None:
    """Called by a task on its worker: the calling process logs the job's start (Dask event)."""
    try:
        from distributed import get_worker

        get_worker().log_event(START_TOPIC, job.key)
    except ValueError:   # not on a Dask worker (serial run)
        pass
