"""Notebook pipeline: execute the numbered notebooks with papermill, convert them to offline HTML, index them.

``python -m quadlib reproduce`` (what ``make reproduce`` runs) executes every notebook in full mode; the
figures go to ``figures/``, the tables to ``results/``, executed notebooks and their HTML to ``reports/``.
``--quick`` runs the same notebooks in quick mode and, unless told otherwise, writes everything under
``reports/quick/`` so that a smoke run never overwrites the committed full-mode figures and tables.
Relative folders are taken relative to the caller's working directory.

Results are never half-written (:mod:`quadlib.reproduction.publish`): one run at a time per output folder,
the notebooks write into a private staging copy of ``figures/`` and ``results/``, and only when every notebook
has succeeded are the staged files moved into place.  The executed notebooks and reports show the final paths.
Kernels are the venv's ``quadlib`` kernel (:mod:`quadlib.reproduction.kernel`); the HTML is made by
:mod:`quadlib.reproduction.offline_html`, the index by :mod:`quadlib.reproduction.index_page`.
"""
from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from quadlib.core.paths import NOTEBOOKS_DIR, REPO_ROOT, REPORTS_DIR
from quadlib.reproduction import index_page, publish
from quadlib.reproduction.kernel import KERNEL_NAME, ensure_kernel, pipeline_kernel_manager
from quadlib.reproduction.offline_html import to_html

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class NotebookSpec:
    """A numbered notebook, its one-line summary, and the figures/tables it must produce."""

    name: str
    summary: str
    figures: tuple[str, ...] = ()
    results: tuple[str, ...] = ()


def _figs(*numbers: str) -> tuple[str, ...]:
    return tuple("fig_" + n.replace(".", "_") + ".png" for n in numbers)


NOTEBOOKS = (
    NotebookSpec("01_quadrotor_model", "Model (3.30), frames, hover equilibrium, open-loop checks, "
                                       "controllability/observability at hover.",
                 _figs("nb01_open_loop"), ("model_checks.json", "table_4_2_model.json")),
    NotebookSpec("02_ga_pd", "Cascade PD tuned by the genetic algorithm: Table 4.3 and Figures 4.6-4.9.",
                 _figs("4.6", "4.7", "4.8", "4.9", "nb02_ga_history"),
                 ("table_4_3_leader_pd.json", "table_4_3_leader_pd.md", "chapter_4_scenario.json")),
    NotebookSpec("03_nmpc", "Multiple-shooting NMPC with CasADi: Table 4.4 settings, Figures 4.15-4.18, "
                            "solve-time statistics, solver backends.",
                 _figs("4.15", "4.16", "4.17", "4.18"), ("table_4_4_leader_nmpc.json", "nmpc_timing.json")),
    NotebookSpec("04_ekf", "EKF-based PD and NMPC: Figures 4.10-4.14 and 4.19-4.23, Tables 4.5 and 4.6.",
                 _figs("4.10", "4.11", "4.12", "4.13", "4.14", "4.19", "4.20", "4.21", "4.22", "4.23",
                       "nb04_pd_estimation", "nb04_nmpc_estimation", "nb04_faults"),
                 ("table_4_5_full_state.json", "table_4_5_full_state.md", "table_4_6_ekf.json",
                  "table_4_6_ekf.md", "eq_4_79_ekf.json", "ekf_estimation.json")),
    NotebookSpec("05_formation", "Leader-follower V formation: Lyapunov formation controller, follower PD "
                                 "and prediction-based NMPC, Figures 5.4-5.26, Tables 5.1, 5.3, 5.4.",
                 _figs(*[f"5.{n}" for n in range(4, 27)], "nb05_formation_top_view"),
                 ("table_5_1_follower_pd.json", "table_5_1_follower_pd.md", "table_5_3_follower_full_state.json",
                  "table_5_3_follower_full_state.md", "table_5_4_follower_ekf.json", "table_5_4_follower_ekf.md",
                  "prediction_ablation.json", "prediction_ablation.md", "formation_summary.json",
                  "chapter_5_scenario.json", "table_5_2_follower_nmpc.json")),
    NotebookSpec("07_robustness", "Monte Carlo robustness study on Dask: wind, plant mismatch, sensor quality, "
                                  "link loss; where PD and NMPC break; the thesis's claims under disturbance.",
                 _figs("nb07_success_rate", "nb07_formation_error"), ("robustness.json", "robustness.md")),
    NotebookSpec("08_swarm", "Beyond the thesis: shape schedules in 3D, collision avoidance between followers, "
                             "leader loss and election, a 20-follower formation, an animation.",
                 _figs("nb08_shapes", "nb08_shapes_3d", "nb08_swap_distance", "nb08_swap_paths", "nb08_leader_failure",
                       "nb08_leader_link_loss", "nb08_swarm_shapes", "nb08_swarm", "nb08_swarm_distance"),
                 ("swarm.json", "swarm.md")),
    NotebookSpec("06_reproduction_report", "Every thesis table cell and claim beside ours, both profiles, with "
                                           "PASS/FAIL.",
                 (), ("reproduction.md", "reproduction.json", "figures_index.json", "profiles.md")),
)
#: Seconds a single cell may run before the execution fails (a hung cell must not hang CI).
CELL_TIMEOUT_FULL = 3600
CELL_TIMEOUT_QUICK = 300
#: Per-notebook kernel logs (what ipykernel writes to its own standard error), inside the reports folder.
KERNEL_LOGS = "logs"


