"""Deterministic fault injection for the closed loops of :mod:`quadlib.simulation.closed_loop` and
:mod:`quadlib.simulation.formation`.

A fault is a frozen, validated dataclass deriving from :class:`Fault`, with a start time and a duration in
seconds, and (in a formation run) the name of the agent it hits.  Its class owns everything about it: where it
acts (``acts_on``), the per-sample flags it raises (``kinds``), the counters it reports (``counters``) and its
effect (:meth:`Fault.inject`).  Adding a fault is writing one such class; it registers itself.

A :class:`FaultSchedule` is a tuple of faults; the simulation engines turn it into one :class:`FaultInjector` per
agent, which applies the faults inside the loop, raises per-sample boolean flags (for plots) and counts what
actually happened (for the run summary).  No randomness is involved: the same schedule on the same run gives
the same faults, and the injected noise streams are not touched (a faulty run and its fault-free twin draw
identical noise).

Faults (``start``/``time``/``duration`` in [s], on the sample grid ``t_k = k dt``)

* :class:`MeasurementDropout` -- the GPS (x, y, z) and/or AHRS (phi, theta, psi) components of the measurement
  are missing (NaN) over the interval; the EKF fuses the remaining finite components (partial update) or,
  if nothing is left, skips the update.  Counted per sample and channel: ``fault_gps_dropout_samples``,
  ``fault_ahrs_dropout_samples``.
* :class:`SensorSpike` -- ``magnitude`` [m or rad] is added to one measurement component for ``samples``
  consecutive samples (``fault_spikes_injected``, one per corrupted value); the EKF's innovation gate is
  expected to reject the measurement (``ekf_rejected_gate``).
* :class:`StuckActuator` -- one input channel is frozen at ``value`` (default: the value the controller
  commanded at the fault's first step) (``fault_stuck_actuator_steps``).  Applied before any thrust loss.
* :class:`ThrustLoss` -- the plant receives ``(1 - fraction)`` of the commanded collective thrust
  (``fault_thrust_loss_steps``); overlapping losses multiply.
* :class:`PredictionLoss` -- the leader's NMPC prediction P_{L,X}(k) does not reach the follower(s); an NMPC
  follower in ``'prediction'`` mode falls back to the naive reference (the leader's current state held
  constant, :func:`quadlib.formation.references.naive_leader_prediction`) for those steps
  (``fault_prediction_loss_steps``, counted per follower).  Formation runs only.

Timing convention: a fault with start ``s`` and duration ``d`` is active at every sample ``t_k`` with
``s <= t_k < s + d`` (``duration=None``: until the end of the run), evaluated in whole samples with a
tolerance of 1e-6 dt, so a 1 s dropout at dt = 0.01 s covers exactly 100 samples.  Measurement faults act on
the measurement samples k = 0..K (K+1 of them), actuator and prediction faults on the control steps
k = 0..K-1.  The controllers and the EKF are NOT told about a fault: the EKF predicts with the commanded
input, as an unaware on-board filter would.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Callable, ClassVar, Iterable, Sequence

import numpy as np

from quadlib.core.validate import finite_scalar, non_negative, positive, positive_int
from quadlib.vehicle.model import INPUT_NAMES, INPUT_UNITS, MEASURED_STATES, N_INPUTS, STATE_NAMES

#: Measurement channels of (3.29) and the components of z = [x y z phi theta psi] they carry.
MEASUREMENT_CHANNELS = {"gps": (0, 1, 2), "ahrs": (3, 4, 5)}
#: Names of the measurement components, in the order of (3.29).
MEASUREMENT_COMPONENTS = tuple(STATE_NAMES[s] for s in MEASURED_STATES)
#: Where a fault acts, in the order of a control period: the measurement z_k before the estimator fuses it,
#: the input between the controller's command and the plant, the leader's prediction on its way to a follower.
STAGES = ("measurement", "input", "prediction")
_TOL = 1e-6   # tolerance, in samples, of the time -> sample-index conversion

#: An effect: ``effect(k, value, counters) -> value`` at sample / step ``k`` (it may count into ``counters``).
Effect = Callable[[int, Any, dict], Any]


def sample_index(time_s: float, dt: float) -> int:
    """Index of the first sample ``t_k = k dt`` at or after ``time_s`` [s] (tolerance 1e-6 samples)."""
    return int(math.ceil(time_s / dt - _TOL))


def _agent(cls: str, value: Any) -> str | None:
    if value is not None and (not isinstance(value, str) or not value):
        raise ValueError(f"{cls}.agent must be None or a non-empty agent name, got {value!r}")
    return value


def _optional_duration(cls: str, value: Any) -> float | None:
    return None if value is None else positive(f"{cls}.duration", value)


class Fault:
    """Base class of every fault.  A subclass is a frozen dataclass with a field ``agent`` and declares:

    * ``acts_on`` : one of :data:`STAGES`;
    * ``kinds`` : names of the per-sample flags it raises (keys of a result's ``fault_flags``);
    * ``counters`` : names of the counters it reports (every run with a fault schedule reports all of them);
    * ``start`` / ``duration`` fields (or :meth:`window`), and :meth:`inject`, its effect.

    It may override :meth:`flags` (default: its one kind over its window) and :meth:`check_limits`.  Defining
    the class registers it.  Within a stage the effects of the fault classes apply in the order the classes are
    defined (a dropout before a spike, a stuck actuator before a thrust loss).
    """

    acts_on: ClassVar[str]
    kinds: ClassVar[tuple[str, ...]]
    counters: ClassVar[tuple[str, ...]]
    _registry: ClassVar[list[type]] = []

    start: float
    duration: float | None
    agent: str | None

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        if getattr(cls, "acts_on", None) not in STAGES:
            raise TypeError(f"{cls.__name__}.acts_on must be one of {STAGES}, got {getattr(cls, 'acts_on', None)!r}")
        Fault._registry.append(cls)

    @staticmethod
    def registered() -> tuple[type, ...]:
        """Every fault class defined so far, in definition order."""
        return tuple(Fault._registry)

    def window(self, dt: float) -> tuple[int, int | None]:
        """(first active sample, first sample after the fault or ``None`` if permanent) at period ``dt`` [s]."""
        k0 = sample_index(self.start, dt)
        return k0, (None if self.duration is None else sample_index(self.start + self.duration, dt))

    def mask(self, dt: float, n_samples: int) -> np.ndarray:
        """Boolean (n_samples,) array: the fault is active at sample k."""
        k0, k1 = self.window(dt)
        m = np.zeros(n_samples, dtype=bool)
        m[min(k0, n_samples):n_samples if k1 is None else min(k1, n_samples)] = True
        return m

    def flags(self, dt: float, n_samples: int) -> dict[str, np.ndarray]:
        """Per kind, the boolean (n_samples,) array of the samples where this fault is active."""
        return {self.kinds[0]: self.mask(dt, n_samples)}

    def check_limits(self, limits) -> None:
        """Raise ``ValueError`` if the fault asks the agent's actuators (``InputLimits``) for the impossible."""

    @classmethod
    def inject(cls, faults: tuple, dt: float, n_samples: int) -> Effect:
        """The effect of ``faults`` (all of this class, all on one agent) on a run of ``n_samples`` samples."""
        raise NotImplementedError


@dataclass(frozen=True)
class MeasurementDropout(Fault):
    """Sensor channel(s) missing (NaN) from ``start`` for ``duration``.

    Attributes
    ----------
    start : time of the first missing sample [s], >= 0
    duration : length of the outage [s], > 0 (default 1 s: the GPS is missing for one second)
    channels : subset of ``('gps', 'ahrs')``: GPS position (x, y, z) and/or AHRS attitude (phi, theta, psi)
    agent : name of the agent whose sensors fail (formation runs); ``None`` in a single-agent run
    """

    acts_on: ClassVar[str] = "measurement"
    kinds: ClassVar[tuple] = tuple(f"{c}_dropout" for c in MEASUREMENT_CHANNELS)
    counters: ClassVar[tuple] = tuple(f"fault_{c}_dropout_samples" for c in MEASUREMENT_CHANNELS)

    start: float
    duration: float = 1.0
    channels: tuple = ("gps",)
    agent: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "start", non_negative("MeasurementDropout.start", self.start))
        object.__setattr__(self, "duration", positive("MeasurementDropout.duration", self.duration))
        channels = (self.channels,) if isinstance(self.channels, str) else tuple(self.channels)
        if not channels:
            raise ValueError(f"MeasurementDropout.channels must name at least one of {tuple(MEASUREMENT_CHANNELS)}, "
                             f"got {self.channels!r}")
        for c in channels:
            if c not in MEASUREMENT_CHANNELS:
                raise ValueError(f"MeasurementDropout.channels must be drawn from {tuple(MEASUREMENT_CHANNELS)}, "
                                 f"got {c!r}")
        if len(set(channels)) != len(channels):
            raise ValueError(f"MeasurementDropout.channels has duplicates: {channels!r}")
        object.__setattr__(self, "channels", channels)
        object.__setattr__(self, "agent", _agent("MeasurementDropout", self.agent))

    def flags(self, dt: float, n_samples: int) -> dict[str, np.ndarray]:
        m = self.mask(dt, n_samples)
        return {f"{c}_dropout": m for c in self.channels}

    @classmethod
    def inject(cls, faults: tuple, dt: float, n_samples: int) -> Effect:
        dropped = {c: np.zeros(n_samples, dtype=bool) for c in MEASUREMENT_CHANNELS}
        for f in faults:
            for c, m in f.flags(dt, n_samples).items():
                dropped[c.removesuffix("_dropout")] |= m

        def effect(k: int, z: np.ndarray, counters: dict) -> np.ndarray:
            for channel, rows in MEASUREMENT_CHANNELS.items():
                if dropped[channel][k]:
                    z[list(rows)] = np.nan
                    counters[f"fault_{channel}_dropout_samples"] += 1
            return z
        return effect


