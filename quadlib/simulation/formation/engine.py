"""The n-agent formation engine: builds one :class:`quadlib.simulation.agent.Agent` per quadrotor from a
:class:`~quadlib.simulation.formation.scenario.FormationScenario` and steps them as one fleet (the per-step order
is in :mod:`quadlib.simulation.formation`)."""
from __future__ import annotations

import time
from collections import Counter

import numpy as np

from quadlib.control.pd import CascadePD
from quadlib.formation.follower_pd import FollowerPD
from quadlib.formation.geometry import desired_position, formation_error, relative_position
from quadlib.simulation.agent import Agent, Controller, Fleet, Trace, check_memory
from quadlib.simulation.formation.election import (
    NO_CANDIDATE_COUNTER,
    Supervisor,
    flags_after_elections,
    lost_leaders,
)
from quadlib.simulation.formation.followers import (
    POSITION,
    ElectedReference,
    FollowerGuidance,
    FormationSlots,
    NeighbourBoard,
    PDFollowerController,
    relative_offsets,
)
from quadlib.simulation.formation.result import NOT_NMPC, FormationResult
from quadlib.simulation.formation.scenario import FormationScenario
from quadlib.vehicle.model import N_INPUTS, N_STATES, plant_substeps

_BYTES = 8   # float64


def _horizon(sc: FormationScenario, i: int) -> int:
    """NMPC horizon of agent ``i`` (0 = leader), 0 for a PD agent."""
    agent = sc.agents[i]
    if agent.controller != "nmpc":
        return 0
    return int((sc.nmpc if i == 0 else sc.follower_nmpc).horizon)


def recorded_bytes(sc: FormationScenario) -> int:
    """Estimate [bytes] of what a run of ``sc`` records: the result's arrays and the NMPC plans kept per step."""
    n, n_f, K = len(sc.agents), len(sc.followers), sc.n_steps
    per_agent = Trace.nbytes(Trace.layout(K, (), sc.estimator, sc.noise is not None, sc.faults.has_actuator_faults))
    horizons = [_horizon(sc, i) for i in range(n)]
    n_e = sc.geometry.n_errors
    # x_ref; v_ref, e, e_est; lambda and the desired offsets; distances
    samples = (K + 1) * (N_STATES * n + 3 * n_e * n_f + 2 * 3 * n_f + n * n)
    samples += K * 4 * n                                                     # solve statistics
    plans = sum(K * ((N + 1) * N_STATES + N * N_INPUTS) for N in horizons if N)   # NMPCController.solutions
    if sc.record_horizons and any(horizons):
        plans += 2 * K * n * (max(horizons) + 1) * N_STATES                # predictions, reference horizons
    return n * per_agent + _BYTES * (samples + plans)


def _leader_controller(sc: FormationScenario) -> Controller:
    """Cascade PD (4.1)-(4.13) or NMPC (section 4.3) on the leader's reference, as in a single-vehicle run."""
    if sc.leader.controller == "nmpc":
        from quadlib.control.nmpc import NMPC, NMPCController
        return NMPCController(NMPC(sc.nmpc, sc.params, sc.limits, share=True), sc.reference)
    return CascadePD(sc.leader_gains, sc.reference, sc.dt, sc.params, sc.limits, derivative=sc.pd_derivative)


def _follower_controller(sc: FormationScenario, j: int, guidance: FollowerGuidance) -> Controller:
    """Follower ``j``'s controller reading its reference from ``guidance``: NMPC (5.49)-(5.59) or PD (5.30)-(5.41)."""
    if sc.followers[j].controller == "nmpc":
        from quadlib.control.nmpc import NMPC, NMPCController
        return NMPCController(NMPC(sc.follower_nmpc, sc.params, sc.limits, share=True), guidance)
    return PDFollowerController(FollowerPD(sc.follower_gains, sc.dt, sc.params, sc.limits, sc.follower_pd_rate,
                                           sc.follower_feedforward_tau, derivative=sc.pd_derivative), guidance)


def _kinds(sc: FormationScenario, stages: tuple) -> set[str]:
    """The fault kinds (flag names) of the scenario's faults acting on one of ``stages``."""
    return {kind for f in sc.faults.faults if f.acts_on in stages for kind in f.kinds}


def _active(injectors: list, sc: FormationScenario, stages: tuple) -> list[np.ndarray]:
    """Per agent, a boolean (K+1,) array: a fault of one of ``stages`` is active at t_k (:mod:`.election`:
    actuator faults are a failure of the agent; the leader-link faults of the ``'prediction'`` stage are not)."""
    kinds = _kinds(sc, stages)
    return [np.any([flag for kind, flag in inj.flags.items() if kind in kinds]
                   or [np.zeros(sc.n_steps + 1, dtype=bool)], axis=0) for inj in injectors]


