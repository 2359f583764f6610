"""Cascade PD controller of thesis section 4.2.1, eqs. (4.1)-(4.13), with the saturations of Table 4.3.

Outer loop: x/y position errors, rotated into the heading frame (4.3), give the pitch/roll references
(4.4)-(4.5), clipped to |.| <= ``tilt_ref_max``.  Inner loop: PD on roll and pitch (4.6)-(4.9).  Altitude:
PD plus gravity and tilt compensation (4.10).  Yaw: PD (4.12).

Two choices the thesis leaves open or prints inconsistently (also listed in ``quadlib.reproduction.choices``):

* Sign of the roll reference.  With the model (3.10) a positive roll accelerates towards -y
  (y'' = -sin(phi) T/m at psi = 0), so (4.4) as printed would push the quadrotor away from its reference.
  We use ``phi_ref = -(k_Py e_y^b + k_Dy de_y^b/dt)``, the sign that makes (4.4) a stabilising loop.
* Error derivatives.  Position and yaw error rates are exact (reference velocity minus state velocity,
  with the rotation of (4.3) differentiated); the inner-loop error rates use a backward difference of the
  angle reference minus the Euler-angle rate of the state from (3.19).

Where the D terms act (``derivative``, a switch of the ``as_run`` profile, ``quadlib.reproduction.profiles``):

* ``'error'`` (default, (4.4)-(4.12) as printed): k_D times the derivative of the error, as above.
* ``'measurement'``: k_D times the derivative of the *measured* quantity with its sign flipped ("derivative
  on measurement", the classical Simulink/industrial PD that does not kick on reference steps): -v^b =
  -R(psi) [x', y'] in (4.4)-(4.5), -phi', -theta' in (4.6)-(4.8), -z' in (4.10), -psi' in (4.12).  On a ramp
  reference y_ref = v t it leaves the steady lag e = (k_D / k_P) v (e.g. on z: k_P e_z - k_D z' = 0).

The yaw D term acts on -psi' in both modes (psi_ref is piecewise constant, so the two coincide between steps).

The controller works on one state ``(12,)`` or on a batch ``(B, 12)`` with per-row gains ``(B, 8)``,
which is how :mod:`quadlib.tuning.ga` simulates a whole population in one vectorised pass.
"""
from __future__ import annotations

from dataclasses import astuple, dataclass, fields

import numpy as np

from quadlib.core.validate import finite_array, non_negative, positive
from quadlib.vehicle.model import State, euler_rates, wrap_to_pi
from quadlib.vehicle.params import InputLimits, QuadParams, check_hover_feasible
from quadlib.vehicle.reference import Helix

#: Cascade-PD control period [s] (the thesis does not state it; a choice listed in quadlib.reproduction.choices).
PD_DT = 0.01
#: Where the D terms act: on the derivative of the error (as printed) or on minus the measured rate.
PD_DERIVATIVES = ("error", "measurement")
#: Names of the 8 free gains (the 12-gain vector of (4.14) under the symmetry x = y, phi = theta).
FREE_GAIN_NAMES = ("kp_xy", "kd_xy", "kp_z", "kd_z", "kp_att", "kd_att", "kp_psi", "kd_psi")


