"""Smoke test of notebook 07 (robustness study) in quick mode: it runs the quick study on a LocalCluster and writes
its figures and its table (JSON + Markdown)."""
import json

import nbformat
import pytest

from quadlib.core.paths import NOTEBOOKS_DIR
from quadlib.reproduction.pipeline import execute_notebook
from quadlib.simulation.studies.catalog import get_study

NAME = "07_robustness"


def test_notebook_07_is_committed_clean_with_its_parameters():
    nb = nbformat.read(str(NOTEBOOKS_DIR / f"{NAME}.ipynb"), as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert "parameters" in code[0].metadata.get("tags", [])
    for name in ("QUICK", "SEED", "T_FINAL", "OUTPUT_ROOT"):
        assert name in code[0].source, name
    assert all(not c.get("outputs") for c in code)
    assert nb.metadata["kernelspec"]["name"] == "quadlib"


@pytest.mark.notebook
def test_notebook_07_quick_mode_writes_figures_and_table(tmp_path):
    execute_notebook(NAME, {"QUICK": True, "OUTPUT_ROOT": str(tmp_path), "WORKERS": 2}, tmp_path / "reports",
                     timeout=900)
    for fig in ("fig_nb07_success_rate.png", "fig_nb07_formation_error.png"):
        path = tmp_path / "figures" / fig
        assert path.exists() and path.stat().st_size > 1000, path
    summary = json.loads((tmp_path / "results" / "robustness.json").read_text())
    assert summary["runs"] == len(get_study("robustness", quick=True).runs())
    assert set(summary["success"]) == {"wind_speed_mps", "gps_noise_scale"}
    assert len(summary["claims"]) == 4 and all(c["pairs"] > 0 for c in summary["claims"].values())
    text = (tmp_path / "results" / "robustness.md").read_text()
    assert "Break points" in text and "prediction beats naive" in text