def _promote(sc: FormationScenario, agents: list, guidances: list, slots: FormationSlots, board, j: int,
             t_e: float) -> None:
    """Follower slot ``j`` becomes the leader at ``t_e`` [s]: it flies the reference of the leader it replaces
    translated by its slot (the mission reference plus a constant shift), the other followers re-form around it
    (:mod:`.election`; called once per election)."""
    new = agents[j + 1]
    replaced = sc.reference if slots.anchor is None else agents[slots.anchor + 1].controller.reference
    lead_ref = replaced.states(np.array([t_e]))[0]
    offset, _ = slots.offsets(j, np.array([t_e]))                 # relative to the leader it replaces
    offset = np.atleast_2d(offset)[0]
    here = desired_position(lead_ref, offset)
    shift = np.array(replaced.shift) if slots.anchor is not None else np.zeros(3)
    shift[:len(here)] += here - lead_ref[POSITION][:len(here)]
    reference = ElectedReference(sc.reference, shift, board, j + 1)
    if sc.followers[j].controller == "nmpc":
        new.controller.reference = reference                      # keeps its NMPC, warm start and counters
    else:
        new.controller = CascadePD(sc.leader_gains, reference, sc.dt, sc.params, sc.limits,
                                   derivative=sc.pd_derivative)
        new.controller.reset()
    new.guidance = None
    slots.anchor = j
    has_plan = sc.followers[j].controller == "nmpc"
    for g, spec in zip(guidances, sc.followers):
        g.leader = new
        g.use_prediction = has_plan and spec.controller == "nmpc" and sc.follower_reference == "prediction"


