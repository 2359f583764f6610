"""Leader-follower formation kinematics and the Lyapunov formation controller of thesis section 5.2.

Everything here is planar kinematics in the x-y plane (the thesis decouples the vertical subsystem): the
followers fly at the leader's altitude and keep a constant offset ``lambda_i^d`` expressed in the LEADER's
body frame (heading psi_L), plus a constant heading offset.

Relative kinematics and errors
    (5.2)-(5.5)   earth <-> body velocity transforms (:func:`body_to_earth`, :func:`earth_to_body`);
    (5.6)-(5.7)   follower position in the leader's body frame, lambda_i (:func:`relative_position`);
    (5.14)-(5.16) formation errors e_i = [e_ix, e_iy, e_ipsi] (:func:`formation_error`);
    (5.22)-(5.24) formation error model de_i/dt = A_i(e_i) + B_i(e_i) v_i (:func:`error_model`);
    (5.25)        Lyapunov formation controller v_i^ref = B_i^-1 (-A_i - K_i e_i) (:func:`formation_velocity`),
                  which gives de_i/dt = -K_i e_i and V = e^T e / 2 with dV/dt = -e^T K e (5.26)-(5.29).

Prediction-based reference generation (the thesis's contribution, section 5.2.3.6)
    (5.60)-(5.64) :func:`follower_reference_horizon` turns the leader's NMPC state prediction P_{L,X}(k)
    into a full 12-state follower reference horizon; :func:`naive_leader_prediction` is the baseline that
    holds the leader's CURRENT state constant over the horizon.

Choices where the thesis is silent or ambiguous (all documented again where they are made):

* Yaw offset.  The thesis only uses psi_i - psi_L = 0.  We allow a constant offset ``delta_i`` and define
  e_ipsi = wrap(psi_i - psi_L - delta_i) (generalising (5.16)); the rotation in (5.17)-(5.18) is then by the
  true relative heading psi_i - psi_L = e_ipsi + delta_i, so B_i uses cos/sin(e_ipsi + delta_i).  For
  delta_i = 0 everything is exactly (5.16)-(5.24).
* psi_L' in (5.19)-(5.23) is the leader's Euler-angle rate taken from its state through (3.19)
  (:func:`quadlib.vehicle.model.euler_rates`), not its body rate r.
* In (5.62) v_i(k+j) is "the follower's velocity", unknown over the horizon.  We use the reference velocity
  v_i^ref(k+j) of (5.63) itself, i.e. we assume the follower tracks its reference, so the rolled error obeys
  the discretised closed loop e(k+j+1) = (I - T K) e(k+j).
* Follower heading over the horizon (needed to bring v_i^ref back to the earth frame, (5.2)-(5.3)):
  psi_i(k+j) = psi_L(k+j) + delta_i + e_ipsi(k+j), consistent with the rolled error.
* The 12-state follower reference: x, y from (5.64); xdot, ydot from (5.63) in the earth frame; z, zdot are the
  leader's predicted altitude and climb rate ("followers fly at the leader's altitude"); psi = psi_L + delta_i;
  phi = theta = p = q = 0 and r = psi_i'^ref.  Zero roll/pitch is justified because the chapter-5 helix needs
  |phi|, |theta| < 0.003 rad; with zero roll/pitch, (3.20) gives psi' = r, so r carries the yaw-rate reference.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from quadlib.core.validate import finite_array, non_negative
from quadlib.vehicle.model import State, euler_rates, wrap_to_pi


class FormationErrorIndex(IntEnum):
    """Indices of the formation error e_i = [e_ix, e_iy, e_ipsi] of (5.14)-(5.16) ([m], [m], [rad])."""

    EX = 0
    EY = 1
    EPSI = 2


class BodyVelocityIndex(IntEnum):
    """Indices of v_i = [v_ix, v_iy, psi_i'] of (5.22) ([m/s] body frame, [m/s], [rad/s])."""

    VX = 0
    VY = 1
    PSIDOT = 2


N_ERRORS = len(FormationErrorIndex)
E = FormationErrorIndex
V = BodyVelocityIndex


# --- (5.2)-(5.7): relative kinematics ------------------------------------------------------------------

def body_to_earth(vx, vy, psi):
    """Earth-frame velocities (xdot, ydot) [m/s] from body-frame (v_x, v_y) [m/s] at heading psi [rad].

    (5.2) xdot = v_x cos psi - v_y sin psi;  (5.3) ydot = v_x sin psi + v_y cos psi.  Broadcasts.
    """
    c, s = np.cos(psi), np.sin(psi)
    return vx * c - vy * s, vx * s + vy * c


def earth_to_body(xdot, ydot, psi):
    """Body-frame velocities (v_x, v_y) [m/s] from earth-frame (xdot, ydot) [m/s] at heading psi [rad].

    (5.4) v_x = xdot cos psi + ydot sin psi;  (5.5) v_y = -xdot sin psi + ydot cos psi.  Broadcasts.
    """
    c, s = np.cos(psi), np.sin(psi)
    return xdot * c + ydot * s, -xdot * s + ydot * c


def relative_position(x_leader, x_follower) -> np.ndarray:
    """lambda_i = [lambda_ix, lambda_iy] [m]: the follower's position in the leader's body frame.

    (5.6) lambda_ix = -(x_L - x_i) cos psi_L - (y_L - y_i) sin psi_L,
    (5.7) lambda_iy =  (x_L - x_i) sin psi_L - (y_L - y_i) cos psi_L.
    ``x_leader``, ``x_follower``: 12-states (..., 12), broadcast against each other.  Returns (..., 2).
    """
    xl, xf = np.asarray(x_leader, float), np.asarray(x_follower, float)
    dx = xl[..., State.X] - xf[..., State.X]
    dy = xl[..., State.Y] - xf[..., State.Y]
    psi_l = xl[..., State.PSI]
    c, s = np.cos(psi_l), np.sin(psi_l)
    return np.stack([-dx * c - dy * s, dx * s - dy * c], axis=-1)


def leader_motion(x_leader) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Leader's body-frame velocities (v_Lx, v_Ly) [m/s] by (5.4)-(5.5) and Euler yaw rate psi_L' [rad/s].

    psi_L' is the Euler-angle rate of (3.19) computed from the leader's state (p, q, r, phi, theta).
    """
    xl = np.asarray(x_leader, float)
    v_lx, v_ly = earth_to_body(xl[..., State.XDOT], xl[..., State.YDOT], xl[..., State.PSI])
    return v_lx, v_ly, euler_rates(xl)[..., 2]


def formation_error(x_leader, x_follower, offset, yaw_offset=0.0) -> np.ndarray:
    """Formation errors e_i = [e_ix, e_iy, e_ipsi] ([m], [m], [rad]), shape (..., 3).

    (5.14) e_ix = lambda_ix^d - lambda_ix;  (5.15) e_iy = lambda_iy^d - lambda_iy;
    (5.16) e_ipsi = psi_i - psi_L, generalised to wrap(psi_i - psi_L - delta_i) for a heading offset delta_i.
    ``offset`` is lambda_i^d (..., 2) [m] in the leader's body frame, ``yaw_offset`` delta_i [rad].
    """
    lam = relative_position(x_leader, x_follower)
    lam_d = np.asarray(offset, float)
    xl, xf = np.asarray(x_leader, float), np.asarray(x_follower, float)
    e_psi = wrap_to_pi(xf[..., State.PSI] - xl[..., State.PSI] - np.asarray(yaw_offset, float))
    return np.concatenate([lam_d - lam, e_psi[..., None]], axis=-1)


def desired_position(x_leader, offset) -> np.ndarray:
    """Desired follower position [x_i^d, y_i^d] [m] = leader position + R(psi_L) lambda_i^d, eq. (5.64).

    ``x_leader`` (..., 12), ``offset`` (..., 2) -> (..., 2).
    """
    xl = np.asarray(x_leader, float)
    lam_d = np.asarray(offset, float)
    dx, dy = body_to_earth(lam_d[..., 0], lam_d[..., 1], xl[..., State.PSI])
    return np.stack([xl[..., State.X] + dx, xl[..., State.Y] + dy], axis=-1)


# --- (5.22)-(5.29): error model and Lyapunov controller -------------------------------------------------

def error_model(e, offset, v_leader_body, psidot_leader, yaw_offset=0.0) -> tuple[np.ndarray, np.ndarray]:
    """A_i(e_i) (..., 3) and B_i(e_i) (..., 3, 3) of the formation error model (5.22).

    Parameters
    ----------
    e : formation errors [e_ix, e_iy, e_ipsi] (..., 3) [m, m, rad]
    offset : lambda_i^d (..., 2) [m]
    v_leader_body : leader's body-frame velocity [v_Lx, v_Ly] (..., 2) [m/s], (5.4)-(5.5)
    psidot_leader : leader's yaw rate psi_L' (...) [rad/s]
    yaw_offset : heading offset delta_i [rad] (0 in the thesis); B uses the relative heading e_ipsi + delta_i

    (5.23) A = [-(lambda_iy^d - e_iy) psi_L' + v_Lx,  (lambda_ix^d - e_ix) psi_L' + v_Ly,  -psi_L']
    (5.24) B = [[-cos e_ipsi, sin e_ipsi, 0], [-sin e_ipsi, -cos e_ipsi, 0], [0, 0, 1]]
    """
    e = np.asarray(e, float)
    lam_d = np.asarray(offset, float)
    vl = np.asarray(v_leader_body, float)
    w = np.asarray(psidot_leader, float)
    a = np.stack(np.broadcast_arrays(
        -(lam_d[..., 1] - e[..., E.EY]) * w + vl[..., 0],        # (5.23) row 1
        (lam_d[..., 0] - e[..., E.EX]) * w + vl[..., 1],         #        row 2
        -w), axis=-1)                                            #        row 3
    rel = e[..., E.EPSI] + np.asarray(yaw_offset, float)
    c, s = np.cos(rel), np.sin(rel)
    b = np.zeros(c.shape + (3, 3))
    b[..., 0, 0], b[..., 0, 1] = -c, s                           # (5.24)
    b[..., 1, 0], b[..., 1, 1] = -s, -c
    b[..., 2, 2] = 1.0
    return a, b


def error_model_B_inverse(e, yaw_offset=0.0) -> np.ndarray:
    """Closed-form inverse of B_i(e_i) (5.24), shape (..., 3, 3).

    The x-y block of B is minus a rotation by the relative heading, so its inverse is minus the transposed
    rotation; det B = 1, hence (5.25) is defined for every e_i.
    """
    rel = np.asarray(e, float)[..., E.EPSI] + np.asarray(yaw_offset, float)
    c, s = np.cos(rel), np.sin(rel)
    b_inv = np.zeros(c.shape + (3, 3))
    b_inv[..., 0, 0], b_inv[..., 0, 1] = -c, -s
    b_inv[..., 1, 0], b_inv[..., 1, 1] = s, -c
    b_inv[..., 2, 2] = 1.0
    return b_inv


def formation_velocity(e, offset, v_leader_body, psidot_leader, K=(1.0, 1.0, 1.0), yaw_offset=0.0) -> np.ndarray:
    """Lyapunov formation controller (5.25): v_i^ref = B_i^-1(e_i) (-A_i(e_i) - K_i e_i).

    Returns [v_ix^ref, v_iy^ref, psi_i'^ref] (..., 3) in [m/s] (follower BODY frame) and [rad/s].
    ``K`` is the diagonal of K_i (3,) [1/s].  With this input the error model (5.22) becomes
    de_i/dt = -K_i e_i, so V = e^T e / 2 (5.26) has dV/dt = -e^T K e < 0 (5.29).
    With e_i = 0 and psi_L' = 0 it returns the leader's body velocity and yaw rate.
    """
    k_diag = np.asarray(K, float)
    a, _ = error_model(e, offset, v_leader_body, psidot_leader, yaw_offset)
    rhs = -a - k_diag * np.asarray(e, float)
    return np.einsum("...ij,...j->...i", error_model_B_inverse(e, yaw_offset), rhs)


def lyapunov(e) -> np.ndarray:
    """Lyapunov candidate V(e_i) = e_i^T e_i / 2 of (5.26) [m^2 (rad^2 for the heading part)]."""
    e = np.asarray(e, float)
    return 0.5 * np.sum(e * e, axis=-1)


def body_velocity_reference_to_earth(v_ref, psi_follower) -> np.ndarray:
    """Earth-frame (xdot^ref, ydot^ref) [m/s] (..., 2) of body-frame v_i^ref (..., 3) at heading psi_i [rad].

    The transform of (5.2)-(5.3) applied to the formation controller's output (end of section 5.2.1).
    """
    v = np.asarray(v_ref, float)
    xd, yd = body_to_earth(v[..., V.VX], v[..., V.VY], psi_follower)
    return np.stack([xd, yd], axis=-1)


# --- formation geometry -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class FormationGeometry:
    """Desired formation: one offset per follower, heading offsets and the formation gains K_i.

    Attributes
    ----------
    offsets : lambda_i^d = (lambda_ix^d, lambda_iy^d) [m] per follower, in the leader's body frame (5.14)-(5.15)
    yaw_offsets : heading offsets delta_i = psi_i - psi_L at rest [rad] per follower (thesis: 0); ``None`` -> zeros
    K : diagonal of K_i = diag(K_ix, K_iy, K_ipsi) [1/s] of (5.25): either 3 values shared by all followers
        (thesis: (1, 1, 1)) or one triple per follower
    min_separation : smallest allowed distance between two desired positions, the leader's (0, 0) included [m];
        the default only forbids putting two agents on the same point

    Any number >= 1 of followers is allowed.  Invalid input raises ``ValueError`` naming the field.
    """

    offsets: tuple = ((-2.0, -2.0), (-2.0, 2.0))
    yaw_offsets: tuple | None = None
    K: tuple = (1.0, 1.0, 1.0)
    min_separation: float = 1e-6

    def __post_init__(self) -> None:
        try:
            off = np.asarray(self.offsets, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"FormationGeometry.offsets must be a list of (x, y) pairs, got {self.offsets!r}") from exc
        if off.ndim != 2 or off.shape[1] != 2:
            raise ValueError(f"FormationGeometry.offsets must have shape (n_followers, 2), got {self.offsets!r}")
        if off.shape[0] < 1:
            raise ValueError("FormationGeometry.offsets must hold at least one follower, got none")
        finite_array("FormationGeometry.offsets", off)
        sep = non_negative("FormationGeometry.min_separation", self.min_separation)
        sep = max(sep, 1e-12)
        n = off.shape[0]
        for i in range(n):
            if np.hypot(*off[i]) < sep:
                raise ValueError(f"FormationGeometry.offsets[{i}] = {tuple(off[i])} puts follower {i} on the "
                                 f"leader's spot (0, 0) (min_separation = {self.min_separation} m)")
            for j in range(i):
                if np.hypot(*(off[i] - off[j])) < sep:
                    raise ValueError(f"FormationGeometry.offsets[{j}] = {tuple(off[j])} and offsets[{i}] = "
                                     f"{tuple(off[i])} put two followers on the same point "
                                     f"(min_separation = {self.min_separation} m)")
        if self.yaw_offsets is None:
            yaw = np.zeros(n)
        else:
            yaw = finite_array("FormationGeometry.yaw_offsets", self.yaw_offsets)
            if yaw.shape != (n,):
                raise ValueError(f"FormationGeometry.yaw_offsets must have one entry per follower ({n}), "
                                 f"got {self.yaw_offsets!r}")
            if np.any(np.abs(yaw) >= np.pi):
                raise ValueError(f"FormationGeometry.yaw_offsets must lie in (-pi, pi), got {self.yaw_offsets!r}")
        k = finite_array("FormationGeometry.K", self.K)
        if k.shape not in ((3,), (n, 3)):
            raise ValueError(f"FormationGeometry.K must have 3 entries (diag(K_x, K_y, K_psi)) or shape "
                             f"({n}, 3), got {self.K!r}")
        if np.any(k <= 0):
            raise ValueError(f"FormationGeometry.K must be positive definite (all diagonal entries > 0), "
                             f"got {self.K!r}")
        object.__setattr__(self, "offsets", tuple(tuple(float(v) for v in row) for row in off))
        object.__setattr__(self, "yaw_offsets", tuple(float(v) for v in yaw))
        object.__setattr__(self, "K", tuple(float(v) for v in k) if k.ndim == 1
                           else tuple(tuple(float(v) for v in row) for row in k))

    @classmethod
    def thesis_v_shape(cls) -> "FormationGeometry":
        """The 'V' of section 5.3: lambda^d = (-2, -2) and (-2, 2) m, zero heading offsets, K = diag(1, 1, 1)."""
        return cls(offsets=((-2.0, -2.0), (-2.0, 2.0)), yaw_offsets=(0.0, 0.0), K=(1.0, 1.0, 1.0))

    @property
    def n_followers(self) -> int:
        return len(self.offsets)

    @property
    def offsets_array(self) -> np.ndarray:
        """lambda^d of every follower, shape (n_followers, 2) [m]."""
        return np.array(self.offsets, dtype=float)

    @property
    def yaw_offsets_array(self) -> np.ndarray:
        """delta_i of every follower, shape (n_followers,) [rad]."""
        return np.array(self.yaw_offsets, dtype=float)

    @property
    def K_array(self) -> np.ndarray:
        """diag(K_i) of every follower, shape (n_followers, 3) [1/s]."""
        k = np.array(self.K, dtype=float)
        return np.broadcast_to(k, (self.n_followers, 3)).copy() if k.ndim == 1 else k

    @property
    def desired_distances(self) -> np.ndarray:
        """|lambda_i^d| [m] per follower (thesis: 2 sqrt 2 for both)."""
        return np.hypot(self.offsets_array[:, 0], self.offsets_array[:, 1])
