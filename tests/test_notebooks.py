"""Notebook smoke tests: every numbered notebook runs in quick mode and writes what it promises."""
import json

import pytest

from quadlib.core.paths import NOTEBOOKS_DIR
from quadlib.reproduction.index_page import read_manifest
from quadlib.reproduction.offline_html import MATHJAX_CONFIG, MATHJAX_DIRNAME, external_loads, mathjax_configs_requested
from quadlib.reproduction.pipeline import available_notebooks, check_parameters, execute_notebook, reproduce

NOTEBOOKS = available_notebooks()


def test_notebooks_are_committed_clean():
    import nbformat
    assert len(NOTEBOOKS) >= 2
    for spec in NOTEBOOKS:
        nb = nbformat.read(str(NOTEBOOKS_DIR / f"{spec.name}.ipynb"), as_version=4)
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert "parameters" in code[0].metadata.get("tags", []), spec.name
        for name in ("QUICK", "SEED", "T_FINAL", "OUTPUT_ROOT"):
            assert name in code[0].source, (spec.name, name)
        assert all(not c.get("outputs") for c in code), f"{spec.name} committed with outputs"


@pytest.mark.notebook
@pytest.mark.parametrize("spec", NOTEBOOKS, ids=[nb.name for nb in NOTEBOOKS])
def test_notebook_quick_mode_outputs(quick_run, spec):
    """Under every profile it runs under: the files it promises, and its figures as images in cell outputs."""
    root, _ = quick_run
    for profile in spec.profiles:
        figures, tables = spec.outputs(profile)
        sub = "" if profile == "as_written" else profile
        for fig in figures:
            path = root / "figures" / sub / fig
            assert path.exists() and path.stat().st_size > 1000, path
        for res in tables:
            path = root / "results" / sub / res
            assert path.exists(), path
            if res.endswith(".json"):
                json.loads(path.read_text())
        key = spec.name if profile == "as_written" else f"{spec.name}.{profile}"
        text = (root / "reports" / f"{key}.html").read_text()
        # images in cell outputs, not anywhere in the page (nbconvert's CSS holds base64 PNGs of its own)
        saved = [f for f in read_manifest(root / "reports")[key]["figures"] if f.endswith(".png")]
        assert len(output_images(text)) >= len(saved) >= len(figures), (key, saved)
        assert external_loads(text) == [], key
        for noise in ("TqdmWarning", "IProgress not found", "KeyboardInterrupt", "running over TCP", ".staging-"):
            assert noise not in text, (key, noise)


def output_images(page: str) -> list[str]:
    """``src`` of every <img> inside a cell output of an nbconvert page."""
    from bs4 import BeautifulSoup
    soup = BeautifulSoup(page, "html.parser")
    return [img.get("src", "") for img in soup.select(".jp-OutputArea-output img")
            if img.get("src", "").startswith("data:image/")]


@pytest.mark.notebook
def test_every_file_the_run_writes_is_world_readable(quick_run):
    root, _ = quick_run
    files = [p for p in root.rglob("*") if p.is_file()]
    assert len(files) > 100
    wrong = sorted(f"{oct(p.stat().st_mode & 0o777)} {p.relative_to(root)}" for p in files
                   if p.stat().st_mode & 0o777 != 0o644)
    assert wrong == []


@pytest.mark.notebook
def test_reports_ask_mathjax_only_for_what_the_local_copy_holds(quick_run):
    _, index = quick_run
    for spec in NOTEBOOKS:
        requested = mathjax_configs_requested((index.parent / f"{spec.name}.html").read_text())
        assert requested == list(MATHJAX_CONFIG)
        for name in requested:
            assert (index.parent / MATHJAX_DIRNAME / "config" / f"{name}.js").is_file(), name


@pytest.mark.notebook
def test_index_links_every_report(quick_run):
    _, index = quick_run
    text = index.read_text()
    for spec in NOTEBOOKS:
        assert f'href="{spec.name}.html"' in text
        for profile in spec.profiles[1:]:
            assert f'href="{spec.name}.{profile}.html"' in text


def test_unknown_notebook_parameter_is_an_error():
    with pytest.raises(ValueError, match="unknown parameter"):
        check_parameters(NOTEBOOKS_DIR / f"{NOTEBOOKS[0].name}.ipynb", {"QUIKC": True})