def run_formation(scenario: FormationScenario, progress: bool = False) -> FormationResult:
    """Simulate ``scenario`` (see :mod:`quadlib.simulation.formation` for the per-step order) and return the result.

    ``progress`` shows a tqdm bar.  The run's wall time is attached as ``result.wall_time_s`` (kept out of
    ``meta``, which is deterministic).  Raises :class:`quadlib.vehicle.model.SingularityError` if an agent
    diverges, and ``ValueError`` before allocating anything if what the run records would not fit in memory.
    """
    if not isinstance(scenario, FormationScenario):
        raise ValueError(f"scenario must be a FormationScenario, got {type(scenario).__name__}")
    sc = scenario
    agents, n, n_f = sc.agents, len(sc.agents), len(sc.followers)
    dt, n_steps, params = float(sc.dt), sc.n_steps, sc.params
    check_memory(recorded_bytes(sc), f"the formation run of {n} agents with t_final={sc.t_final} s at dt={dt} s "
                                     f"({n_steps} control periods, record_horizons={sc.record_horizons})")
    geo = sc.geometry
    yaw_offsets, K, n_e = geo.yaw_offsets_array, geo.error_gains, geo.n_errors
    slots = FormationSlots(geo)
    horizons = [_horizon(sc, i) for i in range(n)]
    record = sc.record_horizons and any(horizons)

    # what the run records: every agent's trace is a view into the (K+1, n, ...) arrays of the result
    layout = Trace.layout(n_steps, (), sc.estimator, sc.noise is not None, sc.faults.has_actuator_faults)
    stacked = Trace.arrays(layout, n_agents=n)
    x_ref = np.empty((n_steps + 1, n, N_STATES))
    v_ref = np.empty((n_steps + 1, n_f, n_e))
    e_est = np.empty((n_steps + 1, n_f, n_e))
    ref_h = np.full((n_steps, n, max(horizons) + 1, N_STATES), np.nan) if record else None

    streams = np.random.default_rng(sc.seed).spawn(n)              # one child stream per agent
    injectors = [sc.faults.injector(dt, n_steps, a.name, a.name in sc.prediction_followers, rng=streams[i])
                 for i, a in enumerate(agents)]
    estimators = [None] * n
    if sc.estimator:
        from quadlib.estimation.ekf import EKF
        estimators = [EKF(sc.ekf, params, np.asarray(a.x0)) for a in agents]

    def make_agent(i: int, controller: Controller, guidance=None) -> Agent:
        trace = Trace(**{name: arr[:, i] for name, arr in stacked.items()})
        wind = None if sc.wind is None else sc.wind.process(dt, streams[i].spawn(1)[0])   # own child stream
        return Agent(agents[i].name, controller, np.asarray(agents[i].x0), trace, dt, estimators[i], sc.noise,
                     streams[i], injectors[i], guidance, wind=wind)

    leader = make_agent(0, _leader_controller(sc))
    fleet_agents, guidances = [leader], []
    for j in range(n_f):
        i = j + 1
        nmpc_follower = horizons[i] > 0
        guidance = FollowerGuidance(leader, slots, j, K[j], yaw_offsets[j], dt,
                                    rows=horizons[i] + 1 if nmpc_follower else 2,
                                    use_prediction=nmpc_follower and sc.follower_reference == "prediction",
                                    injector=injectors[i], x_ref=x_ref[:, i], v_ref=v_ref[:, j], errors=e_est[:, j],
                                    horizons=ref_h[:, i] if record and nmpc_follower else None)
        guidances.append(guidance)
        fleet_agents.append(make_agent(i, _follower_controller(sc, j, guidance), guidance))
    avoid = sc.follower_nmpc.avoidance if n_f and horizons[1] else None
    board = None
    if avoid is not None:                          # neighbours' plans, one period old (NeighbourBoard)
        board = NeighbourBoard(fleet_agents, horizons[1] + 1, avoid.neighbours)
        for g in guidances:
            g.neighbours = board

    t = dt * np.arange(n_steps + 1)
    if hasattr(leader.controller, "tabulate"):            # an NMPC leader: its reference is a function of time
        leader.controller.tabulate(t, record=ref_h[:, 0, :horizons[0] + 1] if record else None)   # R_X(k) (4.38)
    supervisor = None
    if sc.election is not None:
        supervisor = Supervisor(sc.election, dt, fleet_agents, guidances, _active(injectors, sc, ("input",)),
                                _active(injectors, sc, ("input", "measurement")),
                                lambda j, t_e: _promote(sc, fleet_agents, guidances, slots, board, j, t_e))
    fleet = Fleet(fleet_agents, sc.plant_params, dt, plant_substeps(dt, sc.plant_integrator), sc.plant_integrator)
    wall0 = time.perf_counter()                          # the loop's wall time: after the set-up (the fleet too)
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=n_steps, desc="formation run")

    def after_step(k: int) -> None:
        if board is not None:
            board.record()
        if supervisor is not None:
            supervisor.after_period(k)
        if bar is not None:
            bar.update(1)

    fleet.run(t, after_step=after_step)
    if bar is not None:
        bar.close()
    for g, a in zip(guidances, fleet_agents[1:]):
        if a.guidance is not None:
            g.finish(n_steps, t[-1], a.feedback)
    x_ref[:, 0] = sc.reference.states(t)
    leader_index = np.zeros(n_steps + 1, dtype=np.int64) if supervisor is None else supervisor.leader_index
    for new in np.unique(leader_index[leader_index > 0]):     # an elected leader records its reference, also once lost
        since = np.logical_or.accumulate(leader_index == new)
        x_ref[since, new] = fleet_agents[new].controller.reference.states(t[since])
        v_ref[since, new - 1] = e_est[since, new - 1] = np.nan

    # NMPC statistics and plans
    solve = {key: np.full((n_steps, n), np.nan) for key in ("solve_time", "iterations", "cost")}
    solve_ok = np.full((n_steps, n), NOT_NMPC, dtype=np.int8)
    preds = np.full((n_steps, n, max(horizons) + 1, N_STATES), np.nan) if record else None
    counters = {}
    for i, a in enumerate(fleet_agents):
        info = a.trace.info
        counters[a.name] = dict(Counter(f"nmpc_status_{s.status}" for s in getattr(a.controller, "solutions", ())))
        counters[a.name].update(a.counters(faults=len(sc.faults) > 0))
        if supervisor is not None:
            counters[a.name][NO_CANDIDATE_COUNTER] = supervisor.no_candidate_steps[a.name]
        if "solve_time" not in info:
            continue
        for key, values in solve.items():
            values[:, i] = info[key]
        solve_ok[:, i] = np.asarray(info["success"], dtype=bool)
        if record:
            preds[:, i, :horizons[i] + 1] = info["prediction"]

    # true formation quantities, relative to the leader of each sample (after an election: the new one)
    xs = stacked["x"]
    leader_true = xs[np.arange(n_steps + 1), leader_index]
    desired = relative_offsets(geo.desired_offsets(t)[0], leader_index - 1)  # (K+1, n_f, d); NaN: the leader
    desired[lost_leaders(leader_index, n)[:, 1:]] = np.nan                   # nor have the lost leaders
    dim = desired.shape[-1]
    e_true = np.stack([formation_error(leader_true, xs[:, j + 1], desired[:, j], yaw_offsets[j]) for j in range(n_f)],
                      axis=1)
    e_true[np.isnan(desired[..., 0])] = np.nan                              # no slot, no formation error
    lam = np.stack([relative_position(leader_true, xs[:, j + 1], dim) for j in range(n_f)], axis=1)
    pos = xs[..., POSITION]
    distances = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=-1)

    kinds = sorted({kind for inj in injectors for kind in inj.flags})
    no_flags = np.zeros(n_steps + 1, dtype=bool)
    result_leader = leader_index if supervisor is not None else None
    result = FormationResult(
        t=t, x=xs, u=stacked["u"], x_ref=x_ref, v_ref=v_ref, formation_error=e_true, relative_position=lam,
        distances=distances, solve_time=solve["solve_time"], solve_iterations=solve["iterations"],
        solve_cost=solve["cost"], solve_success=solve_ok, x_hat=stacked.get("x_hat"), P_diag=stacked.get("P_diag"),
        z=stacked.get("z"), formation_error_est=e_est if sc.estimator else None, predictions=preds,
        reference_horizons=ref_h, u_command=stacked.get("u_command"), counters=counters, meta=sc.describe(),
        desired_offsets=desired if geo.schedule is not None or supervisor is not None else None,
        leader_index=result_leader,
        elections=[] if supervisor is None else supervisor.elections,
        fault_flags=flags_after_elections({kind: np.stack([inj.flags.get(kind, no_flags) for inj in injectors], axis=1)
                                           for kind in kinds}, _kinds(sc, ("prediction",)), result_leader))
    result.wall_time_s = time.perf_counter() - wall0
    return result
