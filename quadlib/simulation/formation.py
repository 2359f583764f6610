"""Multi-agent leader-follower simulation of thesis chapter 5: one leader, any number of followers.

:class:`FormationScenario` describes a run (agents, formation, controller per agent, follower reference mode,
EKF on/off, noise, seed, duration, control period); :func:`run_formation` simulates it and returns a
:class:`FormationResult` that saves to and loads from ONE ``.npz`` file without re-simulating.

Per control period ``k`` (time ``t_k = k dt``), following the conventions of
:func:`quadlib.simulation.closed_loop.run_closed_loop`:

1. every agent measures ``z = h_mes(x) + v`` (when a noise model is given) and, with the estimator on, its
   own EKF fuses it; the FEEDBACK state of an agent is its EKF estimate (estimator on) or its true state;
2. the leader's controller acts on its feedback: cascade PD (4.1)-(4.13) on the reference, or NMPC on the
   reference sampled over the horizon; an NMPC leader's predicted states P_{L,X}(k) (5.60) are kept;
3. each follower's formation controller uses the leader's and its own FEEDBACK states:
   * PD follower: the Lyapunov controller (5.25) gives body-frame velocity references, tracked by the
     follower PD (5.30)-(5.41) at the leader's altitude;
   * NMPC follower: a full reference horizon (5.60)-(5.64) built from P_{L,X}(k) (``'prediction'``, the
     thesis's scheme; the leader's prediction at the same instant k is used, i.e. communication is taken as
     instantaneous) or from the leader's current state held constant (``'naive'``);
4. all plants move one period (RK4 sub-steps; identical agents, so one batched call), process noise is
   added per agent, and each EKF predicts with its agent's input.

Random numbers: ONE ``numpy.random.default_rng(seed)`` per run, from which one independent child stream per
agent (leader first, then the followers in order) is spawned with ``Generator.spawn``; an agent's
measurement and process noise are drawn from its own stream only.

Faults (:mod:`quadlib.simulation.faults`, ``FormationScenario.faults``) act inside this loop, per agent: measurement
faults on z before the EKF update (step 1), a :class:`quadlib.simulation.faults.PredictionLoss` replaces P_{L,X}(k) by
the
naive prediction for the NMPC followers it hits (step 3), actuator faults sit between each agent's command and
its plant (step 4; the EKFs predict with the commands).  They draw no random numbers.

Choices (documented here, surfaced in the report): all agents share one control period ``dt`` (NMPC and EKF
settings must use the same ``dt``); every EKF starts at its agent's true initial state (the thesis's
P_0 = 0.001 I says the initial state is known); in ``'prediction'`` mode the first row of P_{L,X}(k) is
replaced by the leader's feedback state (it equals it up to the NLP's constraint tolerance); the recorded
follower reference ``x_ref`` is row 0 of its reference horizon (for PD followers: the instantaneous
formation reference, positions by (5.64) and velocities by (5.25)).
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from typing import Any

import numpy as np

from quadlib.control.pd import CascadePD, PDGains
from quadlib.core.validate import finite_array, non_negative, positive
from quadlib.formation.follower_pd import FollowerPD, FollowerPDGains
from quadlib.formation.geometry import FormationGeometry, desired_position, formation_error, relative_position
from quadlib.formation.references import follower_reference_horizon, naive_leader_prediction
from quadlib.simulation.closed_loop import Result
from quadlib.simulation.faults import FaultSchedule
from quadlib.simulation.persistence import SavedArrays
from quadlib.vehicle.model import MEASURED_STATES, N_INPUTS, N_STATES, State, plant_step, plant_substeps
from quadlib.vehicle.params import InputLimits, QuadParams
from quadlib.vehicle.reference import chapter5_leader_reference

#: Controller types an agent can use.
CONTROLLERS = ("pd", "nmpc")
#: How an NMPC follower's reference horizon is built (section 5.2.3.6).
REFERENCE_MODES = ("prediction", "naive")
#: Value of ``FormationResult.solve_success`` for agents that do not solve an NLP.
NOT_NMPC = -1
N_MEAS = len(MEASURED_STATES)


@dataclass(frozen=True)
class AgentSpec:
    """One quadrotor of the formation.

    Attributes
    ----------
    name : unique label (e.g. ``'L'``, ``'F1'``)
    x0 : initial true state (12,), order of (3.24) [m, m/s, rad, rad/s]
    controller : ``'pd'`` (leader: cascade PD of section 4.2; follower: velocity PD of section 5.2.2) or
        ``'nmpc'`` (sections 4.3 / 5.2.3)
    params : the agent's model parameters; the thesis assumes identical agents and :class:`FormationScenario`
        enforces it
    """

    name: str
    x0: tuple = (0.0,) * N_STATES
    controller: str = "pd"
    params: QuadParams = field(default_factory=QuadParams)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"AgentSpec.name must be a non-empty string, got {self.name!r}")
        x0 = finite_array(f"AgentSpec({self.name}).x0", self.x0, (N_STATES,))
        object.__setattr__(self, "x0", tuple(float(v) for v in x0))
        if self.controller not in CONTROLLERS:
            raise ValueError(f"AgentSpec({self.name}).controller must be one of {CONTROLLERS}, got {self.controller!r}")
        if not isinstance(self.params, QuadParams):
            raise ValueError(f"AgentSpec({self.name}).params must be a QuadParams, got {type(self.params).__name__}")


def _initial_state(position) -> tuple:
    x0 = np.zeros(N_STATES)
    x0[[State.X, State.Y, State.Z]] = position
    return tuple(x0)


@dataclass(frozen=True)
class FormationScenario:
    """A leader-follower formation run (validated before anything is simulated).

    Attributes
    ----------
    leader : :class:`AgentSpec` of the leader (tracks ``reference``)
    followers : one :class:`AgentSpec` per follower, in the order of ``geometry.offsets``
    geometry : :class:`quadlib.formation.geometry.FormationGeometry` (offsets lambda^d, yaw offsets, K)
    t_final : simulated duration [s];  dt : control period of every agent [s]
    follower_reference : ``'prediction'`` (reference horizon from the leader NMPC's predicted states,
        (5.60)-(5.64); needs an NMPC leader) or ``'naive'`` (the leader's current state held constant over
        the horizon); used by NMPC followers only
    estimator : run one EKF per agent and feed every controller and the formation controller with estimates
    noise : true noise (``quadlib.estimation.noise.NoiseModel``); required when ``estimator``; ``None`` = no noise
    ekf : ``quadlib.estimation.ekf.EKFSettings`` (same for all agents, ``dt`` must equal ``dt``); ``None`` -> thesis
        (4.79)
    nmpc : ``quadlib.control.nmpc.NMPCSettings`` of an NMPC leader (``dt`` must equal ``dt``); ``None`` -> Table 4.4
        (the module's defaults) at ``dt``
    follower_nmpc : ``NMPCSettings`` of NMPC followers; ``None`` -> ``nmpc`` with Q = I (Table 5.2 prints 11
        ones for 12 states; we read the missing entry as 1 too, so the yaw-rate reference r = psi'^ref of
        the formation controller is tracked).  In ``'prediction'`` mode its horizon must not exceed the
        leader's (the first N_F + 1 rows of P_{L,X}(k) are used)
    follower_pd_rate, follower_feedforward_tau : ``reference_rate`` and ``feedforward_tau`` [s] of the
        follower PD (see :class:`quadlib.formation.follower_pd.FollowerPD`)
    leader_gains : cascade PD gains of a PD leader (Table 4.3)
    follower_gains : velocity PD gains of PD followers (Table 5.1)
    limits : input saturations (Tables 4.3 / 5.1)
    reference : the leader's reference (``states(t)``); ``None`` -> section 5.3 helix with psi = 0
    seed : seed of the run's single ``numpy.random.Generator``
    record_horizons : keep every NMPC agent's predicted states and reference horizon at every step
    faults : :class:`quadlib.simulation.faults.FaultSchedule` (or an iterable of faults) naming the agents they hit;
        measurement faults need ``estimator=True``; a ``PredictionLoss`` needs NMPC followers in
        ``'prediction'`` mode
    """

    leader: AgentSpec
    followers: tuple
    geometry: FormationGeometry
    t_final: float = 60.0
    dt: float = 0.01
    follower_reference: str = "prediction"
    estimator: bool = False
    noise: Any = None
    ekf: Any = None
    nmpc: Any = None
    follower_nmpc: Any = None
    follower_pd_rate: str = "model"
    follower_feedforward_tau: float = 0.1
    leader_gains: PDGains = field(default_factory=PDGains.thesis_table_4_3)
    follower_gains: FollowerPDGains = field(default_factory=FollowerPDGains.thesis_table_5_1)
    limits: InputLimits = field(default_factory=InputLimits)
    reference: Any = None
    seed: int = 0
    record_horizons: bool = True
    faults: Any = ()

    def __post_init__(self) -> None:
        if not isinstance(self.leader, AgentSpec):
            raise ValueError(f"FormationScenario.leader must be an AgentSpec, got {type(self.leader).__name__}")
        followers = tuple(self.followers)
        if len(followers) < 1:
            raise ValueError("FormationScenario.followers must hold at least one follower, got none")
        for f in followers:
            if not isinstance(f, AgentSpec):
                raise ValueError(f"FormationScenario.followers must hold AgentSpec objects, got {type(f).__name__}")
        object.__setattr__(self, "followers", followers)
        if not isinstance(self.geometry, FormationGeometry):
            raise ValueError(f"FormationScenario.geometry must be a FormationGeometry, got {type(self.geometry).__name__}")
        if self.geometry.n_followers != len(followers):
            raise ValueError(f"FormationScenario.geometry has {self.geometry.n_followers} offsets but there are "
                             f"{len(followers)} followers")
        names = [a.name for a in self.agents]
        if len(set(names)) != len(names):
            raise ValueError(f"FormationScenario agent names must be unique, got {names}")
        for a in followers:
            if a.params != self.leader.params:
                raise ValueError(f"FormationScenario: agent {a.name!r} has params {a.params} but the leader "
                                 f"{self.leader.name!r} has {self.leader.params}; the thesis's formation assumes "
                                 f"identical agents")
        dt = positive("FormationScenario.dt", self.dt)
        t_final = positive("FormationScenario.t_final", self.t_final)
        if int(round(t_final / dt)) < 1:
            raise ValueError(f"FormationScenario.t_final={t_final} must be at least one control period dt={dt}")
        if self.follower_reference not in REFERENCE_MODES:
            raise ValueError(f"FormationScenario.follower_reference must be one of {REFERENCE_MODES}, "
                             f"got {self.follower_reference!r}")
        nmpc_followers = [a.name for a in followers if a.controller == "nmpc"]
        if nmpc_followers and self.follower_reference == "prediction" and self.leader.controller != "nmpc":
            raise ValueError(f"FormationScenario.follower_reference='prediction' needs the leader's NMPC predictions, "
                             f"but the leader uses {self.leader.controller!r} (NMPC followers: {nmpc_followers}); "
                             f"use follower_reference='naive' or an NMPC leader")
        if not isinstance(self.estimator, (bool, np.bool_)):
            raise ValueError(f"FormationScenario.estimator must be a bool, got {self.estimator!r}")
        if not isinstance(self.record_horizons, (bool, np.bool_)):
            raise ValueError(f"FormationScenario.record_horizons must be a bool, got {self.record_horizons!r}")
        if self.estimator and self.noise is None:
            raise ValueError("FormationScenario.noise is required when estimator=True (the EKF needs "
                             "measurements); use NoiseModel.noiseless() for exact measurements")
        if self.noise is not None and not (hasattr(self.noise, "measure") and hasattr(self.noise, "disturb")):
            raise ValueError(f"FormationScenario.noise must provide measure(x, rng) and disturb(x, dt, rng), "
                             f"got {type(self.noise).__name__}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"FormationScenario.seed must be a non-negative integer, got {self.seed!r}")
        if not isinstance(self.leader_gains, PDGains):
            raise ValueError(f"FormationScenario.leader_gains must be PDGains, got {type(self.leader_gains).__name__}")
        if not isinstance(self.follower_gains, FollowerPDGains):
            raise ValueError(f"FormationScenario.follower_gains must be FollowerPDGains, "
                             f"got {type(self.follower_gains).__name__}")
        if self.reference is None:
            object.__setattr__(self, "reference", chapter5_leader_reference(self.leader.params))
        elif not hasattr(self.reference, "states"):
            raise ValueError(f"FormationScenario.reference must provide states(t), got {type(self.reference).__name__}")
        if self.estimator:
            from quadlib.estimation.ekf import EKFSettings
            if self.ekf is None:
                object.__setattr__(self, "ekf", EKFSettings.thesis_4_79(dt))
            elif not isinstance(self.ekf, EKFSettings):
                raise ValueError(f"FormationScenario.ekf must be an EKFSettings, got {type(self.ekf).__name__}")
            if abs(self.ekf.dt - dt) > 1e-12:
                raise ValueError(f"FormationScenario.ekf.dt={self.ekf.dt} must equal the control period dt={dt}")
        from quadlib.formation.follower_pd import REFERENCE_RATES
        if self.follower_pd_rate not in REFERENCE_RATES:
            raise ValueError(f"FormationScenario.follower_pd_rate must be one of {REFERENCE_RATES}, "
                             f"got {self.follower_pd_rate!r}")
        non_negative("FormationScenario.follower_feedforward_tau", self.follower_feedforward_tau)
        if any(a.controller == "nmpc" for a in self.agents):
            from dataclasses import replace

            from quadlib.control.nmpc import NMPCSettings
            if self.nmpc is None:
                object.__setattr__(self, "nmpc", NMPCSettings(dt=dt))
            if self.follower_nmpc is None:
                object.__setattr__(self, "follower_nmpc", replace(self.nmpc, Q=(1.0,) * N_STATES))
            for name in ("nmpc", "follower_nmpc"):
                value = getattr(self, name)
                if not isinstance(value, NMPCSettings):
                    raise ValueError(f"FormationScenario.{name} must be an NMPCSettings, got {type(value).__name__}")
                if abs(value.dt - dt) > 1e-12:
                    raise ValueError(f"FormationScenario.{name}.dt={value.dt} must equal the control period dt={dt}")
            if (nmpc_followers and self.follower_reference == "prediction"
                    and self.follower_nmpc.horizon > self.nmpc.horizon):
                raise ValueError(f"FormationScenario.follower_nmpc.horizon={self.follower_nmpc.horizon} exceeds the "
                                 f"leader's horizon {self.nmpc.horizon}: the leader's prediction P_L,X(k) is too "
                                 f"short for the 'prediction' reference mode")
        object.__setattr__(self, "faults", FaultSchedule.coerce(self.faults))
        self.faults.check(t_final, dt, agents=names, prediction_followers=self.prediction_followers,
                          followers=[a.name for a in followers], estimator=bool(self.estimator))

    @property
    def prediction_followers(self) -> tuple:
        """Names of the followers whose reference horizon is built from the leader's prediction P_{L,X}(k)."""
        if self.follower_reference != "prediction":
            return ()
        return tuple(a.name for a in self.followers if a.controller == "nmpc")

    @property
    def agents(self) -> tuple:
        """Leader first, then the followers."""
        return (self.leader,) + tuple(self.followers)

    @property
    def params(self) -> QuadParams:
        """The (identical) model parameters of every agent."""
        return self.leader.params

    @property
    def n_steps(self) -> int:
        return int(round(self.t_final / self.dt))

    @classmethod
    def thesis(cls, controller: str = "pd", estimator: bool = False, t_final: float = 60.0, dt: float | None = None,
               follower_reference: str = "prediction", **overrides) -> "FormationScenario":
        """The section 5.3 run: leader at the origin on the helix, F1 at (-1, -1, 0) and F2 at (-1, 1, 0) in the
        'V' of :meth:`FormationGeometry.thesis_v_shape`, every agent with ``controller``.

        ``dt`` defaults to 0.01 s for PD (``quadlib.control.pd.PD_DT``) and 0.05 s for NMPC (Table 5.2).  With
        ``estimator=True`` and no ``noise`` override, the project's default ``NoiseModel()`` is injected.
        """
        if dt is None:
            dt = 0.05 if controller == "nmpc" else 0.01
        if estimator and "noise" not in overrides:
            from quadlib.estimation.noise import NoiseModel
            overrides["noise"] = NoiseModel()
        return cls(leader=AgentSpec("L", _initial_state((0.0, 0.0, 0.0)), controller),
                   followers=(AgentSpec("F1", _initial_state((-1.0, -1.0, 0.0)), controller),
                              AgentSpec("F2", _initial_state((-1.0, 1.0, 0.0)), controller)),
                   geometry=FormationGeometry.thesis_v_shape(), t_final=t_final, dt=dt,
                   follower_reference=follower_reference, estimator=estimator, **overrides)

    def describe(self) -> dict:
        """JSON-able description of the scenario (stored in ``FormationResult.meta``)."""
        def settings(obj):
            if obj is None:
                return None
            if is_dataclass(obj):
                return {f.name: _jsonable(getattr(obj, f.name)) for f in fields(obj)}
            return repr(obj)
        out = {
            "agents": [a.name for a in self.agents],
            "controllers": [a.controller for a in self.agents],
            "x0": [list(a.x0) for a in self.agents],
            "params": asdict(self.params),
            "offsets": [list(o) for o in self.geometry.offsets],
            "yaw_offsets": list(self.geometry.yaw_offsets),
            "K": self.geometry.K_array.tolist(),
            "t_final": float(self.t_final), "dt": float(self.dt), "n_steps": self.n_steps,
            "substeps": plant_substeps(self.dt),
            "follower_reference": self.follower_reference, "estimator": bool(self.estimator),
            "noise": settings(self.noise), "ekf": settings(self.ekf) if self.estimator else None,
            "nmpc": settings(self.nmpc) if self.leader.controller == "nmpc" else None,
            "follower_nmpc": settings(self.follower_nmpc) if any(a.controller == "nmpc" for a in self.followers)
            else None,
            "follower_pd_rate": self.follower_pd_rate,
            "follower_feedforward_tau": float(self.follower_feedforward_tau),
            "leader_gains": self.leader_gains.as_array().tolist(),
            "follower_gains": self.follower_gains.as_array().tolist(), "limits": asdict(self.limits),
            "reference": repr(self.reference), "seed": int(self.seed),
            "record_horizons": bool(self.record_horizons),
        }
        if len(self.faults):                       # fault-free descriptions are unchanged
            out["faults"] = self.faults.describe()
        return out


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if is_dataclass(v):
        return {f.name: _jsonable(getattr(v, f.name)) for f in fields(v)}
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    return repr(v)


# --- result ------------------------------------------------------------------------------------------------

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
    v_ref : (K+1, n_f, 3) formation-controller output v_i^ref = [v_x, v_y (follower body frame), psi'] (5.25)
    formation_error : (K+1, n_f, 3) e_i of (5.14)-(5.16) from the TRUE states [m, m, rad]
    formation_error_est : (K+1, n_f, 3) the same from the feedback (estimated) states, or ``None``
    relative_position : (K+1, n_f, 2) true lambda_i of (5.6)-(5.7) [m]
    distances : (K+1, n, n) true 3-D distances between agents [m]
    x_hat, P_diag : (K+1, n, 12) EKF estimates and variances, or ``None``
    z : (K+1, n, 6) measurements, or ``None`` (no noise model)
    predictions : (K, n, N+1, 12) NMPC predicted states P_{i,X}(k), N the longest horizon of the run (rows
        beyond an agent's own horizon, and PD agents, are NaN), or ``None``
    reference_horizons : (K, n, N+1, 12) NMPC reference matrices R_{i,X}(k) (NaN for PD agents), or ``None``
    solve_time [s], solve_iterations, solve_cost : (K, n) NMPC statistics (NaN for PD agents)
    solve_success : (K, n) int8: 1 solved, 0 solver failure, -1 (``NOT_NMPC``) agent without NMPC

    fault_flags : per fault kind of the run's schedule, a boolean (K+1, n) array: that fault is active on
        agent i at t_k (:mod:`quadlib.simulation.faults`)

    counters : per agent name, event counts (EKF, NMPC statuses, the ``fault_*`` counters);  meta : the
    scenario description (JSON).  ``save``/``load``: ONE ``.npz`` file (:mod:`quadlib.simulation.persistence`).
    """

    ARRAY_DICTS = {"fault_flags": "fault__"}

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

    @property
    def fault_active(self) -> np.ndarray:
        """Boolean (K+1, n): some fault is active on agent i at t_k."""
        active = np.zeros(self.x.shape[:2], dtype=bool)
        for flags in self.fault_flags.values():
            active |= flags
        return active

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


# --- the engine ------------------------------------------------------------------------------------------

class _LeaderNMPC:
    """Leader NMPC on its reference sampled over the horizon (thesis section 4.3)."""

    def __init__(self, settings, params, limits, reference):
        from quadlib.control.nmpc import NMPC
        self.nmpc = NMPC(settings, params, limits)
        self.reference = reference
        self.offsets = settings.dt * np.arange(settings.horizon + 1)

    def reference_horizon(self, t: float) -> np.ndarray:
        return self.reference.states(t + self.offsets)


def run_formation(scenario: FormationScenario, progress: bool = False) -> FormationResult:
    """Simulate ``scenario`` (see the module docstring for the per-step order) and return the result.

    ``progress`` shows a tqdm bar.  The run's wall time is attached as ``result.wall_time_s`` (kept out of
    ``meta``, which is deterministic).  Raises :class:`quadlib.vehicle.model.SingularityError` if an agent diverges.
    """
    if not isinstance(scenario, FormationScenario):
        raise ValueError(f"scenario must be a FormationScenario, got {type(scenario).__name__}")
    sc = scenario
    agents = sc.agents
    n, n_f = len(agents), len(sc.followers)
    dt, n_steps, params, lim = float(sc.dt), sc.n_steps, sc.params, sc.limits
    substeps = plant_substeps(dt)
    geo = sc.geometry
    offsets, yaw_offsets, K = geo.offsets_array, geo.yaw_offsets_array, geo.K_array

    streams = np.random.default_rng(sc.seed).spawn(n)              # one child stream per agent
    prediction_followers = sc.prediction_followers
    injectors = [sc.faults.injector(dt, n_steps, a.name, a.name in prediction_followers) for a in agents]
    ekfs = None
    if sc.estimator:
        from quadlib.estimation.ekf import EKF
        ekfs = [EKF(sc.ekf, params, np.asarray(a.x0)) for a in agents]

    # controllers
    uses_nmpc = [a.controller == "nmpc" for a in agents]
    horizons = [0] * n
    if uses_nmpc[0]:
        horizons[0] = int(sc.nmpc.horizon)
    for i in range(1, n):
        if uses_nmpc[i]:
            horizons[i] = int(sc.follower_nmpc.horizon)
    n_max = max(horizons)
    leader_pd = leader_nmpc = None
    if uses_nmpc[0]:
        leader_nmpc = _LeaderNMPC(sc.nmpc, params, lim, sc.reference)
    else:
        leader_pd = CascadePD(sc.leader_gains, sc.reference, dt, params, lim)
    follower_ctrl = []
    for a in sc.followers:
        if a.controller == "nmpc":
            from quadlib.control.nmpc import NMPC
            follower_ctrl.append(NMPC(sc.follower_nmpc, params, lim))
        else:
            follower_ctrl.append(FollowerPD(sc.follower_gains, dt, params, lim, sc.follower_pd_rate,
                                            sc.follower_feedforward_tau))

    # storage
    t = dt * np.arange(n_steps + 1)
    xs = np.empty((n_steps + 1, n, N_STATES))
    us = np.empty((n_steps, n, N_INPUTS))
    x_ref = np.empty((n_steps + 1, n, N_STATES))
    v_ref = np.empty((n_steps + 1, n_f, 3))
    e_est = np.empty((n_steps + 1, n_f, 3))
    x_hat = np.empty((n_steps + 1, n, N_STATES)) if ekfs else None
    P_diag = np.empty((n_steps + 1, n, N_STATES)) if ekfs else None
    zs = np.full((n_steps + 1, n, N_MEAS), np.nan) if sc.noise is not None else None
    record = sc.record_horizons and any(uses_nmpc)
    preds = np.full((n_steps, n, n_max + 1, N_STATES), np.nan) if record else None
    ref_h = np.full((n_steps, n, n_max + 1, N_STATES), np.nan) if record else None
    solve_time = np.full((n_steps, n), np.nan)
    solve_iter = np.full((n_steps, n), np.nan)
    solve_cost = np.full((n_steps, n), np.nan)
    solve_ok = np.full((n_steps, n), NOT_NMPC, dtype=np.int8)
    counters: dict[str, dict[str, int]] = {a.name: {} for a in agents}

    def bump(name: str, key: str) -> None:
        counters[name][key] = counters[name].get(key, 0) + 1

    def sense(k: int, x: np.ndarray) -> np.ndarray:
        """Steps 1: measure, fuse; return the feedback states (n, 12)."""
        if sc.noise is not None:
            for i in range(n):
                zs[k, i] = injectors[i].measure(k, sc.noise.measure(x[i], streams[i]))
                if ekfs:
                    ekfs[i].update(zs[k, i])
        if ekfs:
            for i in range(n):
                x_hat[k, i], P_diag[k, i] = ekfs[i].x, np.diag(ekfs[i].P)
            return x_hat[k].copy()
        return x.copy()

    def instantaneous_reference(k: int, x_fb: np.ndarray) -> None:
        """Row-0 references and formation commands from the feedback states (used at the last sample)."""
        x_ref[k, 0] = sc.reference.states(t[k])
        for j in range(n_f):
            h = follower_reference_horizon(naive_leader_prediction(x_fb[0], 1), x_fb[j + 1], offsets[j], dt,
                                           K[j], yaw_offsets[j])
            x_ref[k, j + 1], v_ref[k, j], e_est[k, j] = h.states[0], h.v_body[0], h.errors[0]

    def record_solution(k: int, i: int, sol, x_ref_h: np.ndarray) -> None:
        solve_time[k, i], solve_iter[k, i], solve_cost[k, i] = sol.solve_time, sol.iterations, sol.cost
        solve_ok[k, i] = 1 if sol.success else 0
        bump(agents[i].name, f"nmpc_status_{sol.status}")
        if record:
            rows = horizons[i] + 1
            preds[k, i, :rows], ref_h[k, i, :rows] = sol.X, x_ref_h

    if leader_pd is not None:
        leader_pd.reset()
    for c in follower_ctrl:
        if isinstance(c, FollowerPD):
            c.reset()
    u_cmd = np.empty((n_steps, n, N_INPUTS)) if sc.faults.has_actuator_faults else None
    x = np.array([a.x0 for a in agents], dtype=float)
    xs[0] = x
    wall0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=n_steps, desc="formation run")

    for k in range(n_steps):
        x_fb = sense(k, x)
        u = np.empty((n, N_INPUTS))

        # 2. leader
        x_ref[k, 0] = sc.reference.states(t[k])
        leader_prediction = None
        if leader_nmpc is not None:
            r = leader_nmpc.reference_horizon(t[k])
            sol = leader_nmpc.nmpc.solve(x_fb[0], r)
            u[0] = sol.u
            record_solution(k, 0, sol, r)
            leader_prediction = np.array(sol.X, dtype=float)
            leader_prediction[0] = x_fb[0]                        # P_{L,X}(k) row 0 := the leader's state
        else:
            u[0] = leader_pd(t[k], x_fb[0])

        # 3. followers
        for j, ctrl in enumerate(follower_ctrl):
            i = j + 1
            if isinstance(ctrl, FollowerPD):
                h = follower_reference_horizon(naive_leader_prediction(x_fb[0], 1), x_fb[i], offsets[j], dt,
                                               K[j], yaw_offsets[j])
                u[i] = ctrl(x_fb[i], h.v_body[0], h.states[0, State.Z], h.states[0, State.ZDOT])   # (5.30)-(5.41)
            else:
                use_prediction = sc.follower_reference == "prediction" and injectors[i].receive(k, leader_prediction) is not None
                pred = (leader_prediction[:horizons[i] + 1] if use_prediction
                        else naive_leader_prediction(x_fb[0], horizons[i]))       # (5.60) or naive
                h = follower_reference_horizon(pred, x_fb[i], offsets[j], dt, K[j], yaw_offsets[j])  # (5.61)-(5.64)
                sol = ctrl.solve(x_fb[i], h.states)
                u[i] = sol.u
                record_solution(k, i, sol, h.states)
            x_ref[k, i], v_ref[k, j], e_est[k, j] = h.states[0], h.v_body[0], h.errors[0]

        # 4. plants (identical agents: one batched call), process noise, EKF predictions
        us[k] = [injectors[i].actuate(k, u[i]) for i in range(n)]           # actuator faults
        if u_cmd is not None:
            u_cmd[k] = u
        x = plant_step(x, us[k], dt, params, substeps)
        if sc.noise is not None:
            x = np.array([sc.noise.disturb(x[i], dt, streams[i]) for i in range(n)])
        xs[k + 1] = x
        if ekfs:
            for i in range(n):
                ekfs[i].predict(u[i])
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()

    x_fb = sense(n_steps, x)
    instantaneous_reference(n_steps, x_fb)

    # true formation quantities
    leader_true = xs[:, 0]
    e_true = np.stack([formation_error(leader_true, xs[:, j + 1], offsets[j], yaw_offsets[j]) for j in range(n_f)],
                      axis=1)
    lam = np.stack([relative_position(leader_true, xs[:, j + 1]) for j in range(n_f)], axis=1)
    pos = xs[..., [State.X, State.Y, State.Z]]
    distances = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=-1)
    if ekfs:
        for i, a in enumerate(agents):
            counters[a.name].update(ekfs[i].counters)
    if len(sc.faults):                                              # every agent reports all fault counters
        for i, a in enumerate(agents):
            counters[a.name].update(injectors[i].counters)
    if leader_nmpc is not None:
        counters[agents[0].name].update(leader_nmpc.nmpc.counters)
    for j, ctrl in enumerate(follower_ctrl):
        if not isinstance(ctrl, FollowerPD):
            counters[agents[j + 1].name].update(ctrl.counters)

    result = FormationResult(
        t=t, x=xs, u=us, x_ref=x_ref, v_ref=v_ref, formation_error=e_true, relative_position=lam,
        distances=distances, solve_time=solve_time, solve_iterations=solve_iter, solve_cost=solve_cost,
        solve_success=solve_ok, x_hat=x_hat, P_diag=P_diag, z=zs,
        formation_error_est=e_est if ekfs else None, predictions=preds, reference_horizons=ref_h,
        u_command=u_cmd, counters=counters, meta=sc.describe(),
        fault_flags={kind: np.stack([inj.flags.get(kind, np.zeros(n_steps + 1, dtype=bool)) for inj in injectors],
                                    axis=1)
                     for kind in sorted({kind for inj in injectors for kind in inj.flags})})
    result.wall_time_s = time.perf_counter() - wall0
    return result


def desired_positions(result: FormationResult) -> np.ndarray:
    """(K+1, n_f, 2) desired follower positions (5.64) around the TRUE leader [m] (for plots of the 'V')."""
    lam_d = np.asarray(result.meta["offsets"], float)
    return np.stack([desired_position(result.x[:, 0], lam_d[j]) for j in range(lam_d.shape[0])], axis=1)
