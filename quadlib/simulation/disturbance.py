"""Disturbances and model mismatch of the PLANT only: wind and mass/inertia errors (the controllers and filters keep
the nominal :class:`quadlib.vehicle.params.QuadParams`; the thesis lists both as future work, section 4.5).

Wind model (:class:`Wind`).  The wind velocity at an agent is ``w(t) = w_mean + w_gust(t)`` [m/s] in the earth
frame.  The gust is a first-order (Dryden-like) turbulence per axis, a discrete Gauss-Markov process sampled once
per control period ``dt``::

    w_gust(k+1) = a w_gust(k) + sigma sqrt(1 - a^2) n_k,   a = exp(-dt / tau),   n_k ~ N(0, I3)

with stationary standard deviation ``sigma = gust_intensity`` [m/s] per axis and correlation time
``tau = gust_time_constant`` [s] (the Dryden low-altitude spectrum's L / V: about 1-3 s at a few metres per
second); ``w_gust(0)`` is drawn from the stationary distribution.  The model (3.30) has no aerodynamic term, so
the wind acts as the external force ``F = c_w w`` [N] of a linear drag coefficient ``c_w = drag_coefficient``
[N s/m] (default 0.03 N s/m: 0.15 N at 5 m/s on the 0.2 kg airframe, the quadratic 0.5 rho C_d A v^2 of a
~0.05 m^2 frame at that speed).  The force enters the one dynamics definition as the external acceleration
``F / m_plant`` added to (3.10) (:func:`quadlib.vehicle.model.plant_step`), held over the control period.  The
vehicle's own airspeed is ignored (no drag on the vehicle velocity: the plant stays (3.30) plus a force).

The gust draws come from the agent's own generator stream (a child spawned from it, so that the measurement and
process noise draws are the same with and without wind): the same seed gives the same wind.

Mismatch (:class:`PlantMismatch`): the plant's mass and principal inertias are the nominal ones scaled.  The
thrust bound of Table 4.3 (2.1 N) leaves 0.14 N above the nominal hover thrust m g = 1.96 N, so a plant heavier
than +7 % cannot hover at all; ``mass_scale`` is accepted in [0.5, 1.5] and such runs fail, as they would.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from quadlib.core.validate import finite_array, in_range, non_negative, positive
from quadlib.vehicle.params import QuadParams

#: Range of the mass and inertia scale factors of :class:`PlantMismatch` (plant / nominal).
SCALE_RANGE = (0.5, 1.5)


@dataclass(frozen=True)
class Wind:
    """Wind acting on every agent of a run (module docstring for the model).

    Attributes
    ----------
    mean : mean wind velocity ``(w_x, w_y, w_z)`` in the earth frame [m/s]
    gust_intensity : standard deviation of the gust velocity per axis [m/s], >= 0
    gust_time_constant : correlation time tau of the first-order gust filter [s], > 0
    drag_coefficient : linear drag coefficient c_w of F = c_w w [N s/m], >= 0
    """

    mean: tuple = (0.0, 0.0, 0.0)
    gust_intensity: float = 0.0
    gust_time_constant: float = 2.0
    drag_coefficient: float = 0.03

    def __post_init__(self) -> None:
        mean = finite_array("Wind.mean", self.mean, (3,))
        object.__setattr__(self, "mean", tuple(float(v) for v in mean))
        object.__setattr__(self, "gust_intensity", non_negative("Wind.gust_intensity", self.gust_intensity))
        object.__setattr__(self, "gust_time_constant",
                           positive("Wind.gust_time_constant", self.gust_time_constant))
        object.__setattr__(self, "drag_coefficient", non_negative("Wind.drag_coefficient", self.drag_coefficient))

    @classmethod
    def horizontal(cls, speed: float, gust_intensity: float = 0.0, direction_deg: float = 0.0,
                   **kwargs) -> "Wind":
        """A wind of mean ``speed`` [m/s] blowing TOWARDS ``direction_deg`` (0 = +x, 90 = +y) with gusts."""
        speed = non_negative("Wind.speed", speed)
        angle = np.deg2rad(float(direction_deg))
        return cls(mean=(speed * np.cos(angle), speed * np.sin(angle), 0.0), gust_intensity=gust_intensity,
                   **kwargs)

    def mean_force(self) -> np.ndarray:
        """The force of the mean wind, c_w w_mean [N] (3,)."""
        return self.drag_coefficient * np.asarray(self.mean)

    def process(self, dt: float, rng: np.random.Generator) -> "WindProcess":
        """The wind at one agent, sampled every ``dt`` [s], drawing from ``rng`` (that agent's wind stream)."""
        return WindProcess(self, dt, rng)


class WindProcess:
    """The wind at one agent: one :meth:`force` per control period (module docstring)."""

    def __init__(self, wind: Wind, dt: float, rng: np.random.Generator) -> None:
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        self.wind, self.rng = wind, rng
        self.decay = float(np.exp(-positive("dt", dt) / wind.gust_time_constant))
        self.gust = wind.gust_intensity * rng.standard_normal(3)          # stationary start
        self.mean = np.asarray(wind.mean)

    def force(self) -> np.ndarray:
        """The wind force over the current period [N] (3,), then advance the gust by one period."""
        f = self.wind.drag_coefficient * (self.mean + self.gust)
        a = self.decay
        self.gust = a * self.gust + self.wind.gust_intensity * np.sqrt(1.0 - a * a) * self.rng.standard_normal(3)
        return f


@dataclass(frozen=True)
class PlantMismatch:
    """The plant's parameters relative to the nominal ones the controllers and filters use.

    Attributes
    ----------
    mass_scale : plant mass / nominal mass [-], in :data:`SCALE_RANGE`
    inertia_scale : plant Ix, Iy, Iz / nominal [-], in :data:`SCALE_RANGE`
    """

    mass_scale: float = 1.0
    inertia_scale: float = 1.0

    def __post_init__(self) -> None:
        for name in ("mass_scale", "inertia_scale"):
            object.__setattr__(self, name, in_range(f"PlantMismatch.{name}", getattr(self, name), *SCALE_RANGE,
                                                    "x nominal"))

    @property
    def is_nominal(self) -> bool:
        return self.mass_scale == 1.0 and self.inertia_scale == 1.0

    def apply(self, nominal: QuadParams) -> QuadParams:
        """The plant's :class:`QuadParams`: ``nominal`` with the mass and inertias scaled."""
        if self.is_nominal:
            return nominal
        s = self.inertia_scale
        return replace(nominal, m=nominal.m * self.mass_scale, Ix=nominal.Ix * s, Iy=nominal.Iy * s,
                       Iz=nominal.Iz * s)
