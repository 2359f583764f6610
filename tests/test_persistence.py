"""The one atomic writer (quadlib.core.io) and the one persistence of both engines' results
(quadlib.simulation.persistence): files are 0644, replaced whole or not at all, and results round-trip."""
from __future__ import annotations

import json
import os
import stat

import matplotlib.pyplot as plt
import pytest

from quadlib.core.io import FILE_MODE, atomic_write, atomic_write_text
from quadlib.reproduction.bench import write_json_atomic
from quadlib.reproduction.plotting import save_figure
from quadlib.reproduction.results import write_json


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
    paths.append(save_figure(fig, "4.6", tmp_path / "figures"))
    plt.close(fig)
    for p in paths:
        assert _mode(p) == 0o644, (p, oct(_mode(p)))
    assert json.loads((tmp_path / "bench.json").read_text()) == {"x": 1}
    assert sorted(p.name for p in tmp_path.rglob("*")) == sorted(["a.txt", "bench.json", "table.json", "figures",
                                                                 "fig_4_6.png"])   # no temporary files left


def test_a_failing_writer_keeps_the_old_file_and_leaves_nothing(tmp_path):
    target = atomic_write_text(tmp_path / "t.txt", "old")

    def broken(fh):
        fh.write(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(target, broken)
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["t.txt"]
