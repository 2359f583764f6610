"""Notebook pipeline: execute the numbered notebooks with papermill, convert them to offline HTML, index them.

``python -m quadlib reproduce`` (what ``make reproduce`` runs) executes every notebook in full mode; the
figures go to ``figures/``, the tables to ``results/``, executed notebooks and their HTML to ``reports/``.
``--quick`` runs the same notebooks in quick mode and, unless told otherwise, writes everything under
``reports/quick/`` so that a smoke run never overwrites the committed full-mode figures and tables.
Relative folders are taken relative to the caller's working directory.

The notebooks run as jobs, one per (notebook, profile), in parallel on one Dask ``LocalCluster``
(:mod:`quadlib.reproduction.jobs`; ``serial=True`` runs them one after another in this process): a job starts
once the notebooks it reads from (``NotebookSpec.after``) have finished.

Results are never half-written (:mod:`quadlib.reproduction.publish`): one run at a time per output folder,
every job writes into its own private staging copy of ``figures/`` and ``results/`` (so each notebook's
written files are known exactly, whatever runs beside it), its files are merged into the run's staging when it
succeeds, and only when every job has succeeded are the staged files moved into place.  A failed job cancels
the others and nothing is published.  The executed notebooks and reports show the final paths.
Kernels are the venv's ``quadlib`` kernel (:mod:`quadlib.reproduction.kernel`); the HTML is made by
:mod:`quadlib.reproduction.offline_html`, the index by :mod:`quadlib.reproduction.index_page`.
"""
from __future__ import annotations

import logging
import os
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Sequence

