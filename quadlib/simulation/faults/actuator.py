"""Faults between the controller's command and the plant: a stuck actuator, a loss of thrust (in this order)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from quadlib.core.validate import finite_scalar, non_negative
from quadlib.simulation.faults.base import Effect, Fault, _agent, _optional_duration
from quadlib.vehicle.model import INPUT_NAMES, INPUT_UNITS, N_INPUTS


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
