"""What every notebook's first code cell after ``parameters`` calls: validated settings and output folders."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from quadlib.core.paths import REPO_ROOT
from quadlib.reproduction.plotting import use_style


@dataclass(frozen=True)
class NotebookContext:
    """Validated notebook parameters and where the notebook writes its figures and tables."""

    quick: bool
    seed: int
    t_final: float
    output_root: Path
    figures_dir: Path
    results_dir: Path

    def rng(self, stream: int = 0) -> np.random.Generator:
        """The run's seeded generator (``stream`` separates independent uses deterministically)."""
        return np.random.default_rng([self.seed, stream])


def setup(QUICK, SEED, T_FINAL, OUTPUT_ROOT=None) -> NotebookContext:  # noqa: N803 (papermill names)
    """Validate the papermill parameters and prepare the output folders.

    ``OUTPUT_ROOT`` None (default) writes to the repository's ``figures/`` and ``results/``; a relative
    folder is relative to the kernel's working directory (``quadlib reproduce`` always passes an absolute one).
    """
    if not isinstance(QUICK, bool):
        raise ValueError(f"QUICK must be True or False, got {QUICK!r}")
    if isinstance(SEED, bool) or not isinstance(SEED, int) or SEED < 0:
        raise ValueError(f"SEED must be a non-negative integer, got {SEED!r}")
    if isinstance(T_FINAL, bool) or not isinstance(T_FINAL, (int, float)) or not np.isfinite(T_FINAL) or T_FINAL <= 0:
        raise ValueError(f"T_FINAL must be a positive number of seconds, got {T_FINAL!r}")
    if OUTPUT_ROOT is not None and not isinstance(OUTPUT_ROOT, (str, Path)):
        raise ValueError(f"OUTPUT_ROOT must be a folder path (text) or None, got {OUTPUT_ROOT!r}")
    root = Path(OUTPUT_ROOT).expanduser().absolute() if OUTPUT_ROOT not in (None, "") else REPO_ROOT
    figures, results = root / "figures", root / "results"
    figures.mkdir(parents=True, exist_ok=True)
    results.mkdir(parents=True, exist_ok=True)
    use_style()
    return NotebookContext(QUICK, SEED, float(T_FINAL), root, figures, results)