from quadlib.core.paths import NOTEBOOKS_DIR, REPO_ROOT, REPORTS_DIR
from quadlib.core.validate import positive_int
from quadlib.reproduction import index_page, jobs, publish
from quadlib.reproduction.kernel import KERNEL_NAME, ensure_kernel, pipeline_kernel_manager
from quadlib.reproduction.offline_html import to_html

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class NotebookSpec:
    """A numbered notebook, its one-line summary, and the figures/tables it must produce.

    ``profiles``: the profiles it runs under (one job each; a notebook listing any besides
    ``"as_written"`` gets papermill's ``PROFILE`` and must declare it); ``after``: the notebooks whose
    ``results/`` it reads (it starts once they have finished); ``cluster_parameter``: the parameter that
    receives the pipeline's Dask scheduler address, for a notebook sending its own tasks to the cluster.
    ``figures``/``results`` are what the ``as_written`` run writes; ``other_outputs`` holds, per other
    profile, ``(profile, figures, results)`` when that run writes other files (it writes them under
    ``figures/<profile>/`` and ``results/<profile>/``, :func:`quadlib.reproduction.profiles.output_dirs`);
    ``profiles_in_order``: each profile's run waits for the previous profile's run of the same notebook
    (notebook 02's ``as_run`` run scores the gains the ``as_written`` run has just tuned).
    """

    name: str
    summary: str
    figures: tuple[str, ...] = ()
    results: tuple[str, ...] = ()
    profiles: tuple[str, ...] = (jobs.DEFAULT_PROFILE,)
    after: tuple[str, ...] = ()
    cluster_parameter: str | None = None
    other_outputs: tuple[tuple[str, tuple[str, ...], tuple[str, ...]], ...] = ()
    profiles_in_order: bool = False

    def outputs(self, profile: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """``(figures, results)`` the run under ``profile`` writes (names inside that profile's folders)."""
        if profile not in self.profiles:
            raise ValueError(f"notebook {self.name} does not run under profile {profile!r}; it runs under "
                             f"{self.profiles}")
        for other, figures, results in self.other_outputs:
            if other == profile:
                return figures, results
        return self.figures, self.results

    def __post_init__(self) -> None:
        if not self.profiles or len(set(self.profiles)) != len(self.profiles) or not all(
                isinstance(p, str) and p.isidentifier() for p in self.profiles):
            raise ValueError(f"NotebookSpec {self.name!r}: profiles must be distinct names such as "
                             f"('as_written', 'as_run'), got {self.profiles!r}")
        for entry in self.other_outputs:
            if len(entry) != 3 or entry[0] not in self.profiles[1:]:
                raise ValueError(f"NotebookSpec {self.name!r}: other_outputs entries are (profile, figures, "
                                 f"results) for one of its other profiles {self.profiles[1:]}, got {entry!r}")
        if isinstance(self.after, str):
            raise ValueError(f"NotebookSpec {self.name!r}: after must be a tuple of notebook names, "
                             f"got the text {self.after!r}")


def _figs(*numbers: str) -> tuple[str, ...]:
    return tuple("fig_" + n.replace(".", "_") + ".png" for n in numbers)


#: The two profiles of the thesis's notebooks (:mod:`quadlib.reproduction.profiles`).
AS_WRITTEN_AND_AS_RUN = (jobs.DEFAULT_PROFILE, "as_run")
#: Tables notebook 04 writes under both profiles (with the metric candidates' scores, ``scores_<table>.json``).
EKF_TABLES = ("table_4_5_full_state.json", "table_4_5_full_state.md", "table_4_6_ekf.json", "table_4_6_ekf.md",
              "transient_metrics.json", "scores_table_4_5_full_state.json", "scores_table_4_6_ekf.json")
#: Tables notebook 05 writes under both profiles (follower F1, and F2 in ``*_f2.json``).
FORMATION_TABLES = ("table_5_1_follower_pd.json", "table_5_1_follower_pd.md", "table_5_2_follower_nmpc.json",
                    "table_5_3_follower_full_state.json", "table_5_3_follower_full_state.md",
                    "table_5_3_follower_full_state_f2.json", "table_5_4_follower_ekf.json",
                    "table_5_4_follower_ekf.md", "table_5_4_follower_ekf_f2.json", "formation_summary.json",
                    "chapter_5_scenario.json", "scores_table_5_3_follower_full_state.json",
                    "scores_table_5_4_follower_ekf.json")

NOTEBOOKS = (
    NotebookSpec("01_quadrotor_model", "Model (3.30), frames, hover equilibrium, open-loop checks, "
                                       "controllability/observability at hover.",
                 _figs("nb01_open_loop"), ("model_checks.json", "table_4_2_model.json")),
    NotebookSpec("02_ga_pd", "Cascade PD tuned by the genetic algorithm: Table 4.3 and Figures 4.6-4.9.",
                 _figs("4.6", "4.7", "4.8", "4.9", "nb02_ga_history"),
                 ("table_4_3_leader_pd.json", "table_4_3_leader_pd.md", "chapter_4_scenario.json"),
                 profiles=AS_WRITTEN_AND_AS_RUN, profiles_in_order=True,
                 other_outputs=(("as_run", _figs("4.6", "4.7", "4.8", "4.9"),     # the thesis's gains, no GA run
                                 ("table_4_3_leader_pd.json", "table_4_3_leader_pd.md", "chapter_4_scenario.json")),)),
    NotebookSpec("03_nmpc", "Multiple-shooting NMPC with CasADi: Table 4.4 settings, Figures 4.15-4.18, "
                            "solve-time statistics, solver backends.",
                 _figs("4.15", "4.16", "4.17", "4.18"), ("table_4_4_leader_nmpc.json", "nmpc_timing.json"),
                 profiles=AS_WRITTEN_AND_AS_RUN,
                 other_outputs=(("as_run", _figs("4.15", "4.16", "4.17", "4.18"), ("table_4_4_leader_nmpc.json",)),)),
    NotebookSpec("04_ekf", "EKF-based PD and NMPC: Figures 4.10-4.14 and 4.19-4.23, Tables 4.5 and 4.6.",
                 _figs("4.10", "4.11", "4.12", "4.13", "4.14", "4.19", "4.20", "4.21", "4.22", "4.23",
                       "nb04_pd_estimation", "nb04_nmpc_estimation", "nb04_faults"),
                 EKF_TABLES + ("eq_4_79_ekf.json", "ekf_estimation.json", "table_4_5_pd_thesis_gains.json"),
                 profiles=AS_WRITTEN_AND_AS_RUN,
                 other_outputs=(("as_run", _figs("4.10", "4.11", "4.12", "4.13", "4.14", "4.19", "4.20", "4.21",
                                                 "4.22", "4.23", "nb04_pd_estimation", "nb04_nmpc_estimation"),
                                 EKF_TABLES + ("eq_4_79_ekf.json", "ekf_estimation.json",
                                               "backend_difference.json")),),
                 # Table 4.3's gains (02) and the NMPC closed loop 03 caches (results/cache/nmpc_full_state.npz)
                 after=("02_ga_pd", "03_nmpc")),
    NotebookSpec("05_formation", "Leader-follower V formation: Lyapunov formation controller, follower PD "
                                 "and prediction-based NMPC, Figures 5.4-5.26, Tables 5.1, 5.3, 5.4.",
                 _figs(*[f"5.{n}" for n in range(4, 27)], "nb05_formation_top_view"),
                 FORMATION_TABLES + ("prediction_ablation.json", "prediction_ablation.md"),
                 profiles=AS_WRITTEN_AND_AS_RUN,
                 other_outputs=(("as_run", _figs(*[f"5.{n}" for n in range(4, 27)], "nb05_formation_top_view"),
                                 FORMATION_TABLES),),
                 after=("02_ga_pd",)),                       # the leader's gains, results/table_4_3_leader_pd.json
    NotebookSpec("07_robustness", "Monte Carlo robustness study on Dask: wind, plant mismatch, sensor quality, "
                                  "link loss; where PD and NMPC break; the thesis's claims under disturbance.",
                 _figs("nb07_success_rate", "nb07_formation_error"), ("robustness.json", "robustness.md"),
                 cluster_parameter="SCHEDULER"),              # its study runs on the pipeline's cluster
    NotebookSpec("08_swarm", "Beyond the thesis: shape schedules in 3D, collision avoidance between followers, "
                             "leader loss and election, a 20-follower formation, an animation.",
                 _figs("nb08_shapes", "nb08_shapes_3d", "nb08_swap_distance", "nb08_swap_paths", "nb08_leader_failure",
                       "nb08_leader_link_loss", "nb08_swarm_shapes", "nb08_swarm", "nb08_swarm_distance"),
                 ("swarm.json", "swarm.md")),
    NotebookSpec("06_reproduction_report", "Every thesis table cell and claim beside ours, both profiles, with "
                                           "PASS/FAIL.",
                 (), ("reproduction.md", "reproduction.json", "figures_index.json", "profiles.md"),
                 after=("01_quadrotor_model", "02_ga_pd", "03_nmpc", "04_ekf", "05_formation", "07_robustness",
                         "08_swarm")),
)
#: Seconds a single cell may run before the execution fails (a hung cell must not hang CI).
CELL_TIMEOUT_FULL = 3600
CELL_TIMEOUT_QUICK = 300
#: Per-notebook kernel logs (what ipykernel writes to its own standard error), inside the reports folder.
KERNEL_LOGS = "logs"


class NotebookExecutionError(RuntimeError):
    """A notebook cell failed; the message names the notebook and the cell."""


def available_notebooks(notebooks_dir: Path | str | None = None,
                        specs: Sequence[NotebookSpec] | None = None) -> list[NotebookSpec]:
    """The notebooks of ``specs`` (default :data:`NOTEBOOKS`) that exist in ``notebooks_dir`` (default
    ``notebooks/``), in order."""
    folder = Path(notebooks_dir) if notebooks_dir is not None else NOTEBOOKS_DIR
    return [nb for nb in (NOTEBOOKS if specs is None else specs) if (folder / f"{nb.name}.ipynb").exists()]


def select_notebooks(only: list[str] | None, notebooks_dir: Path | str | None = None,
                     specs: Sequence[NotebookSpec] | None = None) -> list[NotebookSpec]:
    """The notebooks named in ``only`` (names or two-digit prefixes), or all; ``ValueError`` for an unknown one."""
    specs = available_notebooks(notebooks_dir, specs)
    if not only:
        return specs
    known = {nb.name: nb for nb in specs}
    by_prefix = {nb.name[:2]: nb for nb in specs}
    chosen = []
    for key in only:
        nb = known.get(key) or by_prefix.get(key)
        if nb is None:
            raise ValueError(f"unknown notebook {key!r}; available: {sorted(known)} (or their numbers 01, 02, ...)")
        if nb not in chosen:
            chosen.append(nb)
    return chosen


def check_parameters(notebook: Path, parameters: dict) -> None:
    """Raise ``ValueError`` if ``parameters`` names anything the notebook's parameters cell does not declare."""
    declared = _declared(notebook)
    unknown = sorted(set(parameters) - declared)
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown} for notebook {notebook.name}; "
                         f"its parameters cell declares {sorted(declared)}")


