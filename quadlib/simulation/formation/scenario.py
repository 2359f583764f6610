"""What a formation run is: the agents (:class:`AgentSpec`) and the run (:class:`FormationScenario`), validated
before anything is simulated.  The engine is :mod:`quadlib.simulation.formation.engine`."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, is_dataclass
from typing import Any

import numpy as np

from quadlib.control.pd import PDGains
from quadlib.core.validate import finite_array, non_negative, positive
from quadlib.formation.follower_pd import FollowerPDGains
from quadlib.formation.geometry import FormationGeometry
from quadlib.formation.shapes import check_separation
from quadlib.simulation.formation.election import LeaderElection
from quadlib.simulation.disturbance import PlantMismatch, Wind
from quadlib.simulation.faults import FaultSchedule
from quadlib.vehicle.model import N_STATES, State, plant_substeps
from quadlib.vehicle.params import InputLimits, QuadParams
from quadlib.vehicle.reference import chapter5_leader_reference

#: Controller types an agent can use.
CONTROLLERS = ("pd", "nmpc")
#: How an NMPC follower's reference horizon is built (section 5.2.3.6).
REFERENCE_MODES = ("prediction", "naive")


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
    limits : input saturations (Tables 4.3 / 5.1); also the actuators' range, which fault values must lie in
    reference : the leader's reference (``states(t)``); ``None`` -> section 5.3 helix with psi = 0
    seed : seed of the run's single ``numpy.random.Generator``
    record_horizons : keep every NMPC agent's predicted states and reference horizon at every step
    faults : :class:`quadlib.simulation.faults.FaultSchedule` (or an iterable of faults) naming the agents they hit;
        measurement faults need ``estimator=True``; a ``PredictionLoss`` needs NMPC followers in
        ``'prediction'`` mode
    wind : :class:`quadlib.simulation.disturbance.Wind` acting on every agent's plant (``None``: calm air)
    mismatch : :class:`quadlib.simulation.disturbance.PlantMismatch` of every agent's plant; the controllers and
        EKFs keep the nominal ``params`` (``None``: the plant is the nominal model)
    election : :class:`quadlib.simulation.formation.election.LeaderElection`: detect a lost leader and elect a
        follower in its place (``None``: the thesis's fixed leader)

    Collision avoidance between agents is a setting of the followers' NMPC (``follower_nmpc.avoidance``,
    :class:`quadlib.control.nmpc.NeighbourAvoidance`); every desired shape (of a schedule: every phase's shape)
    must then keep its ``min_distance`` itself.  A schedule's transitions may pass closer (down to the
    schedule's own ``min_separation``): keeping the distance there is the avoidance's job.
    pd_derivative : where the D terms of the PD agents act (leader :class:`quadlib.control.pd.CascadePD`, followers
        :class:`quadlib.formation.follower_pd.FollowerPD`): ``'error'`` (as printed) or ``'measurement'``
        (the ``as_run`` profile)
    plant_integrator : every agent's plant, ``'rk4'`` sub-steps or one ``'euler'`` step (4.49) per period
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
    wind: Any = None
    mismatch: Any = None
    election: Any = None
    pd_derivative: str = "error"
    plant_integrator: str = "rk4"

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
        from quadlib.control.pd import PD_DERIVATIVES
        from quadlib.vehicle.model import PLANT_INTEGRATORS
        for name, allowed in (("pd_derivative", PD_DERIVATIVES), ("plant_integrator", PLANT_INTEGRATORS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"FormationScenario.{name} must be one of {allowed}, got {getattr(self, name)!r}")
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
        if not isinstance(self.limits, InputLimits):
            raise ValueError(f"FormationScenario.limits must be an InputLimits, got {type(self.limits).__name__}")
        if self.wind is not None and not isinstance(self.wind, Wind):
            raise ValueError(f"FormationScenario.wind must be None or a Wind, got {type(self.wind).__name__}")
        if self.mismatch is not None and not isinstance(self.mismatch, PlantMismatch):
            raise ValueError(f"FormationScenario.mismatch must be None or a PlantMismatch, "
                             f"got {type(self.mismatch).__name__}")
        if self.election is not None and not isinstance(self.election, LeaderElection):
            raise ValueError(f"FormationScenario.election must be None or a LeaderElection, "
                             f"got {type(self.election).__name__}")
        self._check_avoidance(nmpc_followers)
        object.__setattr__(self, "faults", FaultSchedule.coerce(self.faults))
        self.faults.check(t_final, dt, agents=names, prediction_followers=self.prediction_followers,
                          followers=[a.name for a in followers], estimator=bool(self.estimator), limits=self.limits)

    def _check_avoidance(self, nmpc_followers: list) -> None:
        """Neighbour avoidance needs NMPC followers and a desired formation that keeps its minimum distance."""
        avoid = None if self.follower_nmpc is None else self.follower_nmpc.avoidance
        if avoid is None:
            return
        if len(nmpc_followers) != len(self.followers):
            raise ValueError(f"FormationScenario.follower_nmpc.avoidance needs every follower on NMPC, but "
                             f"{[a.name for a in self.followers if a.controller != 'nmpc']} are not")
        geo, d_min = self.geometry, avoid.min_distance
        where = f"FormationScenario.follower_nmpc.avoidance.min_distance = {d_min:g} m is violated by the desired " \
                f"shape itself: "
        if geo.schedule is None:
            check_separation("offsets", geo.offsets_array, d_min, where=where + "FormationGeometry.")
            return
        for k, phase in enumerate(geo.schedule.phases):      # the shapes; transitions may pass closer (avoided)
            check_separation("offsets", geo.schedule.phase_offsets[k], d_min,
                             where=where + f"ShapeSchedule.phases[{k}] shape {phase.shape.name!r}: ")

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
    def plant_params(self) -> QuadParams:
        """The parameters of every agent's PLANT: ``params`` with the ``mismatch`` applied."""
        return self.params if self.mismatch is None else self.mismatch.apply(self.params)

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
            "substeps": plant_substeps(self.dt, self.plant_integrator),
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
        if self.wind is not None:                  # calm, nominal descriptions are unchanged
            out["wind"] = settings(self.wind)
        if self.mismatch is not None:
            out["mismatch"] = settings(self.mismatch)
        if self.geometry.schedule is not None:
            out["schedule"] = [{"start": ph.start, "shape": ph.shape.name, "transition": ph.transition}
                               for ph in self.geometry.schedule.phases]
        if self.election is not None:
            out["election"] = settings(self.election)
        if self.pd_derivative != "error":          # descriptions of the as-written runs are unchanged
            out["pd_derivative"] = self.pd_derivative
        if self.plant_integrator != "rk4":
            out["plant_integrator"] = self.plant_integrator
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
