"""The one atomic writer (quadlib.core.io) and the one persistence of both engines' results
(quadlib.simulation.persistence): files are 0644, replaced whole or not at all, and results round-trip."""
from __future__ import annotations

import json
import os
import stat

from dataclasses import fields

import matplotlib.pyplot as plt
import numpy as np
import pytest

from quadlib.control.pd import PDGains

from quadlib.core.io import FILE_MODE, atomic_write, atomic_write_text
from quadlib.reproduction.bench import write_json_atomic
from quadlib.reproduction.plotting import save_figure
from quadlib.reproduction.results import write_json
from quadlib.simulation.closed_loop import Result
from quadlib.simulation.faults import MeasurementDropout, ThrustLoss
from quadlib.simulation.formation import FormationResult, FormationScenario, run_formation
from quadlib.simulation.scenarios import run_chapter4_pd


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.fixture
def private_umask():
    """A umask of 077 (what mkstemp's 0600 would otherwise leak through): the writer must still give 0644."""
    old = os.umask(0o077)
    yield
    os.umask(old)


def test_every_writer_makes_world_readable_files(tmp_path, private_umask):
    assert FILE_MODE == 0o644
    paths = [atomic_write_text(tmp_path / "a.txt", "text"),
             write_json_atomic({"x": 1}, tmp_path / "bench.json"),
             write_json(tmp_path, "table", {"x": 1})]
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    files = save_figure(fig, "4.6", tmp_path / "figures")
    paths += [files.png, files.vector]
    plt.close(fig)
    for p in paths:
        assert _mode(p) == 0o644, (p, oct(_mode(p)))
    assert json.loads((tmp_path / "bench.json").read_text()) == {"x": 1}
    assert sorted(p.name for p in tmp_path.rglob("*")) == sorted(["a.txt", "bench.json", "table.json", "figures",
                                                                 "fig_4_6.png", "fig_4_6.pdf"])   # no temporary files left


def test_a_failing_writer_keeps_the_old_file_and_leaves_nothing(tmp_path):
    target = atomic_write_text(tmp_path / "t.txt", "old")

    def broken(fh):
        fh.write(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(target, broken)
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["t.txt"]


def _assert_same(a, b) -> None:
    """Every dataclass field of two results is equal (arrays exactly, NaN = NaN), dtypes included."""
    for f in fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, np.ndarray):
            assert isinstance(vb, np.ndarray) and va.dtype == vb.dtype, f.name
            np.testing.assert_array_equal(va, vb, err_msg=f.name)
        elif isinstance(va, dict) and va and isinstance(next(iter(va.values())), np.ndarray):
            assert va.keys() == vb.keys(), f.name
            for k in va:
                assert va[k].dtype == vb[k].dtype, (f.name, k)
                np.testing.assert_array_equal(va[k], vb[k], err_msg=f"{f.name}[{k}]")
        else:
            assert va == vb, f.name


def test_single_vehicle_result_round_trips(tmp_path, private_umask):
    """EKF-based PD with a fault: arrays, the optional estimate, info (u_command), signals, flags, counters, meta."""
    r = run_chapter4_pd(PDGains.thesis_table_4_3(), 0.5, ekf=True, seed=2,
                        faults=[MeasurementDropout(0.1, 0.1), ThrustLoss(0.2, 0.1)])
    assert r.x_hat is not None and r.signals and "u_command" in r.info and r.fault_flags
    path = r.save(tmp_path / "single.npz")
    assert _mode(path) == 0o644 and [p.name for p in tmp_path.iterdir()] == ["single.npz"]
    _assert_same(r, Result.load(path))
    full_state = run_chapter4_pd(PDGains.thesis_table_4_3(), 0.2)        # optional arrays absent -> None
    back = Result.load(full_state.save(tmp_path / "plain.npz"))
    assert back.x_hat is None and back.z is None and back.fault_flags == {}
    _assert_same(full_state, back)


def test_formation_result_round_trips(tmp_path, private_umask):
    sc = FormationScenario.thesis("pd", estimator=True, t_final=0.3, seed=4,
                                  faults=(ThrustLoss(0.1, 0.1, agent="F2"),))
    r = run_formation(sc)
    assert r.x_hat is not None and r.u_command is not None and r.fault_flags
    path = r.save(tmp_path / "formation.npz")
    assert _mode(path) == 0o644
    _assert_same(r, FormationResult.load(path))


def test_loading_something_else_names_the_file(tmp_path):
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(ValueError, match=r"other.npz is not a saved Result \(no '_json' entry\)"):
        Result.load(tmp_path / "other.npz")
    r = run_chapter4_pd(PDGains.thesis_table_4_3(), 0.1)
    with pytest.raises(ValueError, match=r"is not a saved FormationResult: missing \['v_ref'"):
        FormationResult.load(r.save(tmp_path / "single.npz"))
