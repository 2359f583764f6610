"""Box-constrained minimisers of a batch cost ``cost(X: (B, n)) -> (B,)`` for the PD tunings (sections 4.2.3, 5.2.2.4).

Three methods, all counted in evaluations of the cost (one closed-loop simulation each) so that they can be
compared at an equal budget (``python -m quadlib bench ga``, :mod:`quadlib.reproduction.bench`):

* ``'ga'`` -- pymoo's single-objective ``GA`` as the project first used it (``as_written``): uniform random
  initial population, binary tournament, simulated-binary crossover (SBX, eta 15) and polynomial mutation
  (eta 20) on the gains themselves, duplicates eliminated.
* ``'ga_log'`` -- the same GA searching the *logarithm* of each gain (the boxes span two decades:
  [0.01, 2], [0.1, 20]) with a stronger mutation (polynomial, eta 5); the initial population is uniform in
  log space.  Nothing of the thesis's gains is used.
* ``'cmaes'`` -- CMA-ES (``cma``, the reference implementation) on the log-scaled box mapped to [0, 1]^n,
  started at the centre with sigma0 = 0.3, population = the GA's population, bounds handled by ``cma``'s
  boundary transformation; its normal draws come from the run's ``numpy.random.Generator``.

Each run stops at ``max_evaluations``; the best cost after every evaluation is recorded
(:attr:`SearchResult.best_by_evaluation`) for the convergence plot.  ``'cmaes'`` is the default: at the thesis's
budget (15 x 15 = 225 evaluations, 5 seeds) it has the lowest mean J_G and beats the Table 4.3 gains on every
seed, where the first GA does not (``results/ga_comparison.json``, ``python -m quadlib bench ga``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from quadlib.core.validate import finite_array, positive, positive_int

#: Search methods of :class:`SearchSettings`.
SEARCH_METHODS = ("ga", "ga_log", "cmaes")


@dataclass(frozen=True)
class SearchSettings:
    """Which minimiser tunes the gains, and its knobs.

    Attributes
    ----------
    method : one of :data:`SEARCH_METHODS`
    cmaes_sigma0 : CMA-ES initial step size in the normalised [0, 1]^n box [-]
    mutation_eta : distribution index of the polynomial mutation of ``'ga_log'`` (smaller = larger jumps)
    """

    method: str = "cmaes"
    cmaes_sigma0: float = 0.3
    mutation_eta: float = 5.0

    def __post_init__(self) -> None:
        if self.method not in SEARCH_METHODS:
            raise ValueError(f"SearchSettings.method must be one of {SEARCH_METHODS}, got {self.method!r}")
        positive("SearchSettings.cmaes_sigma0", self.cmaes_sigma0)
        positive("SearchSettings.mutation_eta", self.mutation_eta)


@dataclass
class SearchResult:
    """Best point ``x`` (in the caller's units), its cost, the best cost after each evaluation and per
    generation, the initial population's best, and the number of evaluations spent."""

    x: np.ndarray
    cost: float
    best_by_evaluation: list[float]
    best_per_generation: list[float]
    initial_population_best: float
    n_evaluations: int
    method: str = ""
    extra: dict = field(default_factory=dict)


class _Box:
    """The search coordinates: the caller's box itself (``log=False``) or the unit cube in log space."""

    def __init__(self, lower, upper, log: bool) -> None:
        self.lower = finite_array("lower", lower)
        self.upper = finite_array("upper", upper, self.lower.shape)
        if np.any(self.upper <= self.lower):
            raise ValueError(f"bounds must satisfy lower < upper, got lower={self.lower}, upper={self.upper}")
        if log and np.any(self.lower <= 0):
            raise ValueError(f"a log-scaled search needs lower > 0, got lower={self.lower}")
        self.log = log

    @property
    def search_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        if self.log:
            return np.zeros(self.lower.size), np.ones(self.lower.size)
        return self.lower, self.upper

    def to_user(self, u: np.ndarray) -> np.ndarray:
        lo, hi = self.search_bounds
        u = np.clip(u, lo, hi)
        if self.log:
            llo, lhi = np.log(self.lower), np.log(self.upper)
            return np.exp(llo + u * (lhi - llo))
        return u


class _Tracker:
    """Counts evaluations, keeps the best-so-far after each one, stops the caller at the budget."""

    def __init__(self, batch_cost, box: _Box, max_evaluations: int, progress) -> None:
        self.batch_cost, self.box, self.budget, self.progress = batch_cost, box, max_evaluations, progress
        self.best_by_evaluation: list[float] = []
        self.best_cost, self.best_x = np.inf, None

    @property
    def remaining(self) -> int:
        return self.budget - len(self.best_by_evaluation)

    def evaluate(self, U: np.ndarray) -> np.ndarray:
        """Costs of the unit-cube points ``U`` (B, n); only the first ``remaining`` are simulated (the rest
        get +inf, and the search stops)."""
        U = np.atleast_2d(U)
        n = min(U.shape[0], self.remaining)
        F = np.full(U.shape[0], np.inf)
        if n > 0:
            X = self.box.to_user(U[:n])
            F[:n] = np.asarray(self.batch_cost(X), dtype=float).reshape(-1)
            for i in range(n):
                if F[i] < self.best_cost:
                    self.best_cost, self.best_x = float(F[i]), X[i].copy()
                self.best_by_evaluation.append(self.best_cost)
            self.progress.update(n)
            self.progress.set_postfix(best=f"{self.best_cost:.4g}")
        return F


def minimize_box(batch_cost, lower, upper, max_evaluations: int, population: int, seed: int,
                 settings: SearchSettings = SearchSettings(), progress: bool = False,
                 desc: str = "tuning") -> SearchResult:
    """Minimise ``batch_cost`` over [lower, upper] with ``settings.method`` in at most ``max_evaluations``.

    ``population`` is the GA population / CMA-ES lambda; deterministic for a given ``seed``.
    """
    from tqdm.auto import tqdm

    positive_int("max_evaluations", max_evaluations)
    positive_int("population", population, minimum=2)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    box = _Box(lower, upper, log=settings.method != "ga")
    with tqdm(total=max_evaluations, desc=desc, disable=not progress) as bar:
        tracker = _Tracker(batch_cost, box, max_evaluations, bar)
        if settings.method == "cmaes":
            per_generation, initial = _cmaes(tracker, population, seed, settings)
        else:
            per_generation, initial = _pymoo_ga(tracker, population, seed, settings)
    return SearchResult(x=tracker.best_x, cost=tracker.best_cost, best_by_evaluation=tracker.best_by_evaluation,
                        best_per_generation=per_generation, initial_population_best=initial,
                        n_evaluations=len(tracker.best_by_evaluation), method=settings.method)


def _pymoo_ga(tracker: _Tracker, population: int, seed: int, settings: SearchSettings):
    from pymoo.algorithms.soo.nonconvex.ga import GA
    from pymoo.core.problem import Problem
    from pymoo.operators.mutation.pm import PM

    class SearchBox(Problem):
        def __init__(self):
            xl, xu = tracker.box.search_bounds
            super().__init__(n_var=xl.size, n_obj=1, xl=xl, xu=xu)

        def _evaluate(self, X, out, *args, **kwargs):
            out["F"] = tracker.evaluate(X).reshape(-1, 1)

    kwargs = {} if settings.method == "ga" else {"mutation": PM(eta=settings.mutation_eta)}
    algorithm = GA(pop_size=population, eliminate_duplicates=True, **kwargs)
    algorithm.setup(SearchBox(), termination=("n_eval", tracker.budget), seed=seed, verbose=False)
    per_generation: list[float] = []
    initial = None
    while algorithm.has_next() and tracker.remaining > 0:
        algorithm.next()
        if initial is None:
            initial = float(np.min(algorithm.pop.get("F")))
        per_generation.append(tracker.best_cost)
    return per_generation, initial


def _cmaes(tracker: _Tracker, population: int, seed: int, settings: SearchSettings):
    import cma

    rng = np.random.default_rng(seed)
    n = tracker.box.lower.size
    opts = {"popsize": population, "bounds": [0.0, 1.0], "seed": np.nan, "verbose": -9,
            "randn": lambda *shape: rng.standard_normal(shape), "maxfevals": tracker.budget}
    es = cma.CMAEvolutionStrategy(np.full(n, 0.5), settings.cmaes_sigma0, opts)
    per_generation: list[float] = []
    initial = None
    while tracker.remaining > 0:
        U = np.asarray(es.ask())
        F = tracker.evaluate(U)
        if initial is None:
            initial = float(np.min(F))
        per_generation.append(tracker.best_cost)
        if not np.all(np.isfinite(F)):
            break  # budget spent inside this generation
        es.tell(list(U), list(F))
        if es.stop() and tracker.remaining > 0:
            break
    return per_generation, initial
