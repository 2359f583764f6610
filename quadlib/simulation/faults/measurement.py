"""Faults of the measurement z_k (3.29), applied before the estimator fuses it: dropouts and spikes."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from quadlib.core.validate import finite_scalar, non_negative, positive, positive_int
from quadlib.simulation.faults.base import (
    MEASUREMENT_CHANNELS,
    MEASUREMENT_COMPONENTS,
    Effect,
    Fault,
    _agent,
    sample_index,
)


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
