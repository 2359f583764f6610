import os

# Agg for this pytest process only; the notebooks' kernels get matplotlib's inline backend from the
# `quadlib` kernel spec, whatever this variable says.
os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from quadlib.vehicle.params import QuadParams  # noqa: E402


@pytest.fixture
def params() -> QuadParams:
    return QuadParams()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def quick_run(tmp_path_factory):
    """Every notebook executed once in quick mode into a temporary output root (shared by the notebook smoke
    tests and the browser test); returns ``(output_root, index.html)``."""
    from quadlib.reproduction.pipeline import reproduce

    root = tmp_path_factory.mktemp("quick")
    index = reproduce(quick=True, output_root=root, reports_dir=root / "reports", verbose=False)
    return root, index
