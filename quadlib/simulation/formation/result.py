"""What a formation run produced: :class:`FormationResult`, saved to and loaded from ONE ``.npz`` file."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from quadlib.formation.geometry import desired_position
from quadlib.simulation.closed_loop import Result
from quadlib.simulation.faults import any_fault_active
from quadlib.simulation.persistence import SavedArrays

#: Value of ``FormationResult.solve_success`` for agents that do not solve an NLP.
NOT_NMPC = -1


@dataclass
class FormationResult(SavedArrays):
    """Everything a formation run produced; ``n`` agents (leader first), ``n_f = n - 1`` followers.

    Arrays (``K`` control periods)
    ------------------------------
    t : (K+1,) sample times [s]
    x : (K+1, n, 12) true states;  u : (K, n, 4) inputs applied to the plants
    u_command : (K, n, 4) the controllers' commands when the run has actuator faults (else ``None``; then
        they equal ``u``)
    x_ref : (K+1, n, 12) each agent's reference at t_k (leader: its trajectory; follower: row 0 of its
        reference horizon, positions (5.64), velocities (5.25)/(5.63))
    v_ref : (K+1, n_f, n_e) formation-controller output v_i^ref = [v_x, v_y (follower body frame), psi'(, v_z)] (5.25);
        n_e = 3 for planar offsets, 4 with the vertical channel (3D offsets or a schedule)
    formation_error : (K+1, n_f, n_e) e_i of (5.14)-(5.16) (+ e_iz) from the TRUE states [m, m, rad(, m)], about
        the leader of each sample; NaN for an agent without a slot (an elected leader, a lost one)
    formation_error_est : (K+1, n_f, 3) the same from the feedback (estimated) states, or ``None``
    relative_position : (K+1, n_f, 2|3) true lambda_i of (5.6)-(5.7) (+ z_i - z_L for 3D offsets) [m]
    distances : (K+1, n, n) true 3-D distances between agents [m]
    x_hat, P_diag : (K+1, n, 12) EKF estimates and variances, or ``None``
    z : (K+1, n, 6) measurements, or ``None`` (no noise model)
    predictions : (K, n, N+1, 12) NMPC predicted states P_{i,X}(k), N the longest horizon of the run (rows
        beyond an agent's own horizon, and PD agents, are NaN), or ``None``
    reference_horizons : (K, n, N+1, 12) NMPC reference matrices R_{i,X}(k) (NaN for PD agents), or ``None``
    solve_time [s], solve_iterations, solve_cost : (K, n) NMPC statistics (NaN for PD agents)
    solve_success : (K, n) int8: 1 solved, 0 solver failure, -1 (``NOT_NMPC``) agent without NMPC

    desired_offsets : (K+1, n_f, 2|3) lambda_j^d(t_k) [m] of each follower relative to the leader of that sample
        (a schedule's time-varying offsets; after an election re-anchored on the new leader; NaN rows: the
        current leader's and the lost leaders'), or ``None`` for a fixed shape and a fixed leader (then
        ``meta['offsets']``)
    leader_index : (K+1,) the agent leading at t_k (0 = the original leader), or ``None`` without elections
    elections : one dict per leader election, in order (a run may hold several,
        :mod:`quadlib.simulation.formation.election`): ``t`` [s], ``lost``, ``elected`` (agent names), ``cause``

    fault_flags : per fault kind of the run's schedule, a boolean (K+1, n) array: that fault is active on
        agent i at t_k (:mod:`quadlib.simulation.faults`).  The leader-link kinds (``prediction_loss``,
        ``link_loss``) describe the ORIGINAL leader's links: they are set only while it leads (after the first
        election nobody listens on those links; an elected leader's links are not hit by the schedule)

    counters : per agent name, event counts (EKF, NMPC statuses, the ``fault_*`` counters; with elections
        ``election_no_candidate_steps``: periods this agent was lost as leader with nobody to elect);  meta : the
    scenario description (JSON).  ``save``/``load``: ONE ``.npz`` file (:mod:`quadlib.simulation.persistence`).
    """

    ARRAY_DICTS = {"fault_flags": "fault__"}
    JSON_FIELDS = ("counters", "meta", "elections")
    OPTIONAL_JSON_FIELDS = ("elections",)

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    x_ref: np.ndarray
    v_ref: np.ndarray
    formation_error: np.ndarray
    relative_position: np.ndarray
    distances: np.ndarray
    solve_time: np.ndarray
    solve_iterations: np.ndarray
    solve_cost: np.ndarray
    solve_success: np.ndarray
    x_hat: np.ndarray | None = None
    P_diag: np.ndarray | None = None
    z: np.ndarray | None = None
    formation_error_est: np.ndarray | None = None
    predictions: np.ndarray | None = None
    reference_horizons: np.ndarray | None = None
    u_command: np.ndarray | None = None
    counters: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    fault_flags: dict = field(default_factory=dict)
    desired_offsets: np.ndarray | None = None
    leader_index: np.ndarray | None = None
    elections: list = field(default_factory=list)

    def min_distance(self) -> tuple[float, float, str, str]:
        """The smallest true 3-D distance between two agents over the run: (distance [m], time [s], name, name)."""
        d = np.array(self.distances, dtype=float)
        d[:, np.arange(d.shape[1]), np.arange(d.shape[1])] = np.inf
        k, a, b = np.unravel_index(int(np.argmin(d)), d.shape)
        names = self.agent_names
        return float(d[k, a, b]), float(self.t[k]), names[min(a, b)], names[max(a, b)]

    def min_distance_series(self) -> np.ndarray:
        """(K+1,) smallest true distance between any two agents at each sample [m]."""
        d = np.array(self.distances, dtype=float)
        d[:, np.arange(d.shape[1]), np.arange(d.shape[1])] = np.inf
        return d.min(axis=(1, 2))

    @property
    def fault_active(self) -> np.ndarray:
        """Boolean (K+1, n): some fault is active on agent i at t_k."""
        return any_fault_active(self.fault_flags, self.x.shape[:2])

    # --- convenience views ----------------------------------------------------------------------------
    @property
    def agent_names(self) -> list[str]:
        return list(self.meta["agents"])

    @property
    def n_agents(self) -> int:
        return self.x.shape[1]

    def index(self, name: str) -> int:
        """Index of the agent called ``name`` (0 = leader)."""
        try:
            return self.agent_names.index(name)
        except ValueError:
            raise ValueError(f"no agent named {name!r}; agents are {self.agent_names}") from None

    def leader_distance(self) -> np.ndarray:
        """(K+1, n_f) true distance of each follower to the leader [m]."""
        return self.distances[:, 0, 1:]

    def planar_distance_error(self) -> np.ndarray:
        """(K+1, n_f) |lambda_i| - |lambda_i^d| in the x-y plane [m]."""
        lam_d = np.asarray(self.meta["offsets"], float)
        return np.linalg.norm(self.relative_position, axis=-1) - np.hypot(lam_d[:, 0], lam_d[:, 1])

    def formation_error_rms(self, t_start: float = 0.0, est: bool = False) -> np.ndarray:
        """(n_f,) RMS over t >= ``t_start`` of the planar formation error |(e_x, e_y)| [m]."""
        e = self.formation_error_est if est else self.formation_error
        if e is None:
            raise ValueError("this run has no estimated formation error (estimator was off)")
        mask = self.t >= t_start - 1e-12
        return np.sqrt(np.mean(np.sum(e[mask][..., :2] ** 2, axis=-1), axis=0))

    def agent_result(self, agent: int | str) -> Result:
        """One agent's run as a single-agent :class:`quadlib.simulation.closed_loop.Result` (for the chapter-4
        metrics/plots)."""
        i = self.index(agent) if isinstance(agent, str) else int(agent)
        info = {}
        if self.solve_success[:, i].min() != NOT_NMPC:
            info = {"solve_time": self.solve_time[:, i], "iterations": self.solve_iterations[:, i],
                    "cost": self.solve_cost[:, i], "success": self.solve_success[:, i].astype(bool)}
        meta = {"agent": self.agent_names[i], "controller": self.meta["controllers"][i],
                "dt": self.meta["dt"], "t_final": self.meta["t_final"], "n_steps": self.meta["n_steps"]}
        pick = lambda a: None if a is None else a[:, i]  # noqa: E731
        if self.u_command is not None:
            info["u_command"] = self.u_command[:, i]
        return Result(t=self.t, x=self.x[:, i], u=self.u[:, i], x_ref=self.x_ref[:, i], x_hat=pick(self.x_hat),
                      P_diag=pick(self.P_diag), z=pick(self.z), info=info,
                      counters=dict(self.counters.get(self.agent_names[i], {})), meta=meta,
                      fault_flags={k: v[:, i] for k, v in self.fault_flags.items()})


def desired_positions(result: FormationResult) -> np.ndarray:
    """(K+1, n_f, 2|3) desired follower positions (5.64) around the TRUE leader of each sample [m] (for plots
    of the 'V'; 3 coordinates for 3D offsets or a schedule, NaN for an elected leader's own slot)."""
    if result.desired_offsets is None:
        lam_d = np.asarray(result.meta["offsets"], float)
        return np.stack([desired_position(result.x[:, 0], lam_d[j]) for j in range(lam_d.shape[0])], axis=1)
    lead = np.zeros(len(result.t), dtype=int) if result.leader_index is None else result.leader_index
    x_leader = result.x[np.arange(len(result.t)), lead]
    return np.stack([desired_position(x_leader, result.desired_offsets[:, j])
                     for j in range(result.desired_offsets.shape[1])], axis=1)