def kernel_log(reports_dir: Path, name: str) -> Path:
    """Where the kernel running notebook ``name`` logs (ipykernel's own messages, not the cells' output)."""
    return Path(reports_dir) / KERNEL_LOGS / f"{name}.kernel.log"


def run_notebook(source: Path, target: Path, parameters: dict, timeout: int, log: Path,
                 progress_bar: bool = False, usage: dict | None = None) -> Path:
    """Execute the notebook ``source`` with papermill on the venv's ``quadlib`` kernel into ``target``.

    The kernel's own log goes to ``log`` (removed when empty); a failing cell raises
    :class:`NotebookExecutionError` naming the notebook and the cell.  ``usage`` (a dict) receives
    ``kernel_cpu_seconds``, the kernel's CPU time [s] read just before it is shut down.
    """
    import papermill
    from papermill.exceptions import PapermillExecutionError

    ensure_kernel()
    target.parent.mkdir(parents=True, exist_ok=True)
    log.parent.mkdir(parents=True, exist_ok=True)
    log.write_bytes(b"")
    try:
        papermill.execute_notebook(
            str(source), str(target), parameters=parameters, kernel_name=KERNEL_NAME, cwd=str(source.parent),
            execution_timeout=timeout, log_output=False, request_save_on_cell_execute=False,
            progress_bar={"desc": f"{source.stem} (cells)", "leave": False} if progress_bar else False,
            kernel_manager_class=_measured(pipeline_kernel_manager(log), usage if usage is not None else {}))
    except PapermillExecutionError as exc:
        where = f"; the kernel's log: {log}" if log.stat().st_size else ""
        raise NotebookExecutionError(
            f"notebook {source.stem}: cell {exc.cell_index} (execution count {exc.exec_count}) failed with "
            f"{exc.ename}: {exc.evalue}{where}") from None
    finally:
        if log.exists() and not log.stat().st_size:
            log.unlink()
        if log.parent.is_dir() and not any(log.parent.iterdir()):
            log.parent.rmdir()
    return target