def test_failing_cell_names_notebook_and_cell(tmp_path):
    from quadlib.reproduction.pipeline import NotebookExecutionError
    with pytest.raises(NotebookExecutionError, match=r"notebook 01_quadrotor_model: cell \d+"):
        # a negative T_FINAL is rejected by the notebook's setup cell
        execute_notebook("01_quadrotor_model", {"QUICK": True, "T_FINAL": -1.0, "OUTPUT_ROOT": str(tmp_path)},
                         tmp_path, timeout=120)


@pytest.mark.notebook
def test_every_reported_key_has_a_counterpart(quick_run):
    from quadlib.reproduction.report import missing_counterparts
    root, _ = quick_run
    assert missing_counterparts(root / "results") == []


@pytest.mark.notebook
def test_quick_reruns_are_byte_identical(quick_run, tmp_path):
    """Two quick-mode runs give byte-identical tables and figures (seeded RNGs, stripped PNG metadata)."""
    from quadlib.reproduction.results import TIMING_RESULTS
    first, _ = quick_run
    reproduce(quick=True, output_root=tmp_path, reports_dir=tmp_path / "reports", verbose=False)
    compared = 0
    for sub, pattern in (("results", "*.json"), ("results", "*.md"), ("figures", "*.png")):
        for a in sorted((first / sub).glob(pattern)):
            if a.name in TIMING_RESULTS:
                continue
            b = tmp_path / sub / a.name
            assert b.exists(), b
            assert a.read_bytes() == b.read_bytes(), f"{sub}/{a.name} differs between two runs"
            compared += 1
    assert compared >= 20


def test_interrupted_reproduce_leaves_previous_results_intact(tmp_path, monkeypatch):
    """A failing notebook must not touch the existing figures/ and results/."""
    import quadlib.reproduction.pipeline as pipeline
    (tmp_path / "results").mkdir()
    (tmp_path / "figures").mkdir()
    previous = tmp_path / "results" / "table_4_2_model.json"
    previous.write_text('{"old": true}\n')

    def fail_on_second(name, params, reports_dir, timeout, progress_bar=False, **kwargs):
        # the first notebook writes into the staging folder, the second one "crashes"
        if name == "01_quadrotor_model":
            (pipeline.Path(params["OUTPUT_ROOT"]) / "results" / "table_4_2_model.json").write_text('{"new": true}\n')
            target = reports_dir / f"{name}.ipynb"
            import nbformat
            nbformat.write(nbformat.v4.new_notebook(), str(target))
            return target
        raise pipeline.NotebookExecutionError(f"notebook {name}: cell 3 failed")

    monkeypatch.setattr(pipeline, "execute_notebook", fail_on_second)
    with pytest.raises(pipeline.NotebookExecutionError):
        pipeline.reproduce(quick=True, only=["01", "02"], output_root=tmp_path, reports_dir=tmp_path / "reports",
                           verbose=False, serial=True)
    assert previous.read_text() == '{"old": true}\n'
    # and a successful run moves the staged files into place
    monkeypatch.setattr(pipeline, "execute_notebook", fail_on_second)
    pipeline.reproduce(quick=True, only=["01"], output_root=tmp_path, reports_dir=tmp_path / "reports", verbose=False,
                       serial=True)
    assert previous.read_text() == '{"new": true}\n'
    assert not list((tmp_path / "reports").glob(".staging*"))


PROFILE_NOTEBOOKS = ("02_ga_pd", "03_nmpc", "04_ekf", "05_formation")


def test_notebooks_02_to_05_declare_the_profile_parameter():
    import papermill
    for name in PROFILE_NOTEBOOKS:
        params = papermill.inspect_notebook(str(NOTEBOOKS_DIR / f"{name}.ipynb"))
        assert params["PROFILE"]["default"] == '"as_written"', name


def test_an_unknown_profile_stops_the_notebook_naming_profile(tmp_path):
    from quadlib.reproduction.pipeline import NotebookExecutionError
    with pytest.raises(NotebookExecutionError, match=r"notebook 03_nmpc: cell \d+ .*PROFILE must be one of "
                                                     r"\['as_run', 'as_written'\], got 'as_planned'"):
        execute_notebook("03_nmpc", {"QUICK": True, "PROFILE": "as_planned", "OUTPUT_ROOT": str(tmp_path)},
                         tmp_path, timeout=120)
    assert not (tmp_path / "results" / "as_planned").exists()
