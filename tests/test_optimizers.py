"""The box minimisers of quadlib.tuning.optimizers at a fixed evaluation budget, on costs with known minima."""
from __future__ import annotations

import numpy as np
import pytest

from quadlib.tuning.comparison import compare_tuners
from quadlib.tuning.ga import GAConfig
from quadlib.tuning.optimizers import SEARCH_METHODS, SearchSettings, minimize_box

LOWER, UPPER = np.array([0.01, 0.1, 0.1]), np.array([2.0, 20.0, 5.0])
OPTIMUM = np.array([0.4, 8.0, 1.7])


def log_bowl(X):
    """A bowl in log-gain space, minimum 0 at OPTIMUM."""
    return np.sum(np.log(np.asarray(X) / OPTIMUM) ** 2, axis=-1)


@pytest.mark.parametrize("method", SEARCH_METHODS)
def test_budget_monotone_history_and_determinism(method):
    settings = SearchSettings(method)
    a = minimize_box(log_bowl, LOWER, UPPER, 60, 10, seed=2, settings=settings)
    b = minimize_box(log_bowl, LOWER, UPPER, 60, 10, seed=2, settings=settings)
    assert a.n_evaluations == 60 and len(a.best_by_evaluation) == 60
    assert np.all(np.diff(a.best_by_evaluation) <= 0)
    assert a.cost == a.best_by_evaluation[-1] == pytest.approx(log_bowl(a.x[None])[0])
    assert np.all(a.x >= LOWER) and np.all(a.x <= UPPER)
    np.testing.assert_array_equal(a.x, b.x)
    assert a.cost < a.initial_population_best


def test_cmaes_converges_on_the_bowl():
    res = minimize_box(log_bowl, LOWER, UPPER, 600, 10, seed=0, settings=SearchSettings("cmaes"))
    np.testing.assert_allclose(res.x, OPTIMUM, rtol=1e-3)


def test_bad_search_settings():
    with pytest.raises(ValueError, match="SearchSettings.method"):
        SearchSettings("annealing")
    with pytest.raises(ValueError, match="lower > 0"):
        minimize_box(log_bowl, np.zeros(3), UPPER, 10, 5, 0, SearchSettings("cmaes"))
    with pytest.raises(ValueError, match="max_evaluations"):
        minimize_box(log_bowl, LOWER, UPPER, 0, 5, 0)


def test_compare_tuners_counts_equal_budgets():
    config = GAConfig(generations=2, population=3, t_final=0.5)
    res = compare_tuners(("ga", "cmaes"), seeds=(0, 1), config=config)
    assert res["budget_evaluations"] == 6
    for m in res["methods"].values():
        assert m["n_evaluations"] == [6, 6] and len(m["best_by_evaluation"][0]) == 6
        assert m["min"] <= m["mean"] <= m["max"]
    assert res["best_method"] in ("ga", "cmaes")
    with pytest.raises(ValueError, match="methods"):
        compare_tuners(("simplex",), seeds=(0,), config=config)