def _measured(manager: type, usage: dict) -> type:
    """``manager`` that writes its kernel's CPU seconds into ``usage`` when shutting the kernel down."""
    async def shutdown_kernel(self, now: bool = False, restart: bool = False):
        if not restart:
            usage["kernel_cpu_seconds"] = _process_cpu(getattr(self.provisioner, "pid", None))
        return await manager.shutdown_kernel(self, now=now, restart=restart)
    return type(manager.__name__, (manager,), {"shutdown_kernel": shutdown_kernel})


def _process_cpu(pid: int | None) -> float | None:
    """User + system CPU seconds [s] of process ``pid`` and its finished children, from ``/proc/<pid>/stat``
    (``None`` where there is no such file: not Linux, or the process is gone)."""
    try:
        fields = Path(f"/proc/{int(pid)}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, TypeError, ValueError, IndexError):
        return None
    utime, stime, cutime, cstime = (int(v) for v in fields[11:15])   # fields 14-17 of proc(5)
    return (utime + stime + cutime + cstime) / os.sysconf("SC_CLK_TCK")


def execute_notebook(name: str, parameters: dict, reports_dir: Path, timeout: int, progress_bar: bool = False,
                     notebooks_dir: Path | str | None = None, report_name: str | None = None,
                     usage: dict | None = None) -> Path:
    """Execute ``<notebooks_dir>/<name>.ipynb`` (parameters checked first) into
    ``reports_dir/<report_name>.ipynb`` (default ``report_name``: ``name``); ``usage``: see :func:`run_notebook`."""
    source = (Path(notebooks_dir) if notebooks_dir is not None else NOTEBOOKS_DIR) / f"{name}.ipynb"
    if not source.exists():
        raise ValueError(f"no notebook named {name!r} in {source.parent}; available: "
                         f"{[nb.name for nb in available_notebooks(source.parent)]}")
    check_parameters(source, parameters)
    report_name = report_name or name
    return run_notebook(source, Path(reports_dir) / f"{report_name}.ipynb", parameters, timeout,
                        kernel_log(reports_dir, report_name), progress_bar=progress_bar, usage=usage)


def show_final_paths(executed: Path, staging: Path, output_root: Path) -> None:
    """Rewrite the staging folder's path to ``output_root`` in the executed notebook (sources and outputs):
    the files it names are there once the run is published."""
    import nbformat

    old, new = str(staging), str(output_root)
    nb = nbformat.read(str(executed), as_version=4)

    def fix(value):
        if isinstance(value, str):
            return value.replace(old, new)
        if isinstance(value, list):
            return [fix(v) for v in value]
        if isinstance(value, dict):
            return {k: fix(v) for k, v in value.items()}
        return value

    for cell in nb.cells:
        cell.source = fix(cell.source)
        if "outputs" in cell:
            cell.outputs = nbformat.from_dict(fix(cell.outputs))
    nbformat.write(nb, str(executed))


def resolve_folders(quick: bool, output_root: Path | str | None, reports_dir: Path | str | None) -> tuple[Path, Path]:
    """Absolute output root and reports folder (relative ones are relative to the current working directory)."""
    if output_root is None:
        output_root = REPORTS_DIR / "quick" if quick else REPO_ROOT
    output_root = Path(output_root).expanduser().resolve()  # resolve() makes a relative path absolute from cwd
    if reports_dir is None:
        reports_dir = output_root / "reports" if quick else REPORTS_DIR
    return output_root, Path(reports_dir).expanduser().resolve()


def job_parameters(job: jobs.Job, base: dict, staging: Path, scheduler: str | None) -> dict:
    """Papermill parameters of ``job``: ``base``, its staging folder as OUTPUT_ROOT, PROFILE where the notebook
    lists profiles, the scheduler's address in the notebook's cluster parameter (a cluster run only)."""
    params = dict(base, OUTPUT_ROOT=str(staging))
    if job.pass_profile:
        params["PROFILE"] = job.profile
    if job.cluster_parameter is not None and scheduler is not None:
        params[job.cluster_parameter] = scheduler
    return params


def run_job(job: jobs.Job, staging: Path, base: dict, output_root: Path, reports_dir: Path, timeout: int,
            notebooks_dir: Path, progress_bar: bool = False, scheduler: str | None = None) -> dict:
    """One job, on a Dask worker (or in this process for a serial run): execute the notebook into its own
    staging folder ``staging``, convert it to HTML, and return what it wrote (relative paths) and how long it
    took [s].  A notebook that uses the cluster gives its worker slot back first (module docstring of
    :mod:`quadlib.reproduction.jobs`)."""
    jobs.announce_start(job)
    if job.cluster_parameter is not None and scheduler is not None:
        from distributed import secede

        secede()
    t0, usage = time.perf_counter(), {}
    before = publish.snapshot(staging)
    executed = execute_notebook(job.notebook, job_parameters(job, base, staging, scheduler), reports_dir, timeout,
                                progress_bar=progress_bar, notebooks_dir=notebooks_dir, report_name=job.key,
                                usage=usage)
    written = publish.written_between(before, publish.snapshot(staging))
    show_final_paths(executed, staging, output_root)
    to_html(executed)
    return {"written": written, "seconds": time.perf_counter() - t0,
            "kernel_cpu_seconds": usage.get("kernel_cpu_seconds"),       # a job's wall time says little on a
            "finished": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")}   # shared machine without it


@dataclass(frozen=True)
class ReportEntry:
    """One executed notebook in the index: a notebook under one profile (``name`` is the job's key)."""

    name: str
    summary: str
    figures: tuple[str, ...]


def report_entries(specs: Sequence[NotebookSpec]) -> list[ReportEntry]:
    """Every (notebook, profile) report the index lists, in notebook order."""
    out = []
    for spec in specs:
        for profile in spec.profiles:
            job = jobs.Job(spec.name, profile)
            if profile == jobs.DEFAULT_PROFILE:
                out.append(ReportEntry(job.key, spec.summary, spec.figures))
            else:
                out.append(ReportEntry(job.key, f"{spec.summary} Profile {profile}.",
                                       tuple(f"{profile}/{f}" for f in spec.outputs(profile)[0])))
    return out


def reproduce(quick: bool = False, only: list[str] | None = None, output_root: Path | str | None = None,
              reports_dir: Path | str | None = None, extra_parameters: dict | None = None,
              verbose: bool = True, workers: int | None = None, serial: bool = False,
              notebooks_dir: Path | str | None = None, notebooks: Sequence[NotebookSpec] | None = None) -> Path:
    """Execute the notebooks (all, or those in ``only``), write HTML reports and the index; return the index.

    ``workers``: LocalCluster worker processes, i.e. notebooks at once (default: the usable cores);
    ``serial``: one notebook after another in this process, no cluster (debugging).  ``notebooks_dir`` and
    ``notebooks`` (the specs) default to ``notebooks/`` and :data:`NOTEBOOKS`.  Progress goes to this module's
    logger (a line per job start and end, the dashboard address); ``verbose`` adds papermill's per-cell
    progress bar when standard error is a terminal and the run is serial.
    """
    if workers is not None:
        workers = positive_int("workers", workers)
    notebooks_dir = Path(notebooks_dir).expanduser().resolve() if notebooks_dir is not None else NOTEBOOKS_DIR
    specs = NOTEBOOKS if notebooks is None else tuple(notebooks)
    output_root, reports_dir = resolve_folders(quick, output_root, reports_dir)
    plan = jobs.plan_jobs(specs, select_notebooks(only, notebooks_dir, specs))
    base = {"QUICK": quick, "OUTPUT_ROOT": "<staging>"}
    base.update(extra_parameters or {})
    for job in plan:  # every job's parameters are checked before the first one runs
        source = notebooks_dir / f"{job.notebook}.ipynb"
        if job.pass_profile and "PROFILE" not in _declared(source):
            raise ValueError(f"notebook {job.notebook} lists the profiles {_spec(specs, job.notebook).profiles} "
                             f"but its parameters cell declares no PROFILE; add PROFILE = \"as_written\" to it")
        check_parameters(source, job_parameters(job, base, Path("<staging>"), "tcp://<scheduler>"))
    ensure_kernel()
    timeout = CELL_TIMEOUT_QUICK if quick else CELL_TIMEOUT_FULL
    progress_bar = serial and verbose and sys.stderr.isatty()
    mode = "quick" if quick else "full"
    with publish.exclusive(output_root, reports_dir):
        for folder in publish.OUTPUT_FOLDERS:
            publish.check_writable(output_root / folder, f"the {folder} folder")
        publish.check_writable(reports_dir, "the reports folder")
        staging = publish.start_staging(output_root, reports_dir)
        entries, writers = {}, {}

        def prepare(job: jobs.Job) -> tuple:
            job_staging = publish.start_job_staging(staging, job.key)
            return (job_staging, base, output_root, reports_dir, timeout, notebooks_dir, progress_bar)

        def finish(job: jobs.Job, outcome: dict) -> None:
            written, cpu = outcome["written"], outcome["kernel_cpu_seconds"]
            for rel in written:
                other = writers.get(rel)
                if other is not None and other not in _ancestors(plan, job):
                    raise RuntimeError(f"notebooks {other} and {job.key} both wrote {rel} in one run; give each "
                                       f"its own file (a profile writes under results/<profile>/)")
                writers[rel] = job.key
            publish.merge_job_staging(staging, job.key, written)
            figures = [p for p in written if p.startswith("figures/")]
            results = [p for p in written if p.startswith("results/")]
            entries[job.key] = {"figures": figures, "results": results, "seconds": round(outcome["seconds"], 1),
                                "kernel_cpu_seconds": None if cpu is None else round(cpu, 1), "quick": quick,
                                "profile": job.profile, "finished": outcome["finished"]}
            logger.info("%s: done in %.1f s, its kernel %s CPU-s (%s mode; wrote %d figure file(s), %d results "
                        "file(s))", job.key, outcome["seconds"], "?" if cpu is None else f"{cpu:.1f}", mode,
                        len(figures), len(results))

        t0 = time.perf_counter()
        try:
            jobs.execute_jobs(plan, prepare, finish, run_job, workers=workers, serial=serial)
            publish.publish(staging, output_root)
        finally:
            publish.discard_staging(staging)
        logger.info("all %d job(s) in %.1f s of wall time (%.1f s summed over the jobs; their kernels %.1f CPU-s)",
                    len(plan), time.perf_counter() - t0, sum(e["seconds"] for e in entries.values()),
                    sum(e["kernel_cpu_seconds"] or 0.0 for e in entries.values()))
        index_page.record_runs(reports_dir, entries)
        index = index_page.write_index(reports_dir, output_root,
                                       report_entries(available_notebooks(notebooks_dir, specs)))
        publish.make_world_readable(reports_dir)
    return index


def _declared(notebook: Path) -> set[str]:
    import papermill

    return set(papermill.inspect_notebook(str(notebook)))


def _spec(specs: Sequence[NotebookSpec], name: str) -> NotebookSpec:
    return next(s for s in specs if s.name == name)


def _ancestors(plan: list[jobs.Job], job: jobs.Job) -> set[str]:
    """Keys of every job ``job`` waits for, directly or not."""
    by_key = {j.key: j for j in plan}
    out, stack = set(), list(job.after)
    while stack:
        key = stack.pop()
        if key not in out:
            out.add(key)
            stack.extend(by_key[key].after)
    return out
