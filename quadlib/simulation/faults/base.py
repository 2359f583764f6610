"""The base class of every fault (:class:`Fault`) and the sample-grid conventions (:mod:`quadlib.simulation.faults`)."""
from __future__ import annotations

import math
from typing import Any, Callable, ClassVar

import numpy as np

from quadlib.core.validate import positive
from quadlib.vehicle.model import MEASURED_STATES, STATE_NAMES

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

    A class with ``random = True`` draws its events from a generator: its :meth:`inject` takes a fourth argument,
    a ``numpy.random.Generator`` (a child stream of the agent's, spawned by the injector).

    It may override :meth:`flags` (default: its one kind over its window) and :meth:`check_limits`.  Defining
    the class registers it.  Within a stage the effects of the fault classes apply in the order the classes are
    defined (a dropout before a spike, a stuck actuator before a thrust loss).
    """

    acts_on: ClassVar[str]
    kinds: ClassVar[tuple[str, ...]]
    counters: ClassVar[tuple[str, ...]]
    random: ClassVar[bool] = False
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


def any_fault_active(fault_flags: dict[str, np.ndarray], shape: tuple) -> np.ndarray:
    """Boolean array of ``shape``: some fault of the per-kind ``fault_flags`` (arrays of ``shape``) is active."""
    active = np.zeros(shape, dtype=bool)
    for flags in fault_flags.values():
        active |= flags
    return active