class NotebookExecutionError(RuntimeError):
    """A notebook cell failed; the message names the notebook and the cell."""


def available_notebooks() -> list[NotebookSpec]:
    """The numbered notebooks that exist in ``notebooks/``, in order."""
    return [nb for nb in NOTEBOOKS if (NOTEBOOKS_DIR / f"{nb.name}.ipynb").exists()]


def select_notebooks(only: list[str] | None) -> list[NotebookSpec]:
    """The notebooks named in ``only`` (names or two-digit prefixes), or all; ``ValueError`` for an unknown one."""
    specs = available_notebooks()
    if not only:
        return specs
    known = {nb.name: nb for nb in specs}
    by_prefix = {nb.name[:2]: nb for nb in specs}
    chosen = []
    for key in only:
        nb = known.get(key) or by_prefix.get(key)
        if nb is None:
            raise ValueError(f"unknown notebook {key!r}; available: {sorted(known)} (or their numbers 01, 02, ...)")
        chosen.append(nb)
    return chosen


def check_parameters(notebook: Path, parameters: dict) -> None:
    """Raise ``ValueError`` if ``parameters`` names anything the notebook's parameters cell does not declare."""
    import papermill

    declared = set(papermill.inspect_notebook(str(notebook)))
    unknown = sorted(set(parameters) - declared)
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown} for notebook {notebook.name}; "
                         f"its parameters cell declares {sorted(declared)}")


def kernel_log(reports_dir: Path, name: str) -> Path:
    """Where the kernel running notebook ``name`` logs (ipykernel's own messages, not the cells' output)."""
    return Path(reports_dir) / KERNEL_LOGS / f"{name}.kernel.log"


def run_notebook(source: Path, target: Path, parameters: dict, timeout: int, log: Path,
                 progress_bar: bool = False) -> Path:
    """Execute the notebook ``source`` with papermill on the venv's ``quadlib`` kernel into ``target``.

    The kernel's own log goes to ``log`` (removed when empty); a failing cell raises
    :class:`NotebookExecutionError` naming the notebook and the cell.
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
            kernel_manager_class=pipeline_kernel_manager(log))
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


def execute_notebook(name: str, parameters: dict, reports_dir: Path, timeout: int,
                     progress_bar: bool = False) -> Path:
    """Execute ``notebooks/<name>.ipynb`` (parameters checked first) into ``reports_dir/<name>.ipynb``."""
    source = NOTEBOOKS_DIR / f"{name}.ipynb"
    if not source.exists():
        raise ValueError(f"no notebook named {name!r}; available: {[nb.name for nb in available_notebooks()]}")
    check_parameters(source, parameters)
    return run_notebook(source, Path(reports_dir) / f"{name}.ipynb", parameters, timeout,
                        kernel_log(reports_dir, name), progress_bar=progress_bar)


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


def reproduce(quick: bool = False, only: list[str] | None = None, output_root: Path | str | None = None,
              reports_dir: Path | str | None = None, extra_parameters: dict | None = None,
              verbose: bool = True) -> Path:
    """Execute the notebooks (all, or those in ``only``), write HTML reports and the index; return the index.

    Progress goes to this module's logger (one line per notebook); ``verbose`` adds papermill's per-cell
    progress bar when standard error is a terminal.
    """
    output_root, reports_dir = resolve_folders(quick, output_root, reports_dir)
    specs = select_notebooks(only)
    params = {"QUICK": quick, "OUTPUT_ROOT": "<staging>"}
    params.update(extra_parameters or {})
    for nb in specs:  # every notebook's parameters are checked before the first one runs
        check_parameters(NOTEBOOKS_DIR / f"{nb.name}.ipynb", params)
    ensure_kernel()
    timeout = CELL_TIMEOUT_QUICK if quick else CELL_TIMEOUT_FULL
    progress_bar = verbose and sys.stderr.isatty()
    with publish.exclusive(output_root, reports_dir):
        for folder in publish.OUTPUT_FOLDERS:
            publish.check_writable(output_root / folder, f"the {folder} folder")
        publish.check_writable(reports_dir, "the reports folder")
        staging = publish.start_staging(output_root, reports_dir)
        params["OUTPUT_ROOT"] = str(staging)
        entries = {}
        try:
            for i, nb in enumerate(specs, start=1):
                logger.info("%d/%d %s: running (%s mode)", i, len(specs), nb.name, "quick" if quick else "full")
                t0 = time.perf_counter()
                before = publish.snapshot(staging)
                executed = execute_notebook(nb.name, params, reports_dir, timeout, progress_bar=progress_bar)
                written = publish.written_between(before, publish.snapshot(staging))
                show_final_paths(executed, staging, output_root)
                to_html(executed)
                seconds = time.perf_counter() - t0
                figures = [p for p in written if p.startswith("figures/")]
                results = [p for p in written if p.startswith("results/")]
                entries[nb.name] = {"figures": figures, "results": results, "seconds": round(seconds, 1),
                                    "quick": quick,
                                    "finished": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")}
                logger.info("%d/%d %s: done in %.1f s (wrote %d figure file(s), %d results file(s))", i, len(specs),
                            nb.name, seconds, len(figures), len(results))
            publish.publish(staging, output_root)
        finally:
            publish.discard_staging(staging)
        index_page.record_runs(reports_dir, entries)
        index = index_page.write_index(reports_dir, output_root, available_notebooks())
        publish.make_world_readable(reports_dir)
    return index
