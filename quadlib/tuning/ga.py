"""Genetic-algorithm tuning of the cascade PD gains, thesis section 4.2.3, eqs. (4.14)-(4.20).

The search variable is the 12-gain vector Theta of (4.14) reduced by the symmetry of section 4.2.1.2
(k_x = k_y, k_phi = k_theta) to 8 free gains.  The cost is J_G = J_x + J_y + J_z + J_phi + J_theta + J_psi
with the ISE/ISC weights w1 + w2 = 1.  The GA itself is pymoo's single-objective ``GA`` (tournament
selection, simulated-binary crossover, polynomial mutation, elitist survival), seeded through its own
``numpy.random.Generator``.  Each generation's whole population is simulated in ONE vectorised closed-loop
pass (the PD controller and the plant broadcast over a batch of quadrotors).

Choices the thesis leaves open (also in ``quadlib.reproduction.choices``): w1 = 0.9, w2 = 0.1; the thrust ISC term
penalises the corrective thrust u1 - m g (the hover thrust m g is a constant no gain can change, and would
otherwise dominate J_G); the integrals are Riemann sums over the control samples.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymoo.algorithms.soo.nonconvex.ga import GA
from pymoo.core.callback import Callback
from pymoo.core.problem import Problem
from pymoo.optimize import minimize
from tqdm.auto import tqdm

from quadlib.control.pd import FREE_GAIN_NAMES, CascadePD, PDGains
from quadlib.core.validate import finite_array, positive, positive_int
from quadlib.simulation.closed_loop import run_closed_loop
from quadlib.vehicle.model import SingularityError
from quadlib.vehicle.params import InputLimits, QuadParams

#: Per-axis cost names of (4.15)-(4.20).
COST_TERMS = ("J_x", "J_y", "J_z", "J_phi", "J_theta", "J_psi")
#: Cost given to a gain set whose closed loop diverges (documented penalty, never silently dropped).
DIVERGED_COST = 1.0e6


@dataclass(frozen=True)
class GAConfig:
    """Settings of the GA tuning.

    Attributes
    ----------
    generations, population : GA size (thesis: 15 x 15)
    w1, w2 : ISE and ISC weights of (4.15)-(4.20), w1 + w2 = 1 (not given in the thesis: our choice)
    t_final : simulated horizon t_f of the cost integrals [s]
    dt : PD control period [s]
    lower, upper : search box of the 8 free gains, order of ``quadlib.control.pd.FREE_GAIN_NAMES``
    seed : seed of the GA's random generator
    """

    generations: int = 15
    population: int = 15
    w1: float = 0.9
    w2: float = 0.1
    t_final: float = 60.0
    dt: float = 0.01
    lower: tuple = (0.01, 0.01, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1)
    upper: tuple = (2.0, 2.0, 20.0, 5.0, 20.0, 5.0, 20.0, 5.0)
    seed: int = 0

    def __post_init__(self) -> None:
        validate_ga_settings(self, "GAConfig", len(FREE_GAIN_NAMES), "section 4.2.3.1")


def validate_ga_settings(cfg, name: str, n_gains: int, section: str) -> None:
    """Checks shared by the leader's and the followers' GA settings (``generations`` ... ``seed``)."""
    positive_int(f"{name}.generations", cfg.generations)
    positive_int(f"{name}.population", cfg.population, minimum=2)
    for weight in ("w1", "w2"):
        v = getattr(cfg, weight)
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"{name}.{weight} must lie in [0, 1], got {v}")
    if abs(cfg.w1 + cfg.w2 - 1.0) > 1e-12:
        raise ValueError(f"{name}.w1 + w2 must equal 1 ({section}), got {cfg.w1} + {cfg.w2}")
    positive(f"{name}.t_final", cfg.t_final)
    positive(f"{name}.dt", cfg.dt)
    lo = finite_array(f"{name}.lower", cfg.lower, (n_gains,))
    hi = finite_array(f"{name}.upper", cfg.upper, (n_gains,))
    if np.any(lo < 0) or np.any(hi <= lo):
        raise ValueError(f"{name} bounds must satisfy 0 <= lower < upper, got lower={lo}, upper={hi}")
    if isinstance(cfg.seed, bool) or not isinstance(cfg.seed, (int, np.integer)) or cfg.seed < 0:
        raise ValueError(f"{name}.seed must be a non-negative integer, got {cfg.seed!r}")


def cost_terms(gains, reference, x0, config: GAConfig, params: QuadParams = QuadParams(),
               limits: InputLimits = InputLimits()) -> np.ndarray:
    """Per-axis costs (4.15)-(4.20) for a batch of gain sets ``(B, 8)`` -> array ``(B, 6)``.

    All B closed loops are simulated together.  If the batch fails numerically (a diverging gain set
    reaching the Euler singularity), each gain set is re-simulated alone and the diverging ones get
    :data:`DIVERGED_COST` on every term.
    """
    g = np.atleast_2d(finite_array("gains", gains))
    x0_batch = np.broadcast_to(np.asarray(x0, dtype=float), (g.shape[0], 12)).copy()
    try:
        return _simulate_costs(g, reference, x0_batch, config, params, limits)
    except (SingularityError, FloatingPointError):
        if g.shape[0] == 1:
            return np.full((1, len(COST_TERMS)), DIVERGED_COST)
        return np.vstack([cost_terms(row, reference, x0_batch[i], config, params, limits)
                          for i, row in enumerate(g)])


def _simulate_costs(g, reference, x0_batch, config, params, limits) -> np.ndarray:
    pd = CascadePD(g, reference, config.dt, params, limits)
    with np.errstate(over="raise", invalid="raise"):
        res = run_closed_loop(pd, reference, x0_batch, config.t_final, config.dt, params, record_signals=True)
    s = res.signals
    return ise_isc_terms((s["e_xb"], s["e_yb"], s["e_z"], s["e_phi"], s["e_theta"], s["e_psi"]), s["u"],
                         config.dt, config.w1, config.w2, params.hover_thrust)


def ise_isc_terms(errors, u, dt: float, w1: float, w2: float, hover_thrust: float) -> np.ndarray:
    """The six weighted ISE/ISC integrals of (4.15)-(4.20) (leader) or (5.43)-(5.48) (followers).

    ``errors``: the six error signals (K, B) in the order x, y, z, phi, theta, yaw (for the followers the
    x/y entries are the velocity errors and the yaw entry the yaw-rate error); ``u``: inputs (K, B, 4) [N, N m];
    ``dt`` [s].  The x and y terms are pure ISE; the others add the ISC of their input (the thrust counted
    from the hover thrust, see the module docstring).  Returns (B, 6); non-finite terms -> DIVERGED_COST.
    """
    e_x, e_y, e_z, e_phi, e_theta, e_yaw = errors
    corrective_thrust = u[..., 0] - hover_thrust
    terms = np.stack([
        w1 * np.sum(e_x ** 2, axis=0) * dt,                                             # (4.15) / (5.43)
        w1 * np.sum(e_y ** 2, axis=0) * dt,                                             # (4.16) / (5.44)
        np.sum(w1 * e_z ** 2 + w2 * corrective_thrust ** 2, axis=0) * dt,              # (4.17) / (5.45)
        np.sum(w1 * e_phi ** 2 + w2 * u[..., 1] ** 2, axis=0) * dt,                     # (4.18) / (5.46)
        np.sum(w1 * e_theta ** 2 + w2 * u[..., 2] ** 2, axis=0) * dt,                   # (4.19) / (5.47)
        np.sum(w1 * e_yaw ** 2 + w2 * u[..., 3] ** 2, axis=0) * dt,                     # (4.20) / (5.48)
    ], axis=-1)
    return np.where(np.isfinite(terms), terms, DIVERGED_COST)


def total_cost(gains, reference, x0, config: GAConfig, params: QuadParams = QuadParams(),
               limits: InputLimits = InputLimits()) -> np.ndarray:
    """J_G of (4.14) for a batch of gain sets ``(B, 8)`` -> ``(B,)``."""
    return cost_terms(gains, reference, x0, config, params, limits).sum(axis=-1)


class _BatchProblem(Problem):
    """A pymoo problem whose cost is evaluated for the whole population in one call."""

    def __init__(self, batch_cost, lower, upper):
        super().__init__(n_var=len(lower), n_obj=1, xl=np.asarray(lower, float), xu=np.asarray(upper, float))
        self._batch_cost = batch_cost
        self.n_simulations = 0

    def _evaluate(self, X, out, *args, **kwargs):
        out["F"] = np.asarray(self._batch_cost(X), dtype=float).reshape(-1, 1)
        self.n_simulations += X.shape[0]


class _History(Callback):
    def __init__(self, progress):
        super().__init__()
        self.progress = progress
        self.best_per_generation: list[float] = []
        self.initial_population_costs: np.ndarray | None = None

    def notify(self, algorithm):
        F = algorithm.pop.get("F")[:, 0]
        if self.initial_population_costs is None:
            self.initial_population_costs = F.copy()
        self.best_per_generation.append(float(algorithm.opt.get("F")[0, 0]))
        self.progress.update(1)
        self.progress.set_postfix(best=f"{self.best_per_generation[-1]:.4g}")


@dataclass
class GASearch:
    """Outcome of :func:`run_ga`: best point, its cost, best cost per generation, initial population's best."""

    x: np.ndarray
    cost: float
    best_per_generation: list[float]
    initial_population_best: float
    n_evaluations: int


