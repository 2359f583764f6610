"""Notebook pipeline: execute the numbered notebooks with papermill, convert them to HTML, index them.

``python -m quadlib reproduce`` (what ``make reproduce`` runs) executes every notebook in full mode; the
figures go to ``figures/``, the tables to ``results/``, executed notebooks and their HTML to ``reports/``.
``--quick`` runs the same notebooks in quick mode and, unless told otherwise, writes everything under
``reports/quick/`` so that a smoke run never overwrites the committed full-mode figures and tables.

Results are never half-written: the notebooks write into a staging copy of ``figures/`` and ``results/``
(``<reports>/.staging``), and only when every notebook has succeeded are the staged files moved into place
(one atomic rename per file).  An interrupted or failing run leaves the previous figures and tables intact;
the next run starts a fresh staging copy.
"""
from __future__ import annotations

import html
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from quadlib.core.io import atomic_write_text
from quadlib.core.paths import NOTEBOOKS_DIR, REPO_ROOT, REPORTS_DIR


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
                 _figs(*[f"5.{n}" for n in range(4, 27)]),
                 ("table_5_1_follower_pd.json", "table_5_1_follower_pd.md", "table_5_3_follower_full_state.json",
                  "table_5_3_follower_full_state.md", "table_5_4_follower_ekf.json", "table_5_4_follower_ekf.md",
                  "prediction_ablation.json", "prediction_ablation.md", "formation_summary.json",
                  "chapter_5_scenario.json", "table_5_2_follower_nmpc.json")),
    NotebookSpec("06_reproduction_report", "Every thesis table cell and claim beside ours, with PASS/FAIL.",
                 (), ("reproduction.md", "reproduction.json", "figures_index.json")),
)
#: Seconds a single cell may run before the execution fails (a hung cell must not hang CI).
CELL_TIMEOUT_FULL = 3600
CELL_TIMEOUT_QUICK = 300


class NotebookExecutionError(RuntimeError):
    """A notebook cell failed; the message names the notebook and the cell."""


def available_notebooks() -> list[NotebookSpec]:
    """The numbered notebooks that exist in ``notebooks/``, in order."""
    return [nb for nb in NOTEBOOKS if (NOTEBOOKS_DIR / f"{nb.name}.ipynb").exists()]


def check_parameters(notebook: Path, parameters: dict) -> None:
    """Raise ``ValueError`` if ``parameters`` names anything the notebook's parameters cell does not declare."""
    import papermill

    declared = set(papermill.inspect_notebook(str(notebook)))
    unknown = sorted(set(parameters) - declared)
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown} for notebook {notebook.name}; "
                         f"its parameters cell declares {sorted(declared)}")


def execute_notebook(name: str, parameters: dict, reports_dir: Path, timeout: int) -> Path:
    """Execute ``notebooks/<name>.ipynb`` with papermill into ``reports_dir/<name>.ipynb``."""
    import papermill
    from papermill.exceptions import PapermillExecutionError

    source = NOTEBOOKS_DIR / f"{name}.ipynb"
    if not source.exists():
        raise ValueError(f"no notebook named {name!r}; available: {[nb.name for nb in available_notebooks()]}")
    check_parameters(source, parameters)
    reports_dir.mkdir(parents=True, exist_ok=True)
    target = reports_dir / f"{name}.ipynb"
    try:
        papermill.execute_notebook(str(source), str(target), parameters=parameters, kernel_name="python3",
                                   cwd=str(NOTEBOOKS_DIR), execution_timeout=timeout, progress_bar=False,
                                   log_output=False, request_save_on_cell_execute=False)
    except PapermillExecutionError as exc:
        raise NotebookExecutionError(
            f"notebook {name}: cell {exc.cell_index} (execution count {exc.exec_count}) failed with "
            f"{exc.ename}: {exc.evalue}") from None
    return target