@dataclass(frozen=True)
class PDGains:
    """Gains of the six PD loops, with the symmetry of section 4.2.1.2 (k_x = k_y, k_phi = k_theta).

    Units: kp_xy [rad/m], kd_xy [rad s/m], kp_z [N/m], kd_z [N s/m], kp_att [N m/rad],
    kd_att [N m s/rad], kp_psi [N m/rad], kd_psi [N m s/rad].
    """

    kp_xy: float
    kd_xy: float
    kp_z: float
    kd_z: float
    kp_att: float
    kd_att: float
    kp_psi: float
    kd_psi: float

    def __post_init__(self) -> None:
        for f in fields(self):
            non_negative(f"PDGains.{f.name}", getattr(self, f.name))

    @classmethod
    def thesis_table_4_3(cls) -> "PDGains":
        """The GA-optimised gains printed in Table 4.3."""
        return cls(kp_xy=0.4062, kd_xy=0.1617, kp_z=11.8091, kd_z=2.5949,
                   kp_att=8.8283, kd_att=1.7920, kp_psi=6.9740, kd_psi=1.7235)

    def as_array(self) -> np.ndarray:
        """The 8 free gains in the order of :data:`FREE_GAIN_NAMES`."""
        return np.array(astuple(self), dtype=float)

    @classmethod
    def from_array(cls, values) -> "PDGains":
        arr = finite_array("gains", values, (len(FREE_GAIN_NAMES),))
        return cls(*[float(v) for v in arr])

    def theta_vector(self) -> np.ndarray:
        """The 12-gain vector Theta of (4.14):
        [kPx kDx kPy kDy kPz kDz kPphi kDphi kPtheta kDtheta kPpsi kDpsi]."""
        g = self
        return np.array([g.kp_xy, g.kd_xy, g.kp_xy, g.kd_xy, g.kp_z, g.kd_z,
                         g.kp_att, g.kd_att, g.kp_att, g.kd_att, g.kp_psi, g.kd_psi])

    @classmethod
    def from_theta_vector(cls, theta) -> "PDGains":
        """Inverse of :meth:`theta_vector`; the vector must respect the symmetry x = y, phi = theta."""
        t = finite_array("theta", theta, (12,))
        if t[0] != t[2] or t[1] != t[3] or t[6] != t[8] or t[7] != t[9]:
            raise ValueError(f"theta must satisfy kPx = kPy, kDx = kDy, kPphi = kPtheta, kDphi = kDtheta; got {t}")
        return cls(t[0], t[1], t[4], t[5], t[6], t[7], t[10], t[11])


