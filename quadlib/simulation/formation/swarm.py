"""The swarm runs of notebook 08 (beyond the thesis, issue 15), as scenario builders the notebook and the tests
share, and the one summary row per run its table holds.

* :func:`tour_scenario` -- any number of followers flying :func:`quadlib.formation.schedule.shape_tour`
  (V -> line abreast -> diamond -> circle, 3D) behind the chapter-5 leader on its helix;
* :func:`swap_scenario` -- two followers exchanging sides through each other behind a hovering leader, their
  desired paths passing 0.3 m apart (0.15 m above and below the leader's altitude), with or without the NMPC's
  neighbour avoidance;
* :func:`leader_loss_scenario` -- three followers; the leader fails (its thrust lost) or its link is lost, and
  a follower is elected (:mod:`quadlib.simulation.formation.election`); optionally a second agent (e.g. the
  elected one) fails later and a second election follows.
"""
from __future__ import annotations

import numpy as np

from quadlib.control.nmpc import NMPCSettings, NeighbourAvoidance
from quadlib.formation.geometry import FormationGeometry
from quadlib.formation.schedule import ShapeSchedule, shape_tour
from quadlib.formation.shapes import FormationShape
from quadlib.simulation.faults import LinkLoss, ThrustLoss
from quadlib.simulation.formation.election import LeaderElection
from quadlib.simulation.formation.result import FormationResult
from quadlib.simulation.formation.scenario import AgentSpec, FormationScenario
from quadlib.vehicle.model import N_STATES
from quadlib.vehicle.reference import ConstantYaw, Helix

#: A leader hovering at the origin (psi = 0).
HOVER = Helix(radius=0.0, omega=0.0, climb_rate=0.0, yaw=ConstantYaw(0.0))
#: The swap: F1 and F2 exchange sides 2 m behind the leader (index assignment: each keeps its own path).
SWAP_FROM = FormationShape("sides", ((-2.0, -2.0, 0.15), (-2.0, 2.0, -0.15)))
SWAP_TO = FormationShape("swapped", ((-2.0, 2.0, 0.15), (-2.0, -2.0, -0.15)))
#: Minimum distance d_min [m] the avoiding followers keep (2.5 rotor spans of the Table 4.2 vehicle).
D_MIN = 1.0
#: Period [s] and horizon of the followers' NMPC in these runs (Table 5.2's 50 ms, a 1 s horizon).
DT, HORIZON = 0.05, 20
#: Offsets of the leader-loss runs: F2 is the closest to the leader, F1 the first in order.
LOSS_OFFSETS = ((-3.0, -3.0, 0.0), (-1.5, 1.5, 0.0), (-4.0, 0.0, 0.0))


def _state(position) -> tuple:
    x = np.zeros(N_STATES)
    x[:3] = position
    return tuple(x)


def _agents(offsets, controller: str, leader_controller: str | None = None) -> dict:
    return {"leader": AgentSpec("L", _state((0.0, 0.0, 0.0)), leader_controller or controller),
            "followers": tuple(AgentSpec(f"F{j + 1}", _state(o), controller) for j, o in enumerate(offsets))}


def follower_nmpc(avoidance: NeighbourAvoidance | None = None) -> NMPCSettings:
    """The followers' NMPC: Table 5.2's weights (Q = I) at :data:`DT`, :data:`HORIZON`; with avoidance the RTI on
    the general QP solver PIQP (the Riccati kernel keeps input bounds only)."""
    extra = {} if avoidance is None else {"rti_qp_solver": "piqp", "avoidance": avoidance}
    return NMPCSettings(dt=DT, horizon=HORIZON, Q=(1.0,) * N_STATES, **extra)


