"""The reproduce pipeline on Dask, with tiny real notebooks made in a temporary folder: jobs that overlap in
time, dependency order, exact per-job attribution of the files written, PROFILE passing, a failure that
cancels the running jobs and publishes nothing, the lock.  Nothing here asserts a duration: jobs meet through
marker files (with a generous deadline only so that a broken pipeline cannot hang the suite)."""
from __future__ import annotations

import json
import os
import textwrap
import time
from pathlib import Path

import nbformat
import pytest

import quadlib.reproduction.pipeline as pipeline
from quadlib.reproduction import jobs, publish
from quadlib.reproduction.pipeline import NotebookSpec

WAIT = textwrap.dedent("""
    import time
    from pathlib import Path
    def wait_for(path, seconds=120):
        deadline = time.monotonic() + seconds
        while not Path(path).exists():
            if time.monotonic() > deadline:
                raise TimeoutError(f"{path} never appeared")
            time.sleep(0.05)
""")


def make_notebook(folder: Path, name: str, body: str, profile: bool = False) -> None:
    """``folder/name.ipynb``: a parameters cell (QUICK, OUTPUT_ROOT and, if ``profile``, PROFILE), then ``body``."""
    params = "QUICK = False\nOUTPUT_ROOT = None\n" + ('PROFILE = "as_written"\n' if profile else "")
    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": "quadlib", "display_name": "quadlib", "language": "python"}
    nb.cells = [nbformat.v4.new_code_cell(params, metadata={"tags": ["parameters"]}),
                nbformat.v4.new_code_cell(WAIT + "root = Path(OUTPUT_ROOT)\n"),
                nbformat.v4.new_code_cell(textwrap.dedent(body))]
    folder.mkdir(parents=True, exist_ok=True)
    nbformat.write(nb, str(folder / f"{name}.ipynb"))


def test_jobs_overlap_run_in_dependency_order_and_each_owns_what_it_wrote(tmp_path):
    nbs, out, meet = tmp_path / "notebooks", tmp_path / "out", tmp_path / "meet"
    meet.mkdir()
    # 01_a runs beside 03_c: it waits until a 03_c job has written its files, then writes its own
    make_notebook(nbs, "01_a", f"""
        wait_for({str(meet / 'c_wrote')!r})
        (root / "results" / "a.json").write_text('"a"')
    """)
    make_notebook(nbs, "02_b", """
        a = (root / "results" / "a.json").read_text()      # fails unless 01_a has finished and been merged
        (root / "results" / "b.json").write_text(a + '+"b"')
    """)
    make_notebook(nbs, "03_c", f"""
        import json
        (root / "results" / PROFILE).mkdir(parents=True, exist_ok=True)
        (root / "results" / PROFILE / "c.json").write_text(json.dumps(PROFILE))
        (root / "figures" / PROFILE).mkdir(parents=True, exist_ok=True)
        (root / "figures" / PROFILE / "fig_c.png").write_bytes(b"png")
        Path({str(meet / 'c_wrote')!r}).touch()
    """, profile=True)
    specs = (NotebookSpec("01_a", "first"), NotebookSpec("02_b", "second", after=("01_a",)),
             NotebookSpec("03_c", "third", profiles=("as_written", "as_run")))
    (out / "results").mkdir(parents=True)
    (out / "results" / "old.json").write_text("{}")
    index = pipeline.reproduce(quick=True, output_root=out, notebooks_dir=nbs, notebooks=specs, workers=2,
                               verbose=False)
    assert (out / "results" / "b.json").read_text() == '"a"+"b"'
    assert json.loads((out / "results" / "as_run" / "c.json").read_text()) == "as_run"
    assert json.loads((out / "results" / "as_written" / "c.json").read_text()) == "as_written"
    assert (out / "results" / "old.json").read_text() == "{}"
    manifest = json.loads((index.parent / "manifest.json").read_text())
    assert sorted(manifest) == ["01_a", "02_b", "03_c", "03_c.as_run"]
    assert manifest["01_a"]["results"] == ["results/a.json"] and manifest["01_a"]["figures"] == []
    assert manifest["02_b"]["results"] == ["results/b.json"]
    assert manifest["03_c.as_run"]["results"] == ["results/as_run/c.json"]
    assert manifest["03_c.as_run"]["figures"] == ["figures/as_run/fig_c.png"]
    assert manifest["03_c"]["results"] == ["results/as_written/c.json"]
    assert all(entry["kernel_cpu_seconds"] > 0 for entry in manifest.values())     # read from each kernel
    reports = index.parent
    for key in ("01_a", "02_b", "03_c", "03_c.as_run"):
        assert (reports / f"{key}.ipynb").is_file() and (reports / f"{key}.html").is_file()
        assert f'href="{key}.html"' in index.read_text()
    assert not list(reports.glob(publish.STAGING_PREFIX + "*"))