@dataclass(frozen=True)
class SensorSpike(Fault):
    """An absurd value on one measurement component: ``z[component] += magnitude`` for ``samples`` samples.

    Attributes
    ----------
    time : time of the (first) corrupted sample [s], >= 0
    component : measurement component, one of ``MEASUREMENT_COMPONENTS`` (``'x' 'y' 'z' 'phi' 'theta' 'psi'``)
    magnitude : value added [m for x, y, z; rad for the angles], finite and nonzero (default +100 m)
    samples : number of consecutive corrupted samples (>= 1)
    agent : name of the agent whose sensor misbehaves (formation runs); ``None`` in a single-agent run
    """

    acts_on: ClassVar[str] = "measurement"
    kinds: ClassVar[tuple] = ("spike",)
    counters: ClassVar[tuple] = ("fault_spikes_injected",)

    time: float
    component: str = "x"
    magnitude: float = 100.0
    samples: int = 1
    agent: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "time", non_negative("SensorSpike.time", self.time))
        if self.component not in MEASUREMENT_COMPONENTS:
            raise ValueError(f"SensorSpike.component must be one of {MEASUREMENT_COMPONENTS}, got {self.component!r}")
        magnitude = finite_scalar("SensorSpike.magnitude", self.magnitude)
        if magnitude == 0.0:
            raise ValueError(f"SensorSpike.magnitude must be nonzero, got {self.magnitude!r}")
        object.__setattr__(self, "magnitude", magnitude)
        object.__setattr__(self, "samples", positive_int("SensorSpike.samples", self.samples))
        object.__setattr__(self, "agent", _agent("SensorSpike", self.agent))

    @property
    def start(self) -> float:
        return self.time

    def window(self, dt: float) -> tuple[int, int]:
        k0 = sample_index(self.time, dt)
        return k0, k0 + self.samples

    @classmethod
    def inject(cls, faults: tuple, dt: float, n_samples: int) -> Effect:
        spikes = np.zeros((n_samples, len(MEASUREMENT_COMPONENTS)))
        for f in faults:
            spikes[f.mask(dt, n_samples), MEASUREMENT_COMPONENTS.index(f.component)] += f.magnitude

        def effect(k: int, z: np.ndarray, counters: dict) -> np.ndarray:
            spike = spikes[k]
            hit = (spike != 0.0) & np.isfinite(z)          # a missing component is not corrupted
            z[hit] += spike[hit]
            counters["fault_spikes_injected"] += int(hit.sum())
            return z
        return effect


