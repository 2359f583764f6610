"""Physical parameters and actuator limits of one quadrotor (thesis Tables 4.2 and 4.3).

One place for every number, with its unit beside it.  Values the thesis does not give (the rotor
coefficients and the arm length used only by the mixer of eqs. (3.21)-(3.22)) are marked as our choice;
see ``quadlib.reproduction.choices`` for the full list of such choices.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from quadlib.core.validate import non_negative, positive


@dataclass(frozen=True)
class QuadParams:
    """Rigid-body parameters of the quadrotor model (3.30), Table 4.2.

    Attributes
    ----------
    g : gravitational acceleration [m/s^2]
    m : mass [kg]
    Ix, Iy, Iz : principal moments of inertia about the body axes [kg m^2]
    arm_length : rotor arm length l of eq. (3.21) [m]  (not in the thesis: our choice)
    k_thrust : rotor thrust coefficient k_T, T_i = k_T Omega_i^2 [N s^2]  (our choice)
    k_torque : rotor drag-torque coefficient k_tau [N m s^2]  (our choice)
    """

    g: float = 9.81
    m: float = 0.2
    Ix: float = 0.1
    Iy: float = 0.1
    Iz: float = 0.08
    arm_length: float = 0.2
    k_thrust: float = 1.0e-5
    k_torque: float = 1.0e-7

    def __post_init__(self) -> None:
        for f in fields(self):
            positive(f"QuadParams.{f.name}", getattr(self, f.name))

    @property
    def hover_thrust(self) -> float:
        """Thrust that balances gravity, m g [N]."""
        return self.m * self.g


@dataclass(frozen=True)
class InputLimits:
    """Saturations of Table 4.3, shared by the PD controller and the NMPC bounds (4.61)-(4.62).

    Attributes
    ----------
    thrust_min, thrust_max : bounds on u1 = T [N]. The thesis prints |u1| <= 2.1 N; a rotor cannot push
        downwards, so we read it as 0 <= u1 <= 2.1 N.
    moment_max : bound on |u2|, |u3|, |u4| = |M_phi|, |M_theta|, |M_psi| [N m]
    tilt_ref_max : bound on the roll/pitch references |phi_ref|, |theta_ref| and, in the NMPC, on the
        predicted |phi|, |theta| [rad]
    """

    thrust_min: float = 0.0
    thrust_max: float = 2.1
    moment_max: float = 2.0
    tilt_ref_max: float = 1.05

    def __post_init__(self) -> None:
        non_negative("InputLimits.thrust_min", self.thrust_min)
        positive("InputLimits.thrust_max", self.thrust_max)
        if self.thrust_max <= self.thrust_min:
            raise ValueError(
                f"InputLimits.thrust_max must exceed thrust_min={self.thrust_min}, got {self.thrust_max}")
        positive("InputLimits.moment_max", self.moment_max)
        tilt = positive("InputLimits.tilt_ref_max", self.tilt_ref_max)
        if tilt >= np.pi / 2:
            raise ValueError(f"InputLimits.tilt_ref_max must be < pi/2 (Euler singularity), got {tilt}")

    @property
    def u_min(self) -> np.ndarray:
        """Lower input bounds [T, M_phi, M_theta, M_psi] (4.61)."""
        return np.array([self.thrust_min, -self.moment_max, -self.moment_max, -self.moment_max])

    @property
    def u_max(self) -> np.ndarray:
        """Upper input bounds [T, M_phi, M_theta, M_psi] (4.61)."""
        return np.array([self.thrust_max, self.moment_max, self.moment_max, self.moment_max])
