import os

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