@dataclass(frozen=True)
class StuckActuator(Fault):
    """One input channel frozen at a constant value.

    Attributes
    ----------
    start : time the actuator sticks [s], >= 0
    input_index : the input, an index 0..3 or a name of ``INPUT_NAMES`` (``'T' 'M_phi' 'M_theta' 'M_psi'``);
        stored as the index
    value : the frozen value [N or N m], within the agent's input limits (checked when the run is set up);
        ``None`` -> the value the controller commanded at the first faulty step
    duration : length [s], > 0, or ``None`` for a permanent fault
    agent : name of the agent hit (formation runs); ``None`` in a single-agent run
    """

    acts_on: ClassVar[str] = "input"
    kinds: ClassVar[tuple] = ("stuck_actuator",)
    counters: ClassVar[tuple] = ("fault_stuck_actuator_steps",)

    start: float
    input_index: Any = 0
    value: float | None = None
    duration: float | None = None
    agent: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "start", non_negative("StuckActuator.start", self.start))
        idx = self.input_index
        if isinstance(idx, str):
            if idx not in INPUT_NAMES:
                raise ValueError(f"StuckActuator.input_index must be one of {INPUT_NAMES} or 0..{N_INPUTS - 1}, "
                                 f"got {idx!r}")
            idx = INPUT_NAMES.index(idx)
        elif isinstance(idx, bool) or not isinstance(idx, (int, np.integer)) or not 0 <= int(idx) < N_INPUTS:
            raise ValueError(f"StuckActuator.input_index must be one of {INPUT_NAMES} or 0..{N_INPUTS - 1}, "
                             f"got {idx!r}")
        object.__setattr__(self, "input_index", int(idx))
        if self.value is not None:
            object.__setattr__(self, "value", finite_scalar("StuckActuator.value", self.value))
        object.__setattr__(self, "duration", _optional_duration("StuckActuator", self.duration))
        object.__setattr__(self, "agent", _agent("StuckActuator", self.agent))

    def check_limits(self, limits) -> None:
        """A frozen value outside the actuator's range [u_min, u_max] of ``limits`` cannot be produced."""
        if self.value is None:
            return
        i = self.input_index
        lo, hi = float(limits.u_min[i]), float(limits.u_max[i])
        if not lo <= self.value <= hi:
            who = "" if self.agent is None else f" (agent {self.agent!r})"
            raise ValueError(f"StuckActuator.value must lie within the actuator's limits [{lo}, {hi}] "
                             f"{INPUT_UNITS[i]} of input {INPUT_NAMES[i]!r}{who}, got {self.value!r}")

    @classmethod
    def inject(cls, faults: tuple, dt: float, n_samples: int) -> Effect:
        stuck = [(f.mask(dt, n_samples), f.input_index, f.value) for f in faults]
        latched: dict[int, Any] = {}

        def effect(k: int, u: np.ndarray, counters: dict) -> np.ndarray:
            for j, (mask, idx, value) in enumerate(stuck):
                if mask[k]:
                    if value is None:
                        value = latched.setdefault(j, np.array(u[..., idx]))
                    u[..., idx] = value
                    counters["fault_stuck_actuator_steps"] += 1
            return u
        return effect