def test_a_failing_job_cancels_the_running_ones_and_publishes_nothing(tmp_path):
    nbs, out, meet = tmp_path / "notebooks", tmp_path / "out", tmp_path / "meet"
    meet.mkdir()
    make_notebook(nbs, "01_slow", f"""
        import os
        (root / "results" / "slow.json").write_text("{{}}")
        Path({str(meet / 'slow_pid')!r}).write_text(str(os.getpid()))
        time.sleep(600)
        Path({str(meet / 'slow_finished')!r}).touch()
    """)
    make_notebook(nbs, "02_ok", """(root / "results" / "ok.json").write_text("{}")""")
    make_notebook(nbs, "03_bad", f"""
        wait_for({str(meet / 'slow_pid')!r})
        raise RuntimeError("broken on purpose")
    """)
    specs = (NotebookSpec("01_slow", "slow"), NotebookSpec("02_ok", "ok"), NotebookSpec("03_bad", "bad"))
    (out / "results").mkdir(parents=True)
    (out / "results" / "old.json").write_text("{}")
    with pytest.raises(pipeline.NotebookExecutionError,
                       match=r"notebook 03_bad: cell 3 .* failed with RuntimeError: broken on purpose"):
        pipeline.reproduce(quick=True, output_root=out, notebooks_dir=nbs, notebooks=specs, workers=2, verbose=False)
    assert sorted(p.name for p in (out / "results").iterdir()) == ["old.json"]      # ok.json not published
    assert not (out / "figures").exists() or not any((out / "figures").iterdir())
    assert not list((out / "reports").glob(publish.STAGING_PREFIX + "*"))
    pid = int((meet / "slow_pid").read_text())
    deadline = time.monotonic() + 60                     # the kernel exits with its worker (parent poller, 1 s)
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _alive(pid), "the slow notebook's kernel is still running after the run failed"
    assert not (meet / "slow_finished").exists()
    with publish.exclusive(out):                         # and the lock is free again
        pass


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:                                                  # a zombie is dead
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def test_profiles_need_a_profile_parameter(tmp_path):
    nbs = tmp_path / "notebooks"
    make_notebook(nbs, "01_a", "pass")
    specs = (NotebookSpec("01_a", "first", profiles=("as_written", "as_run")),)
    with pytest.raises(ValueError, match=r"notebook 01_a lists the profiles \('as_written', 'as_run'\) but its "
                                         r"parameters cell declares no PROFILE"):
        pipeline.reproduce(quick=True, output_root=tmp_path / "out", notebooks_dir=nbs, notebooks=specs)
    assert not (tmp_path / "out" / "results").exists()


def test_a_second_parallel_run_is_refused_before_any_job(tmp_path):
    nbs = tmp_path / "notebooks"
    make_notebook(nbs, "01_a", """(root / "results" / "a.json").write_text("{}")""")
    with publish.exclusive(tmp_path / "out"):
        with pytest.raises(publish.OutputBusyError):
            pipeline.reproduce(quick=True, output_root=tmp_path / "out", notebooks_dir=nbs,
                               notebooks=(NotebookSpec("01_a", "a"),), workers=2)
    assert not (tmp_path / "out" / "results").exists()


def test_job_plan_order_priorities_and_bad_dependencies():
    specs = (NotebookSpec("01", "x"), NotebookSpec("02", "x", profiles=("as_written", "as_run")),
             NotebookSpec("05", "x", after=("02",)), NotebookSpec("06", "x", after=("01", "02", "05")))
    plan = jobs.plan_jobs(specs, specs)
    keys = [j.key for j in plan]
    assert keys.index("02") < keys.index("05") < keys.index("06") and keys.index("01") < keys.index("06")
    by_key = {j.key: j for j in plan}
    assert by_key["05"].after == ("02", "02.as_run")
    assert by_key["02.as_run"].pass_profile and by_key["02"].pass_profile and not by_key["01"].pass_profile
    assert by_key["02"].priority > by_key["01"].priority > by_key["06"].priority
    assert [j.key for j in jobs.plan_jobs(specs, specs[2:3])] == ["05"]     # --only 05: 02's results exist
    assert by_key["02.as_run"].after == () and by_key["02"].after == ()
    in_order = (NotebookSpec("02", "x", profiles=("as_written", "as_run"), profiles_in_order=True),)
    assert {j.key: j.after for j in jobs.plan_jobs(in_order, in_order)} == {"02": (), "02.as_run": ("02",)}
    with pytest.raises(ValueError, match="after names '04', which is no notebook"):
        jobs.plan_jobs((NotebookSpec("05", "x", after=("04",)),), ())
    cyclic = (NotebookSpec("01", "x", after=("02",)), NotebookSpec("02", "x", after=("01",)))
    with pytest.raises(ValueError, match="form a cycle"):
        jobs.plan_jobs(cyclic, cyclic)
    with pytest.raises(ValueError, match="profiles must be distinct names"):
        NotebookSpec("01", "x", profiles=("as_run", "as_run"))


def test_the_real_notebooks_dependencies():
    by_name = {s.name: s for s in pipeline.NOTEBOOKS}
    assert set(by_name["05_formation"].after) >= {"02_ga_pd"}
    assert set(by_name["04_ekf"].after) >= {"02_ga_pd", "03_nmpc"}
    assert set(by_name["06_reproduction_report"].after) == set(by_name) - {"06_reproduction_report"}
    plan = jobs.plan_jobs(pipeline.NOTEBOOKS, pipeline.NOTEBOOKS)
    assert plan[-1].notebook == "06_reproduction_report"


def test_a_profile_that_writes_other_files_declares_them():
    spec = NotebookSpec("04", "x", ("fig_a.png", "fig_b.png"), ("t.json",), profiles=("as_written", "as_run"),
                        other_outputs=(("as_run", ("fig_a.png",), ("t.json", "u.json")),))
    assert spec.outputs("as_written") == (("fig_a.png", "fig_b.png"), ("t.json",))
    assert spec.outputs("as_run") == (("fig_a.png",), ("t.json", "u.json"))
    with pytest.raises(ValueError, match="does not run under profile 'fast'"):
        spec.outputs("fast")
    with pytest.raises(ValueError, match=r"other_outputs entries are \(profile, figures, results\)"):
        NotebookSpec("04", "x", other_outputs=(("as_run", (), ()),))
