"""Writing and reading result tables: JSON for machines, Markdown for people, never half-written."""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from quadlib.core.io import atomic_write_text
from quadlib.core.paths import THESIS_REPORTED

#: Significant digits kept in result JSON (deterministic text, no spurious last-bit noise).
SIGNIFICANT_DIGITS = 10
#: Results files holding wall-clock measurements: the only ones not byte-identical across reruns.
TIMING_RESULTS = ("nmpc_timing.json", "bench.json")
#: The profiles (``quadlib.reproduction.profiles``), in the order the report shows them, and the sub-folder of
#: ``figures/`` and ``results/`` receiving each one's outputs ('' = the folders themselves).
PROFILE_SUBFOLDER = {"as_written": "", "as_run": "as_run"}


def profile_results_dir(results_dir: str | Path, profile: str) -> Path:
    """Where ``profile``'s tables are under the top-level ``results_dir`` (``results/`` or ``results/as_run/``)."""
    if profile not in PROFILE_SUBFOLDER:
        raise ValueError(f"profile must be one of {sorted(PROFILE_SUBFOLDER)}, got {profile!r}")
    return Path(results_dir) / PROFILE_SUBFOLDER[profile]


def _round(obj: Any) -> Any:
    if isinstance(obj, float):
        if not math.isfinite(obj):
            return None if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
        return float(f"{obj:.{SIGNIFICANT_DIGITS}g}")
    if isinstance(obj, dict):
        return {str(k): _round(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_round(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item):  # numpy scalar
        return _round(obj.item())
    return obj


def write_json(results_dir: str | Path, name: str, data: Any) -> Path:
    """Write ``results_dir/name.json`` (sorted keys, rounded floats, no timestamps)."""
    text = json.dumps(_round(data), indent=2, sort_keys=True) + "\n"
    return atomic_write_text(Path(results_dir) / f"{name}.json", text)


def read_json(results_dir: str | Path, name: str) -> Any:
    return json.loads((Path(results_dir) / f"{name}.json").read_text(encoding="utf-8"))


def write_markdown(results_dir: str | Path, name: str, text: str) -> Path:
    return atomic_write_text(Path(results_dir) / f"{name}.md", text.rstrip() + "\n")


def thesis_reported() -> dict:
    """The thesis's printed values (copy of shared/thesis/reported.json shipped with the package)."""
    return json.loads(THESIS_REPORTED.read_text(encoding="utf-8"))


def fmt(value: Any, digits: int = 4) -> str:
    """Format a table cell: numbers to ``digits`` decimals, None as the thesis's '/'."""
    if value is None:
        return "/"
    if isinstance(value, str):
        return value
    if isinstance(value, float) and math.isinf(value):
        return "never"
    return f"{value:.{digits}f}"


def markdown_table(header: list[str], rows: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(h.replace("|", "\\|") for h in header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(fmt(c).replace("|", "\\|") for c in row) + " |" for row in rows]
    return "\n".join(lines)