@dataclass(frozen=True)
class ThrustLoss(Fault):
    """The plant receives ``(1 - fraction) T`` instead of the commanded collective thrust T.

    Attributes
    ----------
    start : time the loss begins [s], >= 0
    duration : length [s], > 0, or ``None`` for a permanent loss
    fraction : lost fraction of the thrust, in [0, 1] (default 0.3: 30 % loss)
    agent : name of the agent hit (formation runs); ``None`` in a single-agent run
    """

    acts_on: ClassVar[str] = "input"
    kinds: ClassVar[tuple] = ("thrust_loss",)
    counters: ClassVar[tuple] = ("fault_thrust_loss_steps",)

    start: float
    duration: float | None = None
    fraction: float = 0.3
    agent: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "start", non_negative("ThrustLoss.start", self.start))
        object.__setattr__(self, "duration", _optional_duration("ThrustLoss", self.duration))
        fraction = finite_scalar("ThrustLoss.fraction", self.fraction)
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"ThrustLoss.fraction must be in [0, 1], got {self.fraction!r}")
        object.__setattr__(self, "fraction", fraction)
        object.__setattr__(self, "agent", _agent("ThrustLoss", self.agent))

    @classmethod
    def inject(cls, faults: tuple, dt: float, n_samples: int) -> Effect:
        active = np.zeros(n_samples, dtype=bool)
        factor = np.ones(n_samples)
        for f in faults:
            m = f.mask(dt, n_samples)
            active |= m
            factor[m] *= 1.0 - f.fraction

        def effect(k: int, u: np.ndarray, counters: dict) -> np.ndarray:
            if active[k]:
                u[..., 0] *= factor[k]
                counters["fault_thrust_loss_steps"] += 1
            return u
        return effect


