"""Every figure a notebook saves is also an image output of one of its cells (so JupyterLab, the executed
notebook and its HTML report show it), even with ``MPLBACKEND=Agg`` forced on the kernel.

Counts images in the cells' outputs (and ``<img>`` tags in the nbconvert HTML), never in CSS.
"""
import base64
import os
import re

import shutil

import pytest

from quadlib.core.paths import NOTEBOOKS_DIR, REPO_ROOT
from quadlib.reproduction.pipeline import NOTEBOOKS

#: 03: four thesis figures, two unsaved figures and the NMPC explorer; 05: 24 figures (once "More than 20
#: figures have been opened"), the animation and the formation explorer.
CHECKED = ("03_nmpc", "05_formation")
SPECS = {spec.name: spec for spec in NOTEBOOKS}


@pytest.fixture(scope="module")
def executed(tmp_path_factory):
    """Run the checked notebooks in quick mode with papermill, the kernel forced to the Agg backend."""
    import nbformat
    import papermill
    from nbconvert import HTMLExporter

    root = tmp_path_factory.mktemp("inline")
    previous = os.environ.get("MPLBACKEND")
    os.environ["MPLBACKEND"] = "Agg"  # inherited by the kernel: the robustness this test is about
    try:
        runs = {}
        for name in CHECKED:
            target = root / name / f"{name}.ipynb"  # one output root per notebook: its figures/ are its own
            (target.parent / "results").mkdir(parents=True)
            # 05 reads the leader's gains that notebook 02's GA wrote; the committed table stands in for it
            shutil.copy(REPO_ROOT / "results" / "table_4_3_leader_pd.json", target.parent / "results")
            papermill.execute_notebook(str(NOTEBOOKS_DIR / f"{name}.ipynb"), str(target),
                                       parameters={"QUICK": True, "OUTPUT_ROOT": str(target.parent)},
                                       kernel_name="python3",
                                       cwd=str(NOTEBOOKS_DIR), progress_bar=False, execution_timeout=300)
            nb = nbformat.read(str(target), as_version=4)
            html, _ = HTMLExporter(embed_images=True).from_notebook_node(nb)
            runs[name] = (nb, html)
    finally:
        if previous is None:
            os.environ.pop("MPLBACKEND", None)
        else:
            os.environ["MPLBACKEND"] = previous
    return root, runs


def _outputs(nb):
    for cell in nb.cells:
        for output in cell.get("outputs", []):
            yield cell, output


def _figure_images(nb) -> dict:
    """quadlib_figure stem -> list of base64 PNGs displayed under that name."""
    shown = {}
    for _, output in _outputs(nb):
        if "image/png" in output.get("data", {}) and "quadlib_figure" in output.get("metadata", {}):
            shown.setdefault(output.metadata["quadlib_figure"], []).append(output.data["image/png"])
    return shown


@pytest.mark.notebook
@pytest.mark.parametrize("name", CHECKED)
def test_every_saved_figure_is_an_image_output(executed, name):
    root, runs = executed
    nb, _ = runs[name]
    figures = root / name / "figures"
    written = {path.stem for path in figures.glob("fig_*.png")}
    expected = {f[:-len(".png")] for f in SPECS[name].figures}
    assert expected and expected <= written, (expected, written)
    shown = _figure_images(nb)
    assert set(shown) == written, f"{name}: saved but not shown {written - set(shown)}, shown but not saved " \
                                  f"{set(shown) - written}"
    for stem, images in sorted(shown.items()):
        assert len(images) == 1, f"{name}: {stem} displayed {len(images)} times"
        assert base64.b64decode(images[0]) == (figures / f"{stem}.png").read_bytes(), stem
        assert (figures / f"{stem}.pdf").stat().st_size > 1000, stem


@pytest.mark.notebook
@pytest.mark.parametrize("name", CHECKED)
def test_reports_embed_every_figure_as_an_img(executed, name):
    _, runs = executed
    nb, html = runs[name]
    sources = set(re.findall(r'<img[^>]*src="data:image/png;base64,([^"]+)"', html))
    for stem, images in _figure_images(nb).items():
        assert images[0] in sources, f"{name}: {stem} is not an <img> of the HTML report"


@pytest.mark.notebook
@pytest.mark.parametrize("name", CHECKED)
def test_no_figure_warnings_or_figure_reprs(executed, name):
    _, runs = executed
    nb, _ = runs[name]
    for _, output in _outputs(nb):
        text = output.get("text", "") + str(output.get("data", {}).get("text/plain", ""))
        for bad in ("More than 20 figures", "FigureCanvasAgg is non-interactive", "<Figure size"):
            assert bad not in text, f"{name}: {bad!r} in an output"
        assert output.get("name") != "stderr", f"{name}: stderr output {output.get('text', '')[:300]!r}"


@pytest.mark.notebook
def test_unsaved_figures_and_the_explorer_are_shown_too(executed):
    _, runs = executed
    nb, _ = runs["03_nmpc"]
    images = [output for _, output in _outputs(nb) if "image/png" in output.get("data", {})]
    assert len(images) == len(SPECS["03_nmpc"].figures) + 3  # + solve times, backends, explorer
    explorer = [cell for cell in nb.cells if "explorer.show()" in cell.source]
    assert len(explorer) == 1
    kinds = [set(output.get("data", {})) for output in explorer[0].outputs]
    assert any("application/vnd.jupyter.widget-view+json" in k for k in kinds), kinds
    assert sum("image/png" in k for k in kinds) == 1, kinds
