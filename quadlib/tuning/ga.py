"""Genetic-algorithm tuning of the cascade PD gains, thesis section 4.2.3, eqs. (4.14)-(4.20).

The search variable is the 12-gain vector Theta of (4.14) reduced by the symmetry of section 4.2.1.2
(k_x = k_y, k_phi = k_theta) to 8 free gains.  The cost is J_G = J_x + J_y + J_z + J_phi + J_theta + J_psi
with the ISE/ISC weights w1 + w2 = 1.  The minimiser is chosen by :class:`quadlib.tuning.optimizers.SearchSettings`
(pymoo's GA as first used, a log-scaled GA, or CMA-ES; compared at the thesis's budget by
``python -m quadlib bench ga``), seeded through the run's own generator.  Each generation's whole population
is simulated in ONE vectorised closed-loop pass (the PD controller and the plant broadcast over a batch).

Choices the thesis leaves open (also in ``quadlib.reproduction.choices``): w1 = 0.9, w2 = 0.1; the thrust ISC term
penalises the corrective thrust u1 - m g (``thrust_cost='corrective'``: the hover thrust m g is a constant no
gain can change, and would otherwise dominate J_G) or, literally as (4.17) prints it, u1 itself
(``thrust_cost='literal'``, the ``as_run`` profile, with w2 inferred by :func:`infer_w2`); the integrals are
Riemann sums over the control samples.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from quadlib.control.pd import FREE_GAIN_NAMES, PD_DERIVATIVES, CascadePD, PDGains
from quadlib.core.validate import finite_array, positive, positive_int
from quadlib.tuning.optimizers import SearchResult, SearchSettings, minimize_box
from quadlib.vehicle.model import PLANT_INTEGRATORS, SingularityError, plant_step, plant_substeps
from quadlib.vehicle.params import InputLimits, QuadParams

#: Per-axis cost names of (4.15)-(4.20).
COST_TERMS = ("J_x", "J_y", "J_z", "J_phi", "J_theta", "J_psi")
#: Cost given to a gain set whose closed loop diverges (documented penalty, never silently dropped).
DIVERGED_COST = 1.0e6
#: Thrust ISC terms of (4.17): the corrective thrust u1 - m g (ours) or u1 itself (as printed).
THRUST_COSTS = ("corrective", "literal")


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
    thrust_cost : ISC term of (4.17), one of :data:`THRUST_COSTS`
    pd_derivative : where the PD's D terms act (``quadlib.control.pd.PD_DERIVATIVES``)
    plant_integrator : plant of the simulated closed loop (``quadlib.vehicle.model.PLANT_INTEGRATORS``)
    search : the minimiser (:class:`quadlib.tuning.optimizers.SearchSettings`); the budget is
        ``generations * population`` cost evaluations whatever the method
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
    thrust_cost: str = "corrective"
    pd_derivative: str = "error"
    plant_integrator: str = "rk4"
    search: SearchSettings = SearchSettings()

    def __post_init__(self) -> None:
        validate_ga_settings(self, "GAConfig", len(FREE_GAIN_NAMES), "section 4.2.3.1")
        for name, allowed in (("thrust_cost", THRUST_COSTS), ("pd_derivative", PD_DERIVATIVES),
                              ("plant_integrator", PLANT_INTEGRATORS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"GAConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if not isinstance(self.search, SearchSettings):
            raise ValueError(f"GAConfig.search must be a SearchSettings, got {type(self.search).__name__}")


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


class BatchLoop:
    """A batch of closed loops, one row per gain set, advanced one control period at a time and splittable
    into row subsets at any period: what :func:`batch_costs` needs.

    Subclasses set :attr:`n_steps`, :attr:`x` (B, 12), :attr:`controller` (a batch controller keeping its
    per-row memory in array attributes whose leading axis is the batch, e.g. ``CascadePD``) and
    :attr:`records` (name -> list of per-period arrays with the batch as leading axis), and define
    :meth:`step` and :meth:`costs`.  Every operation of a step acts on each row alone (NumPy element-wise,
    CasADi column-wise), so a row's numbers do not depend on the rows beside it.
    """

    n_steps: int
    x: np.ndarray
    controller: Any
    records: dict[str, list]

    @property
    def size(self) -> int:
        return self.x.shape[0]

    def step(self, k: int) -> None:
        """Advance every row over control period ``k``; raises on divergence (see :func:`batch_costs`)."""
        raise NotImplementedError

    def costs(self) -> np.ndarray:
        """(B, 6) cost terms once every period has been stepped."""
        raise NotImplementedError

    def checkpoint(self) -> tuple:
        return self.x, dict(vars(self.controller)), {name: len(v) for name, v in self.records.items()}

    def restore(self, saved: tuple) -> None:
        """Back to :meth:`checkpoint`'s state (the controllers replace their memory arrays, never write into
        them, so references are enough)."""
        self.x, memory, lengths = saved
        self.controller.__dict__.clear()
        self.controller.__dict__.update(memory)
        for name, n in lengths.items():
            del self.records[name][n:]

    def select(self, rows: np.ndarray, history: bool = True) -> "BatchLoop":
        """The loop of ``rows`` alone (positions in this batch), at the same period, with its recorded history
        (or, ``history=False``, with empty records: enough to try the next period)."""
        size = self.size
        new = copy.copy(self)
        new.controller = copy.copy(self.controller)
        for name, value in vars(self.controller).items():
            if isinstance(value, np.ndarray) and value.ndim and value.shape[0] == size:
                setattr(new.controller, name, value[rows])
        new.x = self.x[rows]
        new.records = {name: [v[rows] for v in values] if history else [] for name, values in self.records.items()}
        return new


def batch_costs(loop: BatchLoop) -> np.ndarray:
    """Step every period of ``loop`` and return its (B, 6) costs; a diverging gain set gets
    :data:`DIVERGED_COST` on every term.

    A period that fails numerically (a gain set reaching the Euler singularity, ``SingularityError``, or an
    overflow / invalid value, ``FloatingPointError``) is stepped again for each row alone to find the diverging
    ones; they leave the batch and the others continue from that period.  The numbers are those of the
    bisection this replaces (split a failing batch in halves, simulate each half again from t = 0, down to the
    diverging gain sets alone): the rows do not interact, and each surviving row's cost integrals are summed in
    the group of rows that bisection would have simulated it with (:func:`bisection_groups`), so with the same
    arrays.  Periods before a failure are never simulated twice.
    """
    size = loop.size
    alive = np.arange(size)                      # the original rows still in ``loop``
    k = 0
    while k < loop.n_steps:
        saved = loop.checkpoint()
        try:
            with np.errstate(over="raise", invalid="raise"):
                loop.step(k)
            k += 1
            continue
        except (SingularityError, FloatingPointError):
            loop.restore(saved)
        failing = [i for i in range(loop.size) if _fails_alone(loop, i, k)]
        if not failing:
            raise RuntimeError(f"control period {k} fails for the batch but for none of its gain sets alone: "
                               f"the rows of {type(loop).__name__} are not independent")
        keep = np.setdiff1d(np.arange(loop.size), failing)
        alive = alive[keep]
        if not keep.size:
            break
        loop = loop.select(keep)
    out = np.full((size, len(COST_TERMS)), DIVERGED_COST)
    position = {row: i for i, row in enumerate(alive)}
    for lo, hi in bisection_groups(size, set(range(size)) - set(alive.tolist())):
        out[lo:hi] = loop.select(np.array([position[r] for r in range(lo, hi)])).costs()
    return out


def _fails_alone(loop: BatchLoop, row: int, k: int) -> bool:
    try:
        with np.errstate(over="raise", invalid="raise"):
            loop.select(np.array([row]), history=False).step(k)
    except (SingularityError, FloatingPointError):
        return True
    return False


def bisection_groups(size: int, diverged: set[int], lo: int = 0) -> list[tuple[int, int]]:
    """The row ranges ``[lo, hi)`` that halving a batch of ``size`` rows leaves without a diverged row: a range
    holding one is split in halves (the first ``n // 2`` rows, the rest) until the diverged rows stand alone."""
    hi = lo + size
    if not any(lo <= r < hi for r in diverged):
        return [(lo, hi)]
    if size == 1:
        return []
    half = size // 2
    return bisection_groups(half, diverged, lo) + bisection_groups(size - half, diverged, lo + half)


#: The cascade PD's signals the leader cost (4.15)-(4.20) integrates, in the order of :data:`COST_TERMS`.
LEADER_COST_SIGNALS = ("e_xb", "e_yb", "e_z", "e_phi", "e_theta", "e_psi")


class LeaderLoop(BatchLoop):
    """B leader closed loops (cascade PD (4.1)-(4.13) on the plant) of the GA cost, as
    :func:`quadlib.simulation.closed_loop.run_closed_loop` runs them (the same calls in the same order)."""

    def __init__(self, g, reference, x0_batch, config: GAConfig, params: QuadParams, limits: InputLimits) -> None:
        self.controller = CascadePD(g, reference, config.dt, params, limits, derivative=config.pd_derivative)
        self.config, self.params = config, params
        self.n_steps = int(round(config.t_final / config.dt))
        self.t = config.dt * np.arange(self.n_steps + 1)
        self.substeps = plant_substeps(config.dt, config.plant_integrator)
        self.x = np.array(x0_batch, dtype=float)
        self.records = {name: [] for name in LEADER_COST_SIGNALS + ("u",)}

    def step(self, k: int) -> None:
        u = self.controller(self.t[k], self.x)
        signals = self.controller.signals
        for name, values in self.records.items():
            values.append(signals[name])
        self.x = plant_step(self.x, u, self.config.dt, self.params, self.substeps, self.config.plant_integrator)

    def costs(self) -> np.ndarray:
        s = {name: np.asarray(v) for name, v in self.records.items()}
        thrust_offset = self.params.hover_thrust if self.config.thrust_cost == "corrective" else 0.0
        return ise_isc_terms(tuple(s[name] for name in LEADER_COST_SIGNALS), s["u"], self.config.dt,
                             self.config.w1, self.config.w2, thrust_offset)


def cost_terms(gains, reference, x0, config: GAConfig, params: QuadParams = QuadParams(),
               limits: InputLimits = InputLimits()) -> np.ndarray:
    """Per-axis costs (4.15)-(4.20) for a batch of gain sets ``(B, 8)`` -> array ``(B, 6)``.

    All B closed loops are simulated together; a diverging gain set gets :data:`DIVERGED_COST` on every
    term (:func:`batch_costs`).
    """
    g = np.atleast_2d(finite_array("gains", gains))
    x0_batch = np.broadcast_to(np.asarray(x0, dtype=float), (g.shape[0], 12)).copy()
    return batch_costs(LeaderLoop(g, reference, x0_batch, config, params, limits))


def ise_isc_terms(errors, u, dt: float, w1: float, w2: float, thrust_offset: float) -> np.ndarray:
    """The six weighted ISE/ISC integrals of (4.15)-(4.20) (leader) or (5.43)-(5.48) (followers).

    ``errors``: the six error signals (K, B) in the order x, y, z, phi, theta, yaw (for the followers the
    x/y entries are the velocity errors and the yaw entry the yaw-rate error); ``u``: inputs (K, B, 4) [N, N m];
    ``dt`` [s].  The x and y terms are pure ISE; the others add the ISC of their input, the thrust counted
    from ``thrust_offset`` [N] (the hover thrust m g for the corrective thrust, 0 for (4.17) as printed).
    Returns (B, 6); non-finite terms -> DIVERGED_COST.
    """
    e_x, e_y, e_z, e_phi, e_theta, e_yaw = errors
    thrust = u[..., 0] - thrust_offset
    terms = np.stack([
        w1 * np.sum(e_x ** 2, axis=0) * dt,                                             # (4.15) / (5.43)
        w1 * np.sum(e_y ** 2, axis=0) * dt,                                             # (4.16) / (5.44)
        np.sum(w1 * e_z ** 2 + w2 * thrust ** 2, axis=0) * dt,              # (4.17) / (5.45)
        np.sum(w1 * e_phi ** 2 + w2 * u[..., 1] ** 2, axis=0) * dt,                     # (4.18) / (5.46)
        np.sum(w1 * e_theta ** 2 + w2 * u[..., 2] ** 2, axis=0) * dt,                   # (4.19) / (5.47)
        np.sum(w1 * e_yaw ** 2 + w2 * u[..., 3] ** 2, axis=0) * dt,                     # (4.20) / (5.48)
    ], axis=-1)
    return np.where(np.isfinite(terms), terms, DIVERGED_COST)


def total_cost(gains, reference, x0, config: GAConfig, params: QuadParams = QuadParams(),
               limits: InputLimits = InputLimits()) -> np.ndarray:
    """J_G of (4.14) for a batch of gain sets ``(B, 8)`` -> ``(B,)``."""
    return cost_terms(gains, reference, x0, config, params, limits).sum(axis=-1)


def infer_w2(gains, reference, x0, config: GAConfig, target_cost: float, params: QuadParams = QuadParams(),
             limits: InputLimits = InputLimits()) -> float:
    """The ISC weight w2 (with w1 = 1 - w2) at which ``gains`` score J_G = ``target_cost`` under ``config``.

    J_G is linear in w2: J_G = ISE + w2 (ISC - ISE), ISE and ISC the unweighted sums of (4.15)-(4.20); so
    w2 = (target - ISE) / (ISC - ISE).  Used with the Table 4.3 gains and min J_G = 1.2821 (the ONE parameter
    the ``as_run`` profile fits to a printed number).  Raises ``ValueError`` if no w2 in [0, 1] gives the target.
    """
    g = finite_array("gains", gains.as_array() if isinstance(gains, PDGains) else gains, (len(FREE_GAIN_NAMES),))
    target = positive("target_cost", target_cost)
    ise = float(total_cost(g, reference, x0, replace(config, w1=1.0, w2=0.0), params, limits)[0])
    isc = float(total_cost(g, reference, x0, replace(config, w1=0.0, w2=1.0), params, limits)[0])
    if isc == ise:
        raise ValueError("ISE equals ISC: J_G does not depend on w2")
    w2 = (target - ise) / (isc - ise)
    if not 0.0 <= w2 <= 1.0:
        raise ValueError(f"no w2 in [0, 1] gives J_G = {target} (ISE = {ise:.6g}, ISC = {isc:.6g}, w2 = {w2:.6g})")
    return float(w2)


#: Outcome of :func:`run_ga` (kept under its first name for callers).
GASearch = SearchResult


def run_ga(batch_cost, lower, upper, generations: int, population: int, seed: int,
           progress: bool = True, desc: str = "GA generations",
           search: SearchSettings = SearchSettings()) -> SearchResult:
    """Minimise ``batch_cost(X: (B, n)) -> (B,)`` over the box [lower, upper] in ``generations * population``
    evaluations with the minimiser ``search`` (deterministic for a given ``seed``)."""
    return minimize_box(batch_cost, lower, upper, positive_int("generations", generations) * population,
                        population, seed, search, progress, desc)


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
    best_by_evaluation: list = field(default_factory=list, repr=False)


class SampledReference:
    """``reference`` whose states at each scalar sample time are computed once and then reused.

    Every generation of a tuning simulates the same sample grid, and the reference does not depend on the
    gains: the PD's call ``states(t)`` at a scalar ``t`` [s] is memoised (the stored array is exactly what
    ``reference.states(t)`` returned, read-only), so the closed loops are bit for bit those without the cache.
    Arrays of times and every other attribute go to ``reference`` itself.
    """

    def __init__(self, reference) -> None:
        if not callable(getattr(reference, "states", None)):
            raise ValueError(f"reference must have a states(t) method (e.g. a Helix), got {reference!r}")
        self.reference = reference
        self._states: dict[float, np.ndarray] = {}

    def states(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        if t.ndim:
            return self.reference.states(t)
        key = float(t)
        states = self._states.get(key)
        if states is None:
            states = self.reference.states(t)
            states.setflags(write=False)
            self._states[key] = states
        return states

    def __getattr__(self, name: str):
        if name == "reference":                  # not set yet (copying, unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.reference, name)


def tune_pd(reference, x0, config: GAConfig = GAConfig(), params: QuadParams = QuadParams(),
            limits: InputLimits = InputLimits(), progress: bool = True) -> GAResult:
    """Run the GA of section 4.2.3 and return the best gains (deterministic for a given ``config.seed``).

    The reference is sampled once for the whole search (:class:`SampledReference`)."""
    reference = SampledReference(reference)
    search = run_ga(lambda X: total_cost(X, reference, x0, config, params, limits),
                    config.lower, config.upper, config.generations, config.population, config.seed, progress,
                    search=config.search)
    best = PDGains.from_array(search.x)
    terms = cost_terms(best.as_array(), reference, x0, config, params, limits)[0]
    return GAResult(gains=best, cost=float(terms.sum()), cost_terms=dict(zip(COST_TERMS, map(float, terms))),
                    best_per_generation=search.best_per_generation,
                    initial_population_best=search.initial_population_best,
                    n_simulations=search.n_evaluations, config=config,
                    best_by_evaluation=search.best_by_evaluation)
