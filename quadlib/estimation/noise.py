"""The TRUE noise injected into the simulation: GPS/AHRS measurement noise and random process disturbances.

The thesis gives only the *filter's* covariances Q_xi, R_v of eq. (4.79) ("selected through an iterative
process of trial and error", section 4.5.2) and says that "additive white Gaussian noise" is used for the
process and the measurements; it never states the noise actually injected.  This module is our choice of
that noise, kept separate from the filter's tuning so that the two can differ, as they do on a real vehicle.

Measurement noise, eqs. (4.64)/(4.75): ``Z = h_mes(X) + v`` with ``v ~ N(0, diag(sigma^2))`` per sample.

* GPS position (x, y, z).  We model the white (sample-to-sample) jitter of an RTK-grade GPS fix:
  ``gps_sigma_xy = 0.02 m`` horizontally and ``gps_sigma_z = 0.03 m`` vertically (RTK receivers quote
  1-2 cm horizontal, 1.5-2x that vertically).  We chose RTK rather than a metre-class receiver because of
  what the thesis's own loop tolerates: with the filter tuning (4.79) (Q_xi = 5 on ydot and zdot, i.e. the
  velocities are essentially differentiated GPS) the vertical-velocity estimate carries ~2.5x the GPS
  sigma in m/s, the z-loop PD (k_D = 2.59 N s/m) turns it into thrust noise, and the thrust has only 0.14 N
  of headroom above hover (u1 <= 2.1 N, m g = 1.96 N).  With 0.3 m / 0.5 m of white GPS noise
  (:meth:`NoiseModel.standard_gps`) the thrust and moments chatter between their bounds and the closed
  loop is lost within 20 s (pitch reaches the Euler singularity in our seeded runs), whereas Table 4.6 reports EKF-based errors close to the full-state
  ones, which needs cm-level position noise.  The slowly varying GPS bias (metres for a consumer receiver)
  is not white and out of scope: the thesis's noise is white.  These levels are far inside the filter's
  R_v of (4.79) (variance 3.5, 2, 2 m^2, i.e. sigma 1.9, 1.4, 1.4 m): the thesis filter is conservative on
  position.
* AHRS attitude (phi, theta, psi).  ``ahrs_sigma_roll_pitch = 0.5 deg`` and ``ahrs_sigma_yaw = 1.0 deg``:
  typical dynamic accuracy of a MEMS AHRS (gravity-aided roll/pitch is better than the magnetometer-aided
  heading).  The thesis's R_v trusts the AHRS far more (sigma 0.057 deg on roll/pitch, 0.41 deg on yaw), so
  with these levels the thesis filter is *over-confident* on the attitude (its 3-sigma band covers only a
  fraction of the attitude errors); this is a property of (4.79), reported, not corrected here.
* The measured yaw is wrapped to (-pi, pi], as an AHRS reports it (``wrap_yaw``); the EKF wraps the yaw
  innovation accordingly.

Process noise, eqs. (4.63)/(4.74): ``dX = F(X, U) dt + G dW``, white random accelerations on the velocity
states and white random angular accelerations on the body rates, integrated by Euler-Maruyama after each
plant step: ``v += sigma_a sqrt(dt) N(0, 1)``, ``omega += sigma_alpha sqrt(dt) N(0, 1)``.  The sigmas are
amplitude spectral densities, so the injected disturbance does not depend on the control period.  The
thesis neglects wind (section 4.5), so the process noise stands only for small unmodelled effects:
``accel_sigma = 0.02 m s^-1.5`` (a force noise density of 0.004 N/sqrt(Hz) on the 0.2 kg airframe) and
``ang_accel_sigma = 0.02 rad s^-1.5`` (a torque noise density of 0.002 N m/sqrt(Hz) for I = 0.1 kg m^2,
rotor thrust ripple).  The soft x/y PD loop is sensitive to the angular term: 0.05 rad s^-1.5 already
doubles the horizontal tracking error.

Random numbers come only from the ``numpy.random.Generator`` passed in (one seeded generator per run).  Every
call draws the same number of variates whatever the levels (zero levels included), so runs that differ only
in noise levels share the same underlying random stream.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from functools import cached_property

import numpy as np

from quadlib.core.validate import finite_array, non_negative, positive
from quadlib.vehicle.model import MEASURED_STATES, N_STATES, State, h_mes, wrap_to_pi

#: Velocity states that receive the random accelerations.
VELOCITY_STATES = (State.XDOT, State.YDOT, State.ZDOT)
#: Body-rate states that receive the random angular accelerations.
RATE_STATES = (State.P, State.Q, State.R)
#: Position of psi inside the measurement vector of (3.29).
Z_PSI = MEASURED_STATES.index(State.PSI)
_VELOCITY_INDEX, _RATE_INDEX = np.array(VELOCITY_STATES), np.array(RATE_STATES)


def _check_rng(rng) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator (seeded, one per run), got {type(rng).__name__}")
    return rng


@dataclass(frozen=True)
class NoiseModel:
    """White Gaussian noise actually injected into the simulated truth and measurements (our choice).

    Attributes
    ----------
    gps_sigma_xy : standard deviation of the GPS x and y measurement noise [m]
    gps_sigma_z : standard deviation of the GPS altitude measurement noise [m]
    ahrs_sigma_roll_pitch : standard deviation of the AHRS roll and pitch noise [rad]
    ahrs_sigma_yaw : standard deviation of the AHRS yaw (heading) noise [rad]
    accel_sigma : amplitude spectral density of the random acceleration on xdot, ydot, zdot [m s^-1.5]
        (the velocity receives ``accel_sigma * sqrt(dt) * N(0, 1)`` [m/s] per plant period dt)
    ang_accel_sigma : amplitude spectral density of the random angular acceleration on p, q, r
        [rad s^-1.5]
    wrap_yaw : report the measured yaw wrapped to (-pi, pi], as an AHRS does

    See the module docstring for the reasoning behind the default levels.
    """

    gps_sigma_xy: float = 0.02
    gps_sigma_z: float = 0.03
    ahrs_sigma_roll_pitch: float = float(np.deg2rad(0.5))
    ahrs_sigma_yaw: float = float(np.deg2rad(1.0))
    accel_sigma: float = 0.02
    ang_accel_sigma: float = 0.02
    wrap_yaw: bool = True

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "wrap_yaw":
                if not isinstance(self.wrap_yaw, (bool, np.bool_)):
                    raise ValueError(f"NoiseModel.wrap_yaw must be a bool, got {self.wrap_yaw!r}")
                continue
            object.__setattr__(self, f.name, non_negative(f"NoiseModel.{f.name}", getattr(self, f.name)))

    @classmethod
    def noiseless(cls) -> "NoiseModel":
        """All levels zero: measurements are exact, the plant is undisturbed (the rng is still consumed)."""
        return cls(gps_sigma_xy=0.0, gps_sigma_z=0.0, ahrs_sigma_roll_pitch=0.0, ahrs_sigma_yaw=0.0,
                   accel_sigma=0.0, ang_accel_sigma=0.0)

    @classmethod
    def standard_gps(cls) -> "NoiseModel":
        """Default AHRS and process noise with metre-class (SBAS/DGPS) white GPS jitter: 0.3 m horizontal,
        0.5 m vertical.  Shows why the defaults are RTK-grade: the thesis's filter (4.79) + PD loses the
        closed loop with it (see the module docstring)."""
        return cls(gps_sigma_xy=0.3, gps_sigma_z=0.5)

    @classmethod
    def preset(cls, name: str) -> "NoiseModel":
        """A sensor-quality preset of :data:`SENSOR_PRESETS` (default AHRS/process noise unless the name says)."""
        if name not in SENSOR_PRESETS:
            raise ValueError(f"sensor preset must be one of {sorted(SENSOR_PRESETS)}, got {name!r}")
        return cls(**SENSOR_PRESETS[name])

    # --- covariances (e.g. to build a filter matched to this noise) ------------------------------------
    @property
    def measurement_sigmas(self) -> np.ndarray:
        """Standard deviations of v in the order of (3.29) [x y z phi theta psi], [m, m, m, rad, rad, rad]."""
        return self._sigmas.copy()

    @cached_property
    def _sigmas(self) -> np.ndarray:
        return np.array([self.gps_sigma_xy, self.gps_sigma_xy, self.gps_sigma_z,
                         self.ahrs_sigma_roll_pitch, self.ahrs_sigma_roll_pitch, self.ahrs_sigma_yaw])

    def measurement_covariance(self) -> np.ndarray:
        """Diagonal (6,) of the true measurement covariance E[v v^T] (the R_v a matched filter would use)."""
        return self.measurement_sigmas ** 2

    def process_covariance(self, dt: float) -> np.ndarray:
        """Diagonal (12,) of the covariance of the state increment injected over one period ``dt`` [s].

        ``accel_sigma^2 dt`` on the velocities, ``ang_accel_sigma^2 dt`` on the body rates, zero elsewhere:
        the per-sample Q_xi of (4.65) a filter matched to this noise would use.
        """
        dt = positive("dt", dt)
        q = np.zeros(N_STATES)
        q[list(VELOCITY_STATES)] = self.accel_sigma ** 2 * dt
        q[list(RATE_STATES)] = self.ang_accel_sigma ** 2 * dt
        return q

    # --- the two calls the simulation makes ---------------------------------------------------------------
    def measure(self, x, rng: np.random.Generator) -> np.ndarray:
        """Noisy GPS + AHRS measurement Z = h_mes(X) + v of (4.75)-(4.76), shape (6,) [m, m, m, rad, rad, rad].

        ``x`` is the true state (12,).  The yaw component is wrapped to (-pi, pi] when ``wrap_yaw``.
        """
        x = finite_array("x", x, (N_STATES,))
        rng = _check_rng(rng)
        z = h_mes(x) + self._sigmas * rng.standard_normal(len(MEASURED_STATES))
        if self.wrap_yaw:
            z[Z_PSI] = wrap_to_pi(z[Z_PSI])
        return z

    def disturb(self, x, dt: float, rng: np.random.Generator) -> np.ndarray:
        """Add the process noise accumulated over one period ``dt`` [s] to the true state ``x`` (12,).

        Euler-Maruyama increment of (4.74): velocities += accel_sigma sqrt(dt) N(0, 1) [m/s], body rates +=
        ang_accel_sigma sqrt(dt) N(0, 1) [rad/s].  Returns a new array; ``x`` is not modified.
        """
        x = finite_array("x", x, (N_STATES,)).copy()
        dt = positive("dt", dt)
        rng = _check_rng(rng)
        w = rng.standard_normal(len(VELOCITY_STATES) + len(RATE_STATES))
        x[_VELOCITY_INDEX] += self.accel_sigma * np.sqrt(dt) * w[:len(VELOCITY_STATES)]
        x[_RATE_INDEX] += self.ang_accel_sigma * np.sqrt(dt) * w[len(VELOCITY_STATES):]
        return x


#: Sensor-quality presets (keyword arguments of :class:`NoiseModel`), from RTK-grade to metre-class GPS and a
#: consumer AHRS.  'rtk' is the default model; 'sbas' is :meth:`NoiseModel.standard_gps` (0.3 m / 0.5 m);
#: 'metre' a 1 m / 1.5 m single-frequency receiver; 'consumer_ahrs' an uncalibrated consumer AHRS (2 deg roll and
#: pitch, 5 deg heading) with RTK GPS; 'consumer' both metre-class GPS and the consumer AHRS.
SENSOR_PRESETS = {
    "rtk": {},
    "sbas": {"gps_sigma_xy": 0.3, "gps_sigma_z": 0.5},
    "metre": {"gps_sigma_xy": 1.0, "gps_sigma_z": 1.5},
    "consumer_ahrs": {"ahrs_sigma_roll_pitch": float(np.deg2rad(2.0)), "ahrs_sigma_yaw": float(np.deg2rad(5.0))},
    "consumer": {"gps_sigma_xy": 1.0, "gps_sigma_z": 1.5, "ahrs_sigma_roll_pitch": float(np.deg2rad(2.0)),
                 "ahrs_sigma_yaw": float(np.deg2rad(5.0))},
}