@dataclass(frozen=True)
class PredictionLoss(Fault):
    """The leader's NMPC prediction P_{L,X}(k) is not received; NMPC followers use the naive reference instead.

    Attributes
    ----------
    start : time of the first lost broadcast [s], >= 0
    duration : length [s], > 0
    agent : the follower whose link fails, or ``None``: the leader stops broadcasting, every follower that
        uses the prediction is affected
    """

    acts_on: ClassVar[str] = "prediction"
    kinds: ClassVar[tuple] = ("prediction_loss",)
    counters: ClassVar[tuple] = ("fault_prediction_loss_steps",)

    start: float
    duration: float
    agent: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "start", non_negative("PredictionLoss.start", self.start))
        object.__setattr__(self, "duration", positive("PredictionLoss.duration", self.duration))
        object.__setattr__(self, "agent", _agent("PredictionLoss", self.agent))

    @classmethod
    def inject(cls, faults: tuple, dt: float, n_samples: int) -> Effect:
        lost = np.zeros(n_samples, dtype=bool)
        for f in faults:
            lost |= f.mask(dt, n_samples)

        def effect(k: int, prediction, counters: dict):
            if lost[k]:
                counters["fault_prediction_loss_steps"] += 1
                return None
            return prediction
        return effect


#: The fault classes of this module (a class defined elsewhere registers itself too: :meth:`Fault.registered`).
FAULT_TYPES = Fault.registered()
#: Fault kinds: keys of the per-sample flags ``fault_flags`` of a result.
FAULT_KINDS = tuple(kind for cls in FAULT_TYPES for kind in cls.kinds)
#: Counter names the summary of every run with a (non-empty) fault schedule reports, per agent (zero when
#: nothing happened); runs without faults leave them out (their summaries are unchanged).
FAULT_COUNTERS = tuple(name for cls in FAULT_TYPES for name in cls.counters)


def fault_description(fault) -> dict:
    """JSON-able description ``{'kind': class name, field: value, ...}`` of one fault."""
    out = {"kind": type(fault).__name__}
    for f in fields(fault):
        v = getattr(fault, f.name)
        out[f.name] = list(v) if isinstance(v, tuple) else v
    return out


@dataclass(frozen=True)
class FaultSchedule:
    """An ordered, validated tuple of faults for one run.

    ``FaultSchedule.coerce`` accepts ``None``, one fault, an iterable of faults or a schedule.  Agent names and
    the compatibility of each fault with the run are checked by :meth:`check` (called by the engines).
    """

    faults: tuple = ()

    def __post_init__(self) -> None:
        faults = tuple(self.faults)
        for f in faults:
            if not isinstance(f, Fault):
                raise ValueError(f"FaultSchedule.faults must hold faults of types "
                                 f"{[t.__name__ for t in Fault.registered()]}, got {type(f).__name__}")
        object.__setattr__(self, "faults", faults)

    @classmethod
    def coerce(cls, value) -> "FaultSchedule":
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if isinstance(value, Fault):
            return cls((value,))
        if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
            raise ValueError(f"faults must be None, a fault, an iterable of faults or a FaultSchedule, got {value!r}")
        return cls(tuple(value))

    def __len__(self) -> int:
        return len(self.faults)

    def __iter__(self):
        return iter(self.faults)

    @property
    def has_actuator_faults(self) -> bool:
        return any(f.acts_on == "input" for f in self.faults)

    def check(self, t_final: float, dt: float, agents: Sequence[str] | None = None,
              prediction_followers: Sequence[str] = (), followers: Sequence[str] = (),
              estimator: bool = False, limits=None) -> None:
        """Raise ``ValueError`` if a fault cannot act on the run.

        ``agents`` : names of the formation's agents, or ``None`` for a single-agent run (faults must then have
        ``agent=None`` and prediction faults are not allowed); ``followers`` : the followers' names;
        ``prediction_followers`` : followers that use the leader's prediction (NMPC, ``'prediction'`` mode);
        ``estimator`` : the measurements are fused by an EKF (needed by measurement faults);
        ``limits`` : the agents' ``InputLimits`` (fault values the actuators cannot produce are rejected).
        """
        n_samples = int(round(t_final / dt)) + 1
        for f in self.faults:
            cls = type(f).__name__
            k0, _ = f.window(dt)
            if k0 >= n_samples:
                raise ValueError(f"{cls} starts at t={f.start} s, after the end of the run (t_final={t_final} s)")
            if f.acts_on == "measurement" and not estimator:
                raise ValueError(f"{cls} corrupts measurements, but the run has no estimator fusing them "
                                 f"(use an EKF and a noise model, e.g. NoiseModel.noiseless())")
            if limits is not None:
                f.check_limits(limits)
            if agents is None:
                if f.acts_on == "prediction":
                    raise ValueError(f"{cls} needs a formation run (a leader broadcasting its NMPC "
                                     "prediction); a single-agent run has none")
                if f.agent is not None:
                    raise ValueError(f"{cls}.agent must be None in a single-agent run, got {f.agent!r}")
                continue
            if f.acts_on == "prediction":
                if not prediction_followers:
                    raise ValueError(f"{cls} has no effect: no follower uses the leader's prediction "
                                     "(it needs NMPC followers, an NMPC leader and follower_reference='prediction')")
                if f.agent is not None and f.agent not in prediction_followers:
                    allowed = [None] + list(prediction_followers)
                    why = ("it does not use the leader's prediction" if f.agent in followers
                           else "it is not a follower")
                    raise ValueError(f"{cls}.agent must be one of {allowed}, got {f.agent!r} ({why})")
            elif f.agent not in agents:
                raise ValueError(f"{cls}.agent must be one of {list(agents)}, got {f.agent!r}")

    def injector(self, dt: float, n_steps: int, agent: str | None = None,
                 prediction_follower: bool = False) -> "FaultInjector":
        """The :class:`FaultInjector` of ``agent`` (``None``: single-agent run) for ``n_steps`` periods of ``dt``.

        ``prediction_follower``: the agent is a follower using the leader's prediction (receives prediction
        faults with ``agent=None``).
        """
        mine = []
        for f in self.faults:
            if f.acts_on == "prediction":
                if prediction_follower and f.agent in (None, agent):
                    mine.append(f)
            elif f.agent == agent:
                mine.append(f)
        return FaultInjector(tuple(mine), dt, n_steps)

    def describe(self) -> list[dict]:
        """JSON-able description of the schedule (stored in run metadata)."""
        return [fault_description(f) for f in self.faults]


