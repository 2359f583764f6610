"""The reproduce pipeline under careless and concurrent use: relative folders, two runs at once, a killed run,
unwritable folders, broken results and cache files, the kernel, the command line.  Notebook execution is
replaced by a fake where the behaviour under test is the pipeline's own (the smoke tests run the real ones)."""
from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import subprocess
import sys
import re
import textwrap
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

import quadlib.reproduction.pipeline as pipeline
from quadlib.core.paths import REPO_ROOT
from quadlib.reproduction import publish
from quadlib.reproduction.kernel import INLINE_BACKEND, KERNEL_NAME, PipelineKernelManager, ensure_kernel

NOTEBOOKS = pipeline.available_notebooks()


def fake_execute(write=None):
    """An ``execute_notebook`` stand-in: writes ``write(output_root)`` files and an empty executed notebook."""
    import nbformat

    def execute(name, params, reports_dir, timeout, progress_bar=False, notebooks_dir=None, report_name=None,
                usage=None):
        root = Path(params["OUTPUT_ROOT"])
        profile = params.get("PROFILE", "as_written")
        for rel, text in (write(name) if write else {}).items():
            if profile != "as_written":          # as the notebooks do: figures/<profile>/, results/<profile>/
                top, rest = rel.split("/", 1)
                rel = f"{top}/{profile}/{rest}"
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            (root / rel).write_text(text)
        target = Path(reports_dir) / f"{report_name or name}.ipynb"
        target.parent.mkdir(parents=True, exist_ok=True)
        nb = nbformat.v4.new_notebook()
        nb.cells = [nbformat.v4.new_code_cell("print(1)", outputs=[nbformat.v4.new_output(
            "stream", name="stdout", text=f"saved {root / 'figures' / 'x.png'}\n")])]
        nbformat.write(nb, str(target))
        return target
    return execute


def test_relative_output_root_is_relative_to_the_callers_folder(tmp_path, monkeypatch):
    from quadlib.cli import main
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(pipeline, "execute_notebook", fake_execute(lambda name: {"results/r.json": "{}\n"}))
    assert main(["reproduce", "--quick", "--only", "01", "--output-root", "out", "--serial"]) == 0
    assert (tmp_path / "out" / "results" / "r.json").is_file()
    assert (tmp_path / "out" / "reports" / "index.html").is_file()
    # and the notebooks' setup resolves a relative OUTPUT_ROOT from where it runs, never from notebooks/
    from quadlib.reproduction.notebook import setup
    ctx = setup(True, 0, 1.0, "nb_out")
    assert ctx.figures_dir == tmp_path / "nb_out" / "figures" and ctx.figures_dir.is_dir()
    with pytest.raises(ValueError, match="OUTPUT_ROOT must be a folder path"):
        setup(True, 0, 1.0, 3)


def test_executed_notebook_shows_final_paths_not_staging(tmp_path, monkeypatch):
    monkeypatch.setattr(pipeline, "execute_notebook", fake_execute())
    index = pipeline.reproduce(quick=True, only=["01"], output_root=tmp_path, verbose=False, serial=True)
    executed = (index.parent / f"{NOTEBOOKS[0].name}.ipynb").read_text()
    assert f"saved {tmp_path / 'figures' / 'x.png'}" in executed and publish.STAGING_PREFIX not in executed
    assert publish.STAGING_PREFIX not in (index.parent / f"{NOTEBOOKS[0].name}.html").read_text()


def test_a_second_run_on_the_same_output_root_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(pipeline, "execute_notebook", fake_execute(lambda name: {"results/r.json": "{}\n"}))
    with publish.exclusive(tmp_path):  # another run holds the output root
        with pytest.raises(publish.OutputBusyError, match=f"another `quadlib reproduce` is writing to {tmp_path}"):
            pipeline.reproduce(quick=True, only=["01"], output_root=tmp_path, verbose=False, serial=True)
    assert not (tmp_path / "results").exists()
    pipeline.reproduce(quick=True, only=["01"], output_root=tmp_path, verbose=False, serial=True)  # free again
    assert (tmp_path / "results" / "r.json").is_file()


def _script(body: str) -> str:
    return "import sys; sys.path.insert(0, %r)\n" % str(REPO_ROOT) + textwrap.dedent(body)