def to_html(executed: Path) -> Path:
    """Convert an executed notebook to a self-contained HTML file (images embedded)."""
    import nbformat
    from nbconvert import HTMLExporter

    nb = nbformat.read(str(executed), as_version=4)
    body, _ = HTMLExporter(embed_images=True).from_notebook_node(nb)
    return atomic_write_text(executed.with_suffix(".html"), body)


def write_index(reports_dir: Path, entries: list[tuple[NotebookSpec, float]], quick: bool) -> Path:
    """``reports_dir/index.html`` linking every notebook report with its one-line summary."""
    mode = "quick (smoke) mode" if quick else "full mode"
    items = "\n".join(
        f'<li><a href="{html.escape(nb.name)}.html">{html.escape(nb.name)}</a> &mdash; '
        f"{html.escape(nb.summary)}</li>" for nb, _ in entries)
    text = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>quadlib reports</title></head><body>"
            f"<h1>quadlib: reproduction reports</h1><p>Executed notebooks, {mode}.</p><ul>\n{items}\n</ul>"
            f"<p>Tables: <code>results/</code>; figures: <code>figures/</code>; "
            f"the side-by-side comparison with the thesis: <code>results/reproduction.md</code>.</p>"
            f"</body></html>\n")
    return atomic_write_text(reports_dir / "index.html", text)


def reproduce(quick: bool = False, only: list[str] | None = None, output_root: Path | None = None,
              reports_dir: Path | None = None, extra_parameters: dict | None = None, verbose: bool = True) -> Path:
    """Execute the notebooks (all, or those in ``only``), write HTML reports and the index; return the index."""
    if quick:
        output_root = Path(output_root) if output_root is not None else REPORTS_DIR / "quick"
        reports_dir = Path(reports_dir) if reports_dir is not None else output_root / "reports"
    else:
        output_root = Path(output_root) if output_root is not None else REPO_ROOT
        reports_dir = Path(reports_dir) if reports_dir is not None else REPORTS_DIR
    specs = available_notebooks()
    if only:
        known = {nb.name: nb for nb in specs}
        by_prefix = {nb.name[:2]: nb for nb in specs}
        chosen = []
        for key in only:
            nb = known.get(key) or by_prefix.get(key)
            if nb is None:
                raise ValueError(f"unknown notebook {key!r}; available: {sorted(known)}")
            chosen.append(nb)
        specs = chosen
    staging = _start_staging(output_root, reports_dir / ".staging")
    params = {"QUICK": quick, "OUTPUT_ROOT": str(staging)}
    params.update(extra_parameters or {})
    timeout = CELL_TIMEOUT_QUICK if quick else CELL_TIMEOUT_FULL
    done = []
    for nb in specs:
        t0 = time.perf_counter()
        if verbose:
            print(f"[reproduce] {nb.name} ...", flush=True)
        executed = execute_notebook(nb.name, params, reports_dir, timeout)
        to_html(executed)
        elapsed = time.perf_counter() - t0
        done.append((nb, elapsed))
        if verbose:
            print(f"[reproduce] {nb.name} done in {elapsed:.1f} s", flush=True)
    _commit_staging(staging, output_root)
    return write_index(reports_dir, done, quick)


OUTPUT_FOLDERS = ("figures", "results")


def _start_staging(output_root: Path, staging: Path) -> Path:
    """A fresh copy of ``output_root``'s figures/ and results/ for the notebooks to write into."""
    if staging.exists():
        shutil.rmtree(staging)
    for folder in OUTPUT_FOLDERS:
        src = Path(output_root) / folder
        if src.exists():
            shutil.copytree(src, staging / folder)
        else:
            (staging / folder).mkdir(parents=True)
    return staging


def _commit_staging(staging: Path, output_root: Path) -> None:
    """Move every staged file into ``output_root`` (atomic rename per file), then drop the staging copy."""
    for folder in OUTPUT_FOLDERS:
        for src in sorted((staging / folder).rglob("*")):
            if src.is_file():
                dst = Path(output_root) / src.relative_to(staging)
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(src, dst)
    shutil.rmtree(staging)
