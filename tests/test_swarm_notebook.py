"""Smoke test of notebook 08 (swarms) in quick mode: what a reader sees -- every figure it saves is an image in a
cell output, the animation is an HTML/JS output -- and the table it writes (JSON + Markdown)."""
import json

import nbformat
import pytest

from quadlib.core.paths import NOTEBOOKS_DIR
from quadlib.reproduction.pipeline import NOTEBOOKS, execute_notebook
from quadlib.simulation.formation.swarm import D_MIN

NAME = "08_swarm"
SPEC = next(spec for spec in NOTEBOOKS if spec.name == NAME)


def test_notebook_08_is_listed_before_the_report_and_committed_clean():
    names = [spec.name for spec in NOTEBOOKS]
    assert names.index(NAME) < names.index("06_reproduction_report")
    nb = nbformat.read(str(NOTEBOOKS_DIR / f"{NAME}.ipynb"), as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert "parameters" in code[0].metadata.get("tags", [])
    for name in ("QUICK", "SEED", "T_FINAL", "OUTPUT_ROOT", "N_FOLLOWERS"):
        assert name in code[0].source, name
    assert all(not c.get("outputs") for c in code)
    assert nb.metadata["kernelspec"]["name"] == "quadlib"


@pytest.mark.notebook
def test_notebook_08_quick_mode_shows_its_figures_and_writes_its_table(tmp_path):
    executed = execute_notebook(NAME, {"QUICK": True, "OUTPUT_ROOT": str(tmp_path)}, tmp_path / "reports",
                                timeout=600)
    nb = nbformat.read(str(executed), as_version=4)
    outputs = [o for c in nb.cells for o in c.get("outputs", [])]
    shown = {o.metadata["quadlib_figure"] for o in outputs
             if "image/png" in o.get("data", {}) and "quadlib_figure" in o.get("metadata", {})}
    for fig in SPEC.figures:
        path = tmp_path / "figures" / fig
        assert path.exists() and path.stat().st_size > 1000, path
        assert path.stem in shown, (path.stem, sorted(shown))      # displayed inline, not only saved
    animations = [o for o in outputs if "<script" in o.get("data", {}).get("text/html", "")
                  and "Animation" in o["data"]["text/html"]]
    assert len(animations) == 1
    assert not [o for o in outputs if o.get("output_type") == "error"]
    summary = json.loads((tmp_path / "results" / "swarm.json").read_text())
    runs = {r["run"]: r for r in summary["runs"]}
    assert summary["quick"] is True and len(runs) == 6
    assert runs["swap without avoidance"]["min_distance_m"] < 0.5 * D_MIN
    assert runs["swap with avoidance"]["min_distance_m"] >= D_MIN - 0.02
    assert [e["elected"] for e in runs["leader failure (closest)"]["elections"]] == ["F2", "F3"]
    assert [e["elected"] for e in runs["leader link loss (lowest index)"]["elections"]] == ["F1"]
    text = (tmp_path / "results" / "swarm.md").read_text()
    assert "swap with avoidance" in text and "min distance [m]" in text