def test_a_killed_run_releases_its_lock_and_publishes_nothing(tmp_path):
    """A run killed (SIGKILL) while a notebook has written tables: nothing reaches results/, the lock is gone,
    and the next run cleans the dead run's staging folder."""
    body = f"""
        import time
        from pathlib import Path
        import quadlib.reproduction.pipeline as pipeline
        def execute(name, params, reports_dir, timeout, progress_bar=False, **kwargs):
            (Path(params["OUTPUT_ROOT"]) / "results" / "partial.json").write_text("{{}}")
            print("written", flush=True)
            time.sleep(120)
        pipeline.execute_notebook = execute
        pipeline.reproduce(quick=True, only=["01"], output_root={str(tmp_path)!r}, verbose=False, serial=True)
    """
    proc = subprocess.Popen([sys.executable, "-c", _script(body)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "written"
        pattern = publish.STAGING_PREFIX + f"*/{publish.JOBS_FOLDER}/*/results/partial.json"   # the job's own copy
        staged = list((tmp_path / "reports").glob(pattern))
        assert len(staged) == 1
        with pytest.raises(publish.OutputBusyError):
            with publish.exclusive(tmp_path):
                pass
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert not (tmp_path / "results" / "partial.json").exists()
    with publish.exclusive(tmp_path):  # the kernel dropped the dead run's lock
        staging = publish.start_staging(tmp_path, tmp_path / "reports")
    assert [p.name for p in (tmp_path / "reports").glob(publish.STAGING_PREFIX + "*")] == [staging.name]
    assert not (staging / "results" / "partial.json").exists()


def test_a_run_killed_while_publishing_is_completed_by_the_next(tmp_path):
    reports = tmp_path / "reports"
    reports.mkdir()
    (tmp_path / "results").mkdir()
    staging = publish.start_staging(tmp_path, reports)
    for name in ("a.json", "b.json"):
        (staging / "results" / name).write_text(name)
    publish.atomic_write_text(staging / publish._PUBLISHING_MARKER, json.dumps({"output_root": str(tmp_path)}))
    os.replace(staging / "results" / "a.json", tmp_path / "results" / "a.json")  # killed after one rename
    fresh = publish.start_staging(tmp_path, reports)  # the next run rolls the publication forward
    assert (tmp_path / "results" / "b.json").read_text() == "b.json" and not staging.exists()
    assert (fresh / "results" / "b.json").is_file()


def test_unwritable_figures_folder_is_named_and_nothing_is_left_behind(tmp_path, monkeypatch):
    """``figures`` that cannot take a file (as a regular file here, as a read-only folder for a normal user in
    the next test): a clear error naming the real folder, results/ untouched, no staging left."""
    monkeypatch.setattr(pipeline, "execute_notebook", fake_execute(lambda name: {"results/new.json": "{}"}))
    (tmp_path / "figures").write_text("not a folder")
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "old.json").write_text("{}")
    with pytest.raises(ValueError, match=f"the figures folder {tmp_path / 'figures'} is not writable"):
        pipeline.reproduce(quick=True, only=["01"], output_root=tmp_path, verbose=False, serial=True)
    assert sorted(p.name for p in (tmp_path / "results").iterdir()) == ["old.json"]
    assert not list((tmp_path / "reports").glob(publish.STAGING_PREFIX + "*"))


@pytest.fixture
def world_traversable_tmp():
    """A temporary folder under the system's temp folder that ``nobody`` can enter (pytest's is root-only)."""
    import shutil
    import tempfile
    folder = Path(tempfile.mkdtemp(prefix="quadlib-test-"))
    os.chmod(folder, 0o755)
    yield folder
    for path in [folder, *folder.rglob("*")]:
        if path.is_dir():
            os.chmod(path, 0o755)
    shutil.rmtree(folder)


@pytest.mark.parametrize("folder", ["figures", "results", "reports"])
def test_read_only_output_folder_for_a_normal_user(world_traversable_tmp, folder):
    """A read-only ``figures/``, ``results/`` or reports folder for an unprivileged user (root, who could write
    anywhere, runs the command in a forked child that drops to ``nobody``): the error names the real folder,
    nothing runs, figures/ and results/ are untouched, no staging is left."""
    root = world_traversable_tmp / "out"
    for path in (root, root / "results", root / "reports", root / "figures"):
        path.mkdir()
    (root / "figures" / "fig_4_6.png").write_bytes(b"old")
    (root / "results" / "table.json").write_text("{}")
    as_nobody = os.geteuid() == 0
    if as_nobody:
        for path in (root, root / "results", root / "reports", root / "figures"):
            os.chown(path, 65534, 65534)
    os.chmod(root / folder, 0o555)
    # import here what the run imports lazily: the child as nobody cannot read the root-only interpreter
    pipeline.check_parameters(pipeline.NOTEBOOKS_DIR / f"{NOTEBOOKS[0].name}.ipynb", {"QUICK": True})
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: maybe drop privileges, run, send back the error text
        message = "no error"
        try:
            os.close(read_end)
            if as_nobody:
                os.setgid(65534)
                os.setuid(65534)
            pipeline.reproduce(quick=True, only=["01"], output_root=root, verbose=False, serial=True)
        except BaseException as exc:  # noqa: BLE001 (reported to the parent)
            message = f"{type(exc).__name__}: {exc}"
        finally:
            os.write(write_end, message.encode())
            os._exit(0)
    os.close(write_end)
    with os.fdopen(read_end) as fh:
        message = fh.read()
    os.waitpid(pid, 0)
    os.chmod(root / folder, 0o755)
    assert message.startswith(f"ValueError: the {folder} folder {root / folder} is not writable (Permission denied)")
    assert [p.name for p in (root / "figures").iterdir()] == ["fig_4_6.png"]
    assert (root / "figures" / "fig_4_6.png").read_bytes() == b"old"
    assert [p.name for p in (root / "results").iterdir()] == ["table.json"]
    assert not list((root / "reports").glob(publish.STAGING_PREFIX + "*"))


def test_a_failing_publication_names_the_real_folder_and_the_next_run_completes_it(tmp_path, monkeypatch):
    monkeypatch.setattr(pipeline, "execute_notebook", fake_execute(lambda name: {"figures/f.png": "png"}))
    real_replace = os.replace

    def refuse_figures(src, dst):
        if Path(dst).parent == tmp_path / "figures":
            raise PermissionError(13, "Permission denied")
        return real_replace(src, dst)

    monkeypatch.setattr(publish.os, "replace", refuse_figures)
    with pytest.raises(OSError, match=f"cannot write {tmp_path / 'figures'}"):
        pipeline.reproduce(quick=True, only=["01"], output_root=tmp_path, verbose=False, serial=True)
    monkeypatch.setattr(publish.os, "replace", real_replace)
    monkeypatch.setattr(pipeline, "execute_notebook", fake_execute())
    pipeline.reproduce(quick=True, only=["01"], output_root=tmp_path, verbose=False, serial=True)
    assert (tmp_path / "figures" / "f.png").read_text() == "png"


def test_index_lists_every_notebook_also_after_only(tmp_path, monkeypatch):
    monkeypatch.setattr(pipeline, "execute_notebook",
                        fake_execute(lambda name: {f"figures/fig_{name[:2]}.png": "x", f"results/{name}.json": "{}"}))
    pipeline.reproduce(quick=True, output_root=tmp_path, verbose=False, serial=True)
    index = pipeline.reproduce(quick=True, only=["06"], output_root=tmp_path, verbose=False, serial=True)
    text = index.read_text()
    for spec in NOTEBOOKS:
        assert f'href="{spec.name}.html"' in text and spec.summary.split(":")[0][:30] in text
    manifest = json.loads((index.parent / "manifest.json").read_text())
    assert sorted(manifest) == sorted(entry.name for entry in pipeline.report_entries(NOTEBOOKS))
    assert "02_ga_pd.as_run" in manifest
    assert manifest["01_quadrotor_model"]["figures"] == ["figures/fig_01.png"]


def test_every_parameter_is_checked_before_anything_runs(tmp_path, monkeypatch):
    ran = []
    monkeypatch.setattr(pipeline, "execute_notebook", lambda *a, **k: ran.append(a))
    with pytest.raises(ValueError, match=r"unknown parameter\(s\) \['QUIKC'\]"):
        pipeline.reproduce(quick=True, output_root=tmp_path, extra_parameters={"QUIKC": 1}, verbose=False, serial=True)
    assert ran == []


def test_command_line_parameters(tmp_path, monkeypatch, capsys):
    from quadlib.cli import main, parameter_value
    assert [parameter_value(v) for v in ("3", "0.5", "True", "'x'", "ipopt")] == [3, 0.5, True, "x", "ipopt"]
    assert main(["reproduce", "--quick", "--output-root", str(tmp_path), "-p", "QUIKC", "1"]) == 1
    assert "unknown parameter(s) ['QUIKC']" in capsys.readouterr().err


def test_make_lab_takes_arguments_and_works_as_root():
    out = subprocess.run(["make", "-n", "lab", "ARGS=--no-browser --port 8899"], cwd=REPO_ROOT, capture_output=True,
                         text=True, check=True).stdout
    lab = [line for line in out.splitlines() if "jupyter lab" in line]
    assert lab and lab[-1].endswith("--no-browser --port 8899")
    assert ("--allow-root" in lab[-1]) == (os.geteuid() == 0)
    assert not re.search(r"^\s*export\s+MPLBACKEND", (REPO_ROOT / "Makefile").read_text(), re.M)


# --- the kernel --------------------------------------------------------------------------------------------

def test_the_quadlib_kernel_runs_this_venv_with_the_inline_backend():
    spec = json.loads((ensure_kernel() / "kernel.json").read_text())
    assert Path(spec["argv"][0]) == Path(sys.executable)
    assert spec["env"] == {"MPLBACKEND": INLINE_BACKEND}


def test_the_pipeline_kernel_manager_uses_only_the_venvs_kernel():
    from jupyter_client.kernelspec import NoSuchKernel
    km = PipelineKernelManager(kernel_name=KERNEL_NAME)
    assert km.transport == "ipc"
    assert km.kernel_spec.argv[0] == sys.executable
    assert km.kernel_spec_manager.kernel_dirs == [str(Path(sys.prefix) / "share" / "jupyter" / "kernels")]
    with ThreadPoolExecutor(1) as pool, pytest.raises(NoSuchKernel):  # (its own thread: no running event loop)
        pool.submit(asyncio.run, PipelineKernelManager(kernel_name="python3").start_kernel()).result()


# --- broken results and cache files ------------------------------------------------------------------------

@pytest.mark.parametrize("content, what", [("", "is not valid JSON"), ('{"PD": {"x": ', "is not valid JSON"),
                                           ('"hello"', "holds a JSON str"), ("[1, 2]", "holds a JSON list")])
def test_broken_results_files_are_reported_with_their_name(tmp_path, content, what):
    from quadlib.reproduction.report import evaluate_claims
    (tmp_path / "table_4_5_full_state.json").write_text(content)
    with pytest.raises(ValueError, match=f"results file {tmp_path / 'table_4_5_full_state.json'} {what}"):
        evaluate_claims(tmp_path)


def _table(value):
    return {c: {a: {"error_pct": value if (c, a) == ("NMPC", "x") else 1.0} for a in "xyz"} for c in ("PD", "NMPC")}


def test_nan_and_text_values_are_not_evaluated_never_fail(tmp_path):
    from quadlib.reproduction.report import evaluate_claims
    claim = "NMPC's tracking error beats PD's on x, y, z (full state)"
    for value, why in ((math.nan, "is NaN"), ("abc", "is 'abc', not a number"), (None, "missing")):
        text = json.dumps(_table(value), allow_nan=True)
        (tmp_path / "table_4_5_full_state.json").write_text(text)
        verdict = next(c for c in evaluate_claims(tmp_path) if c.claim == claim)
        assert verdict.verdict == "NOT EVALUATED", (value, verdict)
        assert f"table_4_5_full_state.json NMPC/x/error_pct {why}" in verdict.evidence
    (tmp_path / "formation_summary.json").write_text('{"final_distance_m": [NaN, 2.83]}')
    formation = next(c for c in evaluate_claims(tmp_path) if "V shape" in c.claim)
    assert formation.verdict == "NOT EVALUATED" and "formation_summary.json final_distance_m" in formation.evidence


def test_a_truncated_cache_file_is_a_cache_miss(tmp_path):
    from quadlib.simulation.closed_loop import Result
    from quadlib.simulation.scenarios import cached_run

    def compute():
        return Result(t=np.arange(3.0), x=np.zeros((3, 12)), u=np.zeros((2, 4)), x_ref=np.zeros((3, 12)),
                      meta={"run": "a"})

    path = tmp_path / "cache" / "run.npz"
    compute().save(path)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    calls = []
    result = cached_run(path, {"run": "a"}, lambda: calls.append(1) or compute())
    assert calls == [1] and result.meta == {"run": "a"}
    assert cached_run(path, {"run": "a"}, lambda: pytest.fail("the rewritten cache is used")).meta == {"run": "a"}
    path.write_bytes(b"")
    assert cached_run(path, {"run": "a"}, compute).meta == {"run": "a"}