def tour_scenario(n_followers: int, t_final: float = 20.0, controller: str = "nmpc", **kw) -> FormationScenario:
    """``n_followers`` starting on their V slots and flying the shape tour behind the helix leader."""
    schedule = kw.pop("schedule", None) or shape_tour(n_followers)
    extra = {"nmpc": NMPCSettings(dt=DT, horizon=HORIZON), "follower_nmpc": follower_nmpc(),
             "dt": DT} if controller == "nmpc" else {"dt": 0.01}
    extra.update(kw)
    return FormationScenario(**_agents(schedule.phase_offsets[0], controller),
                             geometry=FormationGeometry(schedule=schedule), t_final=t_final, record_horizons=False,
                             **extra)


def swap_scenario(avoid: bool, t_final: float = 7.0, d_min: float = D_MIN) -> FormationScenario:
    """F1 and F2 swap sides over 1..4 s behind a hovering PD leader (naive references: the leader is PD)."""
    schedule = ShapeSchedule(((0.0, SWAP_FROM), (1.0, SWAP_TO, 3.0)), min_separation=0.2, assignment="index")
    return FormationScenario(**_agents(SWAP_FROM.offsets, "nmpc", "pd"), geometry=FormationGeometry(schedule=schedule),
                             t_final=t_final, dt=DT, follower_reference="naive", reference=HOVER,
                             follower_nmpc=follower_nmpc(NeighbourAvoidance(2, d_min) if avoid else None),
                             record_horizons=False)


def leader_loss_scenario(cause: str = "failure", rule: str = "lowest_index", t_final: float = 10.0,
                         t_loss: float = 3.0, then_fails: tuple[str, float] | None = None) -> FormationScenario:
    """Three followers behind the helix leader; at ``t_loss`` [s] the leader loses all thrust (``'failure'``, PD
    agents) or its broadcast stops reaching the followers (``'link'``, NMPC agents in 'prediction' mode).
    ``then_fails`` = (agent name, time [s]): that agent loses all thrust too at that time (a second loss when
    it is the one elected first)."""
    if cause not in ("failure", "link"):
        raise ValueError(f"cause must be 'failure' or 'link', got {cause!r}")
    geometry, election = FormationGeometry(offsets=LOSS_OFFSETS), LeaderElection(rule)
    if then_fails is not None and (not isinstance(then_fails, tuple) or len(then_fails) != 2):
        raise ValueError(f"then_fails must be None or (agent name, time [s]), got {then_fails!r}")
    second = () if then_fails is None else (ThrustLoss(start=then_fails[1], fraction=1.0, agent=then_fails[0]),)
    if cause == "failure":
        return FormationScenario(**_agents(LOSS_OFFSETS, "pd"), geometry=geometry, t_final=t_final, dt=0.01,
                                 faults=(ThrustLoss(start=t_loss, fraction=1.0, agent="L"),) + second,
                                 election=election)
    return FormationScenario(**_agents(LOSS_OFFSETS, "nmpc"), geometry=geometry, t_final=t_final, dt=DT,
                             nmpc=NMPCSettings(dt=DT, horizon=HORIZON),
                             faults=(LinkLoss(1.0, start=t_loss),) + second, election=election,
                             record_horizons=False)


def summary(name: str, result: FormationResult, d_min: float | None = None, settle: float = 0.0) -> dict:
    """One row of notebook 08's table: the run's size, its closest approach, elections, formation error (planar,
    over t >= ``settle`` [s]).  Deterministic (no wall times: reruns write identical tables)."""
    d, t_d, a, b = result.min_distance()
    e = result.formation_error[result.t >= settle - 1e-12]
    planar = np.linalg.norm(e[..., :2], axis=-1)
    t_final = float(result.t[-1])
    return {"run": name, "followers": result.n_agents - 1, "controllers": sorted(set(result.meta["controllers"])),
            "t_final_s": t_final, "d_min_m": d_min, "min_distance_m": d, "min_distance_t_s": t_d,
            "min_distance_pair": [a, b], "elections": [dict(e_) for e_ in result.elections],
            "formation_error_rms_m": float(np.sqrt(np.nanmean(planar ** 2))),
            "formation_error_max_m": float(np.nanmax(planar)), "settle_s": settle,
            "nmpc_failures": int(sum(c.get("nmpc_failures", 0) for c in result.counters.values()))}
