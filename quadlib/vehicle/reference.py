"""Reference trajectories of thesis section 4.5 (helix + yaw square signal) and 5.3 (helix, psi = 0).

A reference gives the full 12-state reference X_ref(t) of (4.38): positions and velocities analytically,
roll and pitch from differential flatness of (3.10) (the attitude that produces the reference
acceleration with the reference heading), Euler rates by a central difference of those closed forms, and
body rates through E of (3.18).  For the helix the flat attitude is tiny (|phi|, |theta| < 0.003 rad)
but it makes X_ref dynamically consistent, so a perfect tracker has zero error on every state.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from quadlib.core.validate import finite_scalar, in_range, instance_of, positive
from quadlib.vehicle.model import N_STATES, State
from quadlib.vehicle.params import QuadParams


@dataclass(frozen=True)
class YawSquareWave:
    """Square yaw reference psi_ref(t) [rad] of section 4.5.

    The thesis calls psi_ref "a square signal" without amplitude or period (our choice, documented in
    ``quadlib.reproduction.choices``): ``high`` for the first half of each period, ``low`` for the second half,
    the first period starting at ``first_step`` (``low`` before it).

    Attributes
    ----------
    high, low : the two levels [rad]
    period : full period [s]
    first_step : time of the first step from ``low`` to ``high`` [s] (0: the wave starts high at t = 0; the
        ``as_run`` profile uses 1 s, the default step time of a Simulink Step block)
    """

    high: float = 0.5
    low: float = 0.0
    period: float = 20.0
    first_step: float = 0.0

    def __post_init__(self) -> None:
        finite_scalar("YawSquareWave.high", self.high)
        finite_scalar("YawSquareWave.low", self.low)
        positive("YawSquareWave.period", self.period)
        if finite_scalar("YawSquareWave.first_step", self.first_step) < 0:
            raise ValueError(f"YawSquareWave.first_step must be >= 0 [s], got {self.first_step}")
        if abs(self.high) >= np.pi or abs(self.low) >= np.pi:
            raise ValueError(f"YawSquareWave levels must lie in (-pi, pi), got high={self.high}, low={self.low}")

    def __call__(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=float) - self.first_step
        first_half = np.mod(t, self.period) < 0.5 * self.period
        return np.where((t >= 0) & first_half, self.high, self.low)

    def switch_times(self, t_final: float) -> np.ndarray:
        """Times (0, t_final] at which the level changes [s] (the first step included when first_step > 0)."""
        half = 0.5 * self.period
        times = self.first_step + half * np.arange(int(np.floor((t_final - self.first_step) / half + 1e-9)) + 1)
        return times[times > 0]


@dataclass(frozen=True)
class ConstantYaw:
    """Constant yaw reference psi_ref = value [rad] (the chapter-5 leader uses 0)."""

    value: float = 0.0

    def __post_init__(self) -> None:
        in_range("ConstantYaw.value", self.value, -np.pi, np.pi, "rad (wrap it with quadlib.vehicle.model.wrap_to_pi)")

    def __call__(self, t) -> np.ndarray:
        return np.full(np.shape(t), float(self.value))

    def switch_times(self, t_final: float) -> np.ndarray:
        return np.zeros(0)


#: Bounds of the helix parameters: a 10 km radius, a turn in 0.6 s, 50 m/s vertical speed.
HELIX_MAX_RADIUS = 1.0e4
HELIX_MAX_OMEGA = 10.0
HELIX_MAX_CLIMB_RATE = 50.0


@dataclass(frozen=True)
class Helix:
    """Helical reference of section 4.5: (x, y, z) = (a sin(w t), a - a cos(w t), c t).

    Attributes
    ----------
    radius : a [m] (thesis: 2)
    omega : w [rad/s] (thesis: 0.1)
    climb_rate : c [m/s] (thesis: 0.1)
    yaw : yaw reference, :class:`YawSquareWave` (chapter 4) or :class:`ConstantYaw` (chapter 5)
    params : model parameters (only g is used, for the flat attitude)
    """

    radius: float = 2.0
    omega: float = 0.1
    climb_rate: float = 0.1
    yaw: YawSquareWave | ConstantYaw = field(default_factory=YawSquareWave)
    params: QuadParams = field(default_factory=QuadParams)

    def __post_init__(self) -> None:
        # bounded by what a quadrotor can fly, so that no state of the reference overflows
        in_range("Helix.radius", self.radius, -HELIX_MAX_RADIUS, HELIX_MAX_RADIUS, "m")
        in_range("Helix.omega", self.omega, -HELIX_MAX_OMEGA, HELIX_MAX_OMEGA, "rad/s")
        in_range("Helix.climb_rate", self.climb_rate, -HELIX_MAX_CLIMB_RATE, HELIX_MAX_CLIMB_RATE, "m/s")
        instance_of("Helix.yaw", self.yaw, (YawSquareWave, ConstantYaw))
        instance_of("Helix.params", self.params, QuadParams)

    # analytic derivatives of the position --------------------------------------------------------
    def position(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        a, w = self.radius, self.omega
        return np.stack([a * np.sin(w * t), a - a * np.cos(w * t), self.climb_rate * t], axis=-1)

    def velocity(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        a, w = self.radius, self.omega
        return np.stack([a * w * np.cos(w * t), a * w * np.sin(w * t), np.full(t.shape, self.climb_rate)], axis=-1)

    def acceleration(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        a, w = self.radius, self.omega
        return np.stack([-a * w**2 * np.sin(w * t), a * w**2 * np.cos(w * t), np.zeros(t.shape)], axis=-1)

    def _flat_roll_pitch(self, t, psi) -> tuple[np.ndarray, np.ndarray]:
        """Roll and pitch whose thrust direction gives the reference acceleration at heading psi, (3.10)."""
        acc = self.acceleration(t)
        f = acc + np.array([0.0, 0.0, self.params.g])  # specific thrust vector R e3 T/m
        # rotate into the heading frame: Rz(-psi) R e3 = [c(phi) s(theta), -s(phi), c(theta) c(phi)]
        fx = np.cos(psi) * f[..., 0] + np.sin(psi) * f[..., 1]
        fy = -np.sin(psi) * f[..., 0] + np.cos(psi) * f[..., 1]
        norm = np.linalg.norm(f, axis=-1)
        phi = -np.arcsin(fy / norm)
        theta = np.arctan2(fx, f[..., 2])
        return phi, theta

    def states(self, t) -> np.ndarray:
        """Full 12-state reference X_ref(t), shape ``t.shape + (12,)``, order of (3.24)."""
        t = np.asarray(t, dtype=float)
        out = np.zeros(t.shape + (N_STATES,))
        out[..., State.X:State.Z + 1] = self.position(t)
        out[..., State.XDOT:State.ZDOT + 1] = self.velocity(t)
        psi = self.yaw(t)
        phi, theta = self._flat_roll_pitch(t, psi)
        out[..., State.PHI] = phi
        out[..., State.THETA] = theta
        out[..., State.PSI] = psi
        h = 1e-4  # central difference of the closed-form flat attitude; yaw is piecewise constant
        phi_p, th_p = self._flat_roll_pitch(t + h, psi)
        phi_m, th_m = self._flat_roll_pitch(t - h, psi)
        dphi, dth = (phi_p - phi_m) / (2 * h), (th_p - th_m) / (2 * h)
        # body rates [p q r] = E(phi, theta) [phi' theta' psi'] of (3.18), with psi' = 0
        out[..., State.P] = dphi
        out[..., State.Q] = np.cos(phi) * dth
        out[..., State.R] = -np.sin(phi) * dth
        return out

    def outputs(self, t) -> np.ndarray:
        """Reference outputs Y_ref(t) = [x y z psi] of (3.28)."""
        s = self.states(t)
        return s[..., [State.X, State.Y, State.Z, State.PSI]]


def chapter4_reference(yaw: YawSquareWave | None = None, params: QuadParams | None = None) -> Helix:
    """Helix of section 4.5 with the square yaw signal."""
    return Helix(yaw=yaw or YawSquareWave(), params=params or QuadParams())


def chapter5_leader_reference(params: QuadParams | None = None) -> Helix:
    """Leader reference of section 5.3: the same helix with psi_ref = 0."""
    return Helix(yaw=ConstantYaw(0.0), params=params or QuadParams())