def run_ga(batch_cost, lower, upper, generations: int, population: int, seed: int,
           progress: bool = True, desc: str = "GA generations") -> GASearch:
    """Minimise ``batch_cost(X: (B, n)) -> (B,)`` over the box [lower, upper] with pymoo's GA.

    Deterministic for a given ``seed`` (pymoo draws from its own ``numpy.random.Generator``).
    """
    problem = _BatchProblem(batch_cost, lower, upper)
    algorithm = GA(pop_size=population, eliminate_duplicates=True)
    with tqdm(total=generations, desc=desc, disable=not progress) as bar:
        history = _History(bar)
        res = minimize(problem, algorithm, ("n_gen", generations), seed=seed,
                       callback=history, verbose=False, copy_algorithm=False)
    return GASearch(x=np.asarray(res.X, dtype=float), cost=float(np.asarray(res.F).ravel()[0]),
                    best_per_generation=history.best_per_generation,
                    initial_population_best=float(np.min(history.initial_population_costs)),
                    n_evaluations=problem.n_simulations)


@dataclass
class GAResult:
    """Outcome of a PD tuning (:func:`tune_pd`, ``quadlib.tuning.follower.tune_follower_pd``): best gains, J_G and
    its terms (:data:`COST_TERMS`), the best cost per generation, the initial population's best.

    ``gains`` is a :class:`~quadlib.control.pd.PDGains` (leader) or ``FollowerPDGains``; ``config`` the matching
    GA settings.
    """

    gains: Any
    cost: float
    cost_terms: dict[str, float]
    best_per_generation: list[float]
    initial_population_best: float
    n_simulations: int
    config: Any = field(repr=False)


def tune_pd(reference, x0, config: GAConfig = GAConfig(), params: QuadParams = QuadParams(),
            limits: InputLimits = InputLimits(), progress: bool = True) -> GAResult:
    """Run the GA of section 4.2.3 and return the best gains (deterministic for a given ``config.seed``)."""
    search = run_ga(lambda X: total_cost(X, reference, x0, config, params, limits),
                    config.lower, config.upper, config.generations, config.population, config.seed, progress)
    best = PDGains.from_array(search.x)
    terms = cost_terms(best.as_array(), reference, x0, config, params, limits)[0]
    return GAResult(gains=best, cost=float(terms.sum()), cost_terms=dict(zip(COST_TERMS, map(float, terms))),
                    best_per_generation=search.best_per_generation,
                    initial_population_best=search.initial_population_best,
                    n_simulations=search.n_evaluations, config=config)
