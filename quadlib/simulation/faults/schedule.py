"""A run's faults (:class:`FaultSchedule`) and one agent's injector (:class:`FaultInjector`)."""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Iterable, Sequence

import numpy as np

from quadlib.simulation.faults.base import STAGES, Effect, Fault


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
                 prediction_follower: bool = False, rng: np.random.Generator | None = None) -> "FaultInjector":
        """The :class:`FaultInjector` of ``agent`` (``None``: single-agent run) for ``n_steps`` periods of ``dt``.

        ``prediction_follower``: the agent is a follower using the leader's prediction (receives prediction
        faults with ``agent=None``); ``rng``: the agent's generator (needed by random faults, e.g. LinkLoss).
        """
        mine = []
        for f in self.faults:
            if f.acts_on == "prediction":
                if prediction_follower and f.agent in (None, agent):
                    mine.append(f)
            elif f.agent == agent:
                mine.append(f)
        return FaultInjector(tuple(mine), dt, n_steps, rng)

    def describe(self) -> list[dict]:
        """JSON-able description of the schedule (stored in run metadata)."""
        return [fault_description(f) for f in self.faults]


class FaultInjector:
    """Applies one agent's faults inside a closed loop (built by :meth:`FaultSchedule.injector`).

    Attributes
    ----------
    flags : per fault kind present, a boolean (K+1,) array on the sample grid: the fault is active at t_k
    counters : the counters of every registered fault class, counting what was actually done (module docstring)

    ``rng`` : the agent's generator; random fault classes draw from ONE child stream spawned from it (only if the
    agent has such a fault), so the agent's own noise draws are unchanged.
    """

    def __init__(self, faults: tuple, dt: float, n_steps: int, rng: np.random.Generator | None = None) -> None:
        self.faults = faults
        n = n_steps + 1
        self.n_steps = n_steps
        self.counters = {name: 0 for cls in Fault.registered() for name in cls.counters}
        self.flags: dict[str, np.ndarray] = {}
        for f in faults:
            for kind, mask in f.flags(dt, n).items():
                self.flags[kind] = self.flags.get(kind, np.zeros(n, dtype=bool)) | mask
        self._effects: dict[str, list[Effect]] = {stage: [] for stage in STAGES}
        fault_rng = None
        if any(type(f).random for f in faults):
            if not isinstance(rng, np.random.Generator):
                raise ValueError(f"rng must be a numpy.random.Generator for the random faults "
                                 f"{sorted({type(f).__name__ for f in faults if type(f).random})}, got {rng!r}")
            fault_rng = rng.spawn(1)[0]
        for cls in Fault.registered():
            mine = tuple(f for f in faults if type(f) is cls)
            if mine:
                effect = cls.inject(mine, dt, n, fault_rng) if cls.random else cls.inject(mine, dt, n)
                self._effects[cls.acts_on].append(effect)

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