class CascadePD:
    """Cascade PD of (4.1)-(4.13) with Table 4.3 saturations, sampled every ``dt`` seconds.

    Parameters
    ----------
    gains : :class:`PDGains`, or an array ``(8,)`` / ``(B, 8)`` of free gains (batch mode)
    reference : a reference with ``states(t)`` (e.g. :class:`quadlib.vehicle.reference.Helix`)
    dt : control period [s]
    params, limits : model parameters and saturations
    derivative : ``'error'`` (D on the error derivative, as printed) or ``'measurement'`` (D on minus the
        measured rates), see the module docstring

    After each call, :attr:`signals` holds the quantities the GA cost (4.15)-(4.20) integrates:
    ``e_xb, e_yb, e_z, e_phi, e_theta, e_psi`` and the applied inputs.
    """

    def __init__(self, gains, reference: Helix, dt: float, params: QuadParams = QuadParams(),
                 limits: InputLimits = InputLimits(), derivative: str = "error") -> None:
        if derivative not in PD_DERIVATIVES:
            raise ValueError(f"derivative must be one of {PD_DERIVATIVES}, got {derivative!r}")
        self.derivative = derivative
        if isinstance(gains, PDGains):
            gains = gains.as_array()
        g = finite_array("gains", gains)
        if g.shape[-1:] != (len(FREE_GAIN_NAMES),) or g.ndim > 2:
            raise ValueError(f"gains must have shape (8,) or (B, 8) ({', '.join(FREE_GAIN_NAMES)}), got {g.shape}")
        if np.any(g < 0):
            raise ValueError(f"gains must be >= 0, got minimum {g.min()}")
        self.gains = g
        if not callable(getattr(reference, "states", None)):
            raise ValueError(f"CascadePD.reference must have a states(t) method (e.g. a Helix), got {reference!r}")
        self.reference = reference
        self.dt = positive("dt", dt)
        check_hover_feasible(params, limits, "CascadePD")
        self.params = params
        self.limits = limits
        self.reset()

    def reset(self) -> None:
        self._prev_att_ref = None
        self.signals: dict[str, np.ndarray] = {}

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray:
        g = self.gains
        kp_xy, kd_xy, kp_z, kd_z, kp_att, kd_att, kp_psi, kd_psi = (g[..., i] for i in range(8))
        ref = self.reference.states(np.asarray(t, dtype=float))
        lim, p = self.limits, self.params
        psi = x[..., State.PSI]
        c, s = np.cos(psi), np.sin(psi)
        rates = euler_rates(x)
        psi_dot = rates[..., 2]

        # outer loop (4.1)-(4.5): earth-frame errors rotated into the heading frame
        e_x = ref[State.X] - x[..., State.X]
        e_y = ref[State.Y] - x[..., State.Y]
        de_x = ref[State.XDOT] - x[..., State.XDOT]
        de_y = ref[State.YDOT] - x[..., State.YDOT]
        e_xb = c * e_x + s * e_y                                   # (4.3)
        e_yb = -s * e_x + c * e_y
        on_measurement = self.derivative == "measurement"
        if on_measurement:                                         # D on -v^b, the measured body-frame velocity
            de_xb = -(c * x[..., State.XDOT] + s * x[..., State.YDOT])
            de_yb = -(-s * x[..., State.XDOT] + c * x[..., State.YDOT])
        else:
            de_xb = c * de_x + s * de_y + psi_dot * e_yb           # time derivative of (4.3)
            de_yb = -s * de_x + c * de_y - psi_dot * e_xb
        theta_ref = np.clip(kp_xy * e_xb + kd_xy * de_xb, -lim.tilt_ref_max, lim.tilt_ref_max)      # (4.5)
        phi_ref = np.clip(-(kp_xy * e_yb + kd_xy * de_yb), -lim.tilt_ref_max, lim.tilt_ref_max)    # (4.4), sign: see module doc

        # inner loop (4.6)-(4.9)
        att_ref = np.stack([phi_ref, theta_ref], axis=-1)
        prev = att_ref if self._prev_att_ref is None else self._prev_att_ref
        d_att_ref = (att_ref - prev) / self.dt
        self._prev_att_ref = att_ref
        e_phi = phi_ref - x[..., State.PHI]                        # (4.7)
        e_theta = theta_ref - x[..., State.THETA]                  # (4.9)
        if on_measurement:
            de_phi, de_theta = -rates[..., 0], -rates[..., 1]
        else:
            de_phi = d_att_ref[..., 0] - rates[..., 0]
            de_theta = d_att_ref[..., 1] - rates[..., 1]
        u2 = kp_att * e_phi + kd_att * de_phi                      # (4.6)
        u3 = kp_att * e_theta + kd_att * de_theta                  # (4.8)

        # altitude (4.10)-(4.11) and yaw (4.12)-(4.13)
        e_z = ref[State.Z] - x[..., State.Z]
        de_z = -x[..., State.ZDOT] if on_measurement else ref[State.ZDOT] - x[..., State.ZDOT]
        tilt = np.cos(x[..., State.PHI]) * np.cos(x[..., State.THETA])
        u1 = (p.m * p.g + kp_z * e_z + kd_z * de_z) / tilt          # (4.10)
        e_psi = wrap_to_pi(ref[State.PSI] - psi)                    # (4.13)
        de_psi = -psi_dot                                           # psi_ref is piecewise constant
        u4 = kp_psi * e_psi + kd_psi * de_psi                       # (4.12)

        u = np.stack([u1, u2, u3, u4], axis=-1)
        u = np.clip(u, lim.u_min, lim.u_max)                        # Table 4.3 saturations
        self.signals = {"e_xb": e_xb, "e_yb": e_yb, "e_z": e_z, "e_phi": e_phi, "e_theta": e_theta,
                        "e_psi": e_psi, "phi_ref": phi_ref, "theta_ref": theta_ref, "u": u}
        return u