class FaultInjector:
    """Applies one agent's faults inside a closed loop (built by :meth:`FaultSchedule.injector`).

    Attributes
    ----------
    flags : per fault kind present, a boolean (K+1,) array on the sample grid: the fault is active at t_k
    counters : the counters of every registered fault class, counting what was actually done (module docstring)
    """

    def __init__(self, faults: tuple, dt: float, n_steps: int) -> None:
        self.faults = faults
        n = n_steps + 1
        self.n_steps = n_steps
        self.counters = {name: 0 for cls in Fault.registered() for name in cls.counters}
        self.flags: dict[str, np.ndarray] = {}
        for f in faults:
            for kind, mask in f.flags(dt, n).items():
                self.flags[kind] = self.flags.get(kind, np.zeros(n, dtype=bool)) | mask
        self._effects: dict[str, list[Effect]] = {stage: [] for stage in STAGES}
        for cls in Fault.registered():
            mine = tuple(f for f in faults if type(f) is cls)
            if mine:
                self._effects[cls.acts_on].append(cls.inject(mine, dt, n))

    @property
    def has_input_faults(self) -> bool:
        return bool(self._effects["input"])

    def measure(self, k: int, z: np.ndarray) -> np.ndarray:
        """Measurement sample ``k`` (6,) as the faulty sensors report it (a new array; NaN = missing)."""
        return self._apply("measurement", k, z)

    def actuate(self, k: int, u: np.ndarray) -> np.ndarray:
        """The input the plant receives at control step ``k`` for the command ``u`` (..., 4) (a new array)."""
        return self._apply("input", k, u)

    def receive(self, k: int, prediction: np.ndarray | None) -> np.ndarray | None:
        """The leader's prediction as it reaches this follower at control step ``k`` (``None``: lost, counted)."""
        for effect in self._effects["prediction"]:
            prediction = effect(k, prediction, self.counters)
        return prediction

    def _apply(self, stage: str, k: int, value: np.ndarray) -> np.ndarray:
        effects = self._effects[stage]
        if not effects:
            return value
        value = np.array(value, dtype=float)
        for effect in effects:
            value = effect(k, value, self.counters)
        return value


def fault_intervals(t, flags) -> list[tuple[float, float]]:
    """Contiguous intervals [t_start, t_end) [s] where the boolean per-sample ``flags`` are set.

    A flag at sample k covers [t_k, t_{k+1}); a run of flags reaching the last sample ends at ``t[-1]``.
    """
    t = np.asarray(t, dtype=float).reshape(-1)
    flags = np.asarray(flags, dtype=bool)
    if flags.ndim != 1 or flags.shape[0] != t.shape[0]:
        raise ValueError(f"flags must be a 1-D array of the length of t ({t.shape[0]}), got shape {flags.shape}")
    edges = np.diff(np.r_[0, flags.astype(np.int8), 0])
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [(float(t[a]), float(t[min(b, t.size - 1)])) for a, b in zip(starts, ends)]
