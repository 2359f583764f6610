"""GA tuning of the followers' PD, thesis section 5.2.2.4, eqs. (5.42)-(5.48).

The whole population of follower gain sets is simulated in one batch behind ONE pre-simulated leader
trajectory (:func:`simulate_pd_followers`).  GA cost (5.42)-(5.48): J_G^i = J_x + J_y + J_z + J_phi + J_theta +
J_psi with the same ISE/ISC weights w1, w2 as the leader (:class:`quadlib.tuning.ga.GAConfig`) and the same
convention for the thrust ISC term (corrective thrust u1 - m g, see :mod:`quadlib.tuning.ga`); integrals are
Riemann sums over the control samples.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from quadlib.control.pd import CascadePD, PDGains
from quadlib.core.validate import finite_array, positive_int
from quadlib.formation.follower_pd import FOLLOWER_GAIN_NAMES, FollowerPD, FollowerPDGains
from quadlib.formation.geometry import FormationGeometry
from quadlib.formation.references import pd_follower_reference
from quadlib.simulation.closed_loop import run_closed_loop
from quadlib.tuning.ga import (COST_TERMS, BatchLoop, GAConfig, GAResult, batch_costs, ise_isc_terms, run_ga,
                               validate_ga_settings)
from quadlib.vehicle.model import plant_step, plant_substeps
from quadlib.vehicle.params import InputLimits, QuadParams
from quadlib.vehicle.reference import chapter5_leader_reference

# --- batched follower simulation against a recorded leader trajectory ----------------------------------

#: The follower PD's signals the cost (5.43)-(5.48) integrates, in the order of ``quadlib.tuning.ga.COST_TERMS``.
FOLLOWER_COST_SIGNALS = ("e_vx", "e_vy", "e_z", "e_phi", "e_theta", "e_psidot")


class FollowerLoop(BatchLoop):
    """B PD followers, all in the same formation slot, behind ONE recorded leader trajectory (a
    :class:`quadlib.tuning.ga.BatchLoop`).  Period ``k < K``: formation command (5.25), follower PD, plant;
    the last period ``K`` only measures the final formation error."""

    def __init__(self, g, leader, x0, offset, dt: float, K, yaw_offset: float, params: QuadParams,
                 limits: InputLimits, w1: float = GAConfig.w1, w2: float = GAConfig.w2,
                 record_states: bool = False) -> None:
        self.controller = FollowerPD(g, dt, params, limits)
        self.leader, self.offset, self.dt, self.K, self.yaw_offset = leader, offset, dt, K, yaw_offset
        self.params, self.w1, self.w2 = params, w1, w2
        self.n_steps = leader.shape[0]                 # K control periods + the final measurement
        self.substeps = plant_substeps(dt)
        self.x0 = np.broadcast_to(finite_array("x0", x0), (g.shape[0], 12)).copy()
        self.x = self.x0
        self.records = {name: [] for name in FOLLOWER_COST_SIGNALS + ("u", "e") + (("x",) if record_states else ())}

    def step(self, k: int) -> None:
        x, rec = self.x, self.records
        v_ref, z_ref, zdot_ref, e = pd_follower_reference(self.leader[k], x, self.offset, self.K,
                                                          self.yaw_offset)                              # (5.25)
        if k == self.n_steps - 1:
            rec["e"].append(e)
            return
        u = self.controller(x, v_ref, z_ref, zdot_ref)
        signals = self.controller.signals
        for name in FOLLOWER_COST_SIGNALS:
            rec[name].append(signals[name])
        rec["u"].append(u)
        rec["e"].append(e)
        self.x = plant_step(x, u, self.dt, self.params, self.substeps)
        if "x" in rec:
            rec["x"].append(self.x)

    def costs(self) -> np.ndarray:
        s = {name: np.asarray(self.records[name]) for name in FOLLOWER_COST_SIGNALS + ("u",)}
        return ise_isc_terms(tuple(s[name] for name in FOLLOWER_COST_SIGNALS), s["u"], self.dt, self.w1, self.w2,
                             self.params.hover_thrust)                                         # (5.43)-(5.48)


def simulate_pd_followers(gains, leader_states, x0, offset, dt: float, K=(1.0, 1.0, 1.0), yaw_offset: float = 0.0,
                          params: QuadParams = QuadParams(), limits: InputLimits = InputLimits()) -> dict:
    """Simulate B PD followers, all with the same formation slot, behind ONE recorded leader trajectory.

    Parameters
    ----------
    gains : (B, 6) or (6,) follower gains;  leader_states : the leader's states on the sample grid (K+1, 12)
    x0 : the followers' initial state (12,) or (B, 12);  offset : lambda^d (2,) [m];  dt : control period [s]
    K, yaw_offset : formation gains diag(K) (3,) [1/s] and heading offset [rad] of (5.25)

    The formation controller (5.25) sees the true leader and follower states (full-state feedback).
    Returns a dict with ``x`` (K+1, B, 12), ``u`` (K, B, 4), ``e`` (K+1, B, 3) formation errors and the
    per-step PD signals (K, B) used by the cost (5.43)-(5.48).  Raises :class:`SingularityError` /
    ``FloatingPointError`` if a follower diverges.
    """
    loop = _follower_loop(gains, leader_states, x0, offset, dt, K, yaw_offset, params, limits, record_states=True)
    for k in range(loop.n_steps):
        loop.step(k)
    out = {name: np.asarray(values) for name, values in loop.records.items()}
    out["x"] = np.concatenate([loop.x0[None], out["x"]])
    return out


def _follower_loop(gains, leader_states, x0, offset, dt, K, yaw_offset, params, limits, **kw) -> FollowerLoop:
    g = np.atleast_2d(finite_array("gains", gains))
    leader = finite_array("leader_states", leader_states)
    if leader.ndim != 2 or leader.shape[1] != 12 or leader.shape[0] < 2:
        raise ValueError(f"leader_states must have shape (K+1, 12) with K >= 1, got {leader.shape}")
    return FollowerLoop(g, leader, x0, offset, dt, K, yaw_offset, params, limits, **kw)


# --- GA tuning (5.42)-(5.48) -----------------------------------------------------------------------------

@dataclass(frozen=True)
class FollowerGAConfig:
    """Settings of the follower GA of section 5.2.2.4.

    Attributes
    ----------
    generations, population : GA size (the thesis reuses the leader's 15 x 15)
    w1, w2 : ISE and ISC weights, "the same as for the leader": default from ``quadlib.tuning.ga.GAConfig``
    t_final : simulated horizon t_f of the cost integrals [s];  dt : control period [s]
    lower, upper : search box of the 6 free gains, order of :data:`FOLLOWER_GAIN_NAMES`
        (our choice: contains Table 5.1 and keeps the discrete loops stable at dt = 0.01 s)
    follower : which follower slot of the geometry is tuned (the thesis uses F1's gains for both)
    seed : seed of the GA's random generator
    """

    generations: int = 15
    population: int = 15
    w1: float = GAConfig.w1
    w2: float = GAConfig.w2
    t_final: float = 60.0
    dt: float = 0.01
    lower: tuple = (0.01, 0.1, 0.1, 0.1, 0.1, 0.05)
    upper: tuple = (3.0, 20.0, 5.0, 20.0, 5.0, 5.0)
    follower: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        validate_ga_settings(self, "FollowerGAConfig", len(FOLLOWER_GAIN_NAMES), "section 5.2.2.4")
        positive_int("FollowerGAConfig.follower", self.follower, minimum=0)


@dataclass(frozen=True)
class FollowerTuningCase:
    """The closed loop the follower GA evaluates: the section 5.3 leader and one follower slot.

    Attributes
    ----------
    geometry : formation (offsets, yaw offsets, K)
    leader_x0, follower_x0 : initial states (12,) of the leader and of the tuned follower
        (thesis: leader at the origin, F1 at (-1, -1, 0))
    leader_gains : the leader's cascade PD gains (Table 4.3)
    reference : the leader's reference (section 5.3 helix with psi = 0); ``None`` -> chapter-5 reference
    """

    geometry: FormationGeometry = field(default_factory=FormationGeometry.thesis_v_shape)
    leader_x0: tuple = (0.0,) * 12
    follower_x0: tuple = (-1.0, -1.0) + (0.0,) * 10
    leader_gains: PDGains = field(default_factory=PDGains.thesis_table_4_3)
    reference: object = None

    def __post_init__(self) -> None:
        finite_array("FollowerTuningCase.leader_x0", self.leader_x0, (12,))
        finite_array("FollowerTuningCase.follower_x0", self.follower_x0, (12,))


def leader_trajectory(case: FollowerTuningCase, t_final: float, dt: float, params: QuadParams = QuadParams(),
                      limits: InputLimits = InputLimits()) -> np.ndarray:
    """Simulate the PD leader ONCE (full-state) and return its states on the sample grid (K+1, 12)."""
    reference = case.reference if case.reference is not None else chapter5_leader_reference(params)
    pd = CascadePD(case.leader_gains, reference, dt, params, limits)
    return run_closed_loop(pd, reference, np.asarray(case.leader_x0, float), t_final, dt, params).x


def follower_cost_terms(gains, leader_states, case: FollowerTuningCase, config: FollowerGAConfig,
                        params: QuadParams = QuadParams(), limits: InputLimits = InputLimits()) -> np.ndarray:
    """Per-axis costs (5.43)-(5.48) for a batch of follower gain sets (B, 6) -> (B, 6), in the order of
    ``quadlib.tuning.ga.COST_TERMS`` (J_x, J_y, J_z, J_phi, J_theta, J_psi).

    All B followers are simulated together behind the same recorded leader; the diverging ones get
    ``DIVERGED_COST`` on every term (:func:`quadlib.tuning.ga.batch_costs`).
    """
    i = config.follower
    if i >= case.geometry.n_followers:
        raise ValueError(f"FollowerGAConfig.follower = {i} but the geometry has {case.geometry.n_followers} followers")
    geometry = case.geometry
    return batch_costs(_follower_loop(gains, leader_states, np.asarray(case.follower_x0, float),
                                      geometry.offsets_array[i], config.dt, geometry.K_array[i],
                                      geometry.yaw_offsets_array[i], params, limits, w1=config.w1, w2=config.w2))


def tune_follower_pd(config: FollowerGAConfig = FollowerGAConfig(), case: FollowerTuningCase = FollowerTuningCase(),
                     params: QuadParams = QuadParams(), limits: InputLimits = InputLimits(),
                     progress: bool = True) -> GAResult:
    """GA of section 5.2.2.4 for one follower (deterministic for a given ``config.seed``).

    The leader is simulated once; each generation's population of followers is then simulated in one batch
    behind it and scored by (5.42).  Reuses :func:`quadlib.tuning.ga.run_ga`.
    """
    leader = leader_trajectory(case, config.t_final, config.dt, params, limits)
    search = run_ga(lambda X: follower_cost_terms(X, leader, case, config, params, limits).sum(axis=-1),
                    config.lower, config.upper, config.generations, config.population, config.seed, progress,
                    desc="follower GA generations")
    best = FollowerPDGains.from_array(search.x)
    terms = follower_cost_terms(best.as_array(), leader, case, config, params, limits)[0]
    return GAResult(gains=best, cost=float(terms.sum()), cost_terms=dict(zip(COST_TERMS, map(float, terms))),
                    best_per_generation=search.best_per_generation,
                    initial_population_best=search.initial_population_best,
                    n_simulations=search.n_evaluations, config=config)
