"""Physical parameters and actuator limits of one quadrotor (thesis Tables 4.2 and 4.3).

One place for every number, with its unit beside it.  Values the thesis does not give (the rotor
coefficients and the arm length used only by the mixer of eqs. (3.21)-(3.22)) are marked as our choice;
see ``quadlib.reproduction.choices`` for the full list of such choices.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from quadlib.core.validate import in_range, instance_of, non_negative, positive

#: Ranges a QuadParams field must lie in: (low, high, unit).  Wide enough for any multirotor from a 1 g
#: micro-drone to a 1 t cargo vehicle; outside them a value is a typing error, not a vehicle.
PLAUSIBLE_RANGES = {
    "g": (0.1, 100.0, "m/s^2"),
    "m": (1e-3, 1e3, "kg"),
    "Ix": (1e-8, 1e3, "kg m^2"),
    "Iy": (1e-8, 1e3, "kg m^2"),
    "Iz": (1e-8, 1e3, "kg m^2"),
    "arm_length": (1e-3, 10.0, "m"),
    "k_thrust": (1e-12, 1.0, "N s^2"),
    "k_torque": (1e-14, 1.0, "N m s^2"),
}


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
            low, high, unit = PLAUSIBLE_RANGES[f.name]
            in_range(f"QuadParams.{f.name}", getattr(self, f.name), low, high, unit)
        # principal moments of inertia of a rigid body obey the triangle inequality
        moments = {"Ix": self.Ix, "Iy": self.Iy, "Iz": self.Iz}
        for name, value in moments.items():
            others = sum(v for k, v in moments.items() if k != name)
            if value > others * (1.0 + 1e-12):
                raise ValueError(f"QuadParams.{name} = {value} exceeds the sum of the other two principal moments "
                                 f"({others}): no rigid body has these inertias (triangle inequality)")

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


def check_hover_feasible(params: QuadParams, limits: InputLimits, where: str) -> None:
    """Raise ``ValueError`` unless ``limits`` admit the hover thrust m g of ``params``.

    A vehicle whose weight exceeds its thrust limit cannot fly; simulating it would only show it falling.
    ``where`` names the object that brings the two together (e.g. ``'CascadePD'``).
    """
    instance_of(f"{where}.params", params, QuadParams)
    instance_of(f"{where}.limits", limits, InputLimits)
    if not limits.thrust_min <= params.hover_thrust < limits.thrust_max:
        raise ValueError(
            f"{where}: the hover thrust m g = {params.m:g} kg x {params.g:g} m/s^2 = {params.hover_thrust:.4g} N "
            f"must lie in [InputLimits.thrust_min, InputLimits.thrust_max) = [{limits.thrust_min:g}, "
            f"{limits.thrust_max:g}) N, or the vehicle cannot hover")
