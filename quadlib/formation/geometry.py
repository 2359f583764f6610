"""Leader-follower formation kinematics and the Lyapunov formation controller of thesis section 5.2,
extended to 3D and to time-varying offsets.

The thesis's model is planar kinematics in the x-y plane (it decouples the vertical subsystem): the
followers fly at the leader's altitude and keep a constant offset ``lambda_i^d`` expressed in the LEADER's
body frame (heading psi_L), plus a constant heading offset.  Every function below keeps that model exactly
when it is given planar (x, y) offsets, and switches to our 3D extension when it is given (x, y, z) offsets.

Relative kinematics and errors
    (5.2)-(5.5)   earth <-> body velocity transforms (:func:`body_to_earth`, :func:`earth_to_body`);
    (5.6)-(5.7)   follower position in the leader's body frame, lambda_i (:func:`relative_position`);
    (5.14)-(5.16) formation errors e_i = [e_ix, e_iy, e_ipsi] (:func:`formation_error`);
    (5.22)-(5.24) formation error model de_i/dt = A_i(e_i) + B_i(e_i) v_i (:func:`error_model`);
    (5.25)        Lyapunov formation controller v_i^ref = B_i^-1 (-A_i - K_i e_i) (:func:`formation_velocity`),
                  which gives de_i/dt = -K_i e_i and V = e^T e / 2 with dV/dt = -e^T K e (5.26)-(5.29).

Beyond the thesis (issue 15; the thesis names 3D and other shapes as future work)
    * 3D offsets lambda_i^d = (x, y, z) in the leader's HEADING frame: the (x, y) part is rotated by psi_L as in
      (5.6)-(5.7), (5.64); the z part is not rotated (the leader's roll and pitch do not tilt the formation),
      lambda_iz = z_i - z_L.  The error gets a vertical channel APPENDED, e_i = [e_ix, e_iy, e_ipsi, e_iz] with
      e_iz = lambda_iz^d - lambda_iz, so the thesis's planar error is its first three entries unchanged; the
      velocity becomes v_i = [v_ix, v_iy, psi_i', zdot_i] and K_i = diag(K_ix, K_iy, K_ipsi, K_iz).
    * Time-varying offsets lambda_i^d(t) (:mod:`quadlib.formation.schedule`): their rate d lambda_i^d/dt enters
      A_i as a feed-forward; see :func:`error_model` for the derivation.  With it (5.25) still gives
      de_i/dt = -K_i e_i, so the Lyapunov argument (5.26)-(5.29) holds unchanged.

Prediction-based reference generation (the thesis's contribution, section 5.2.3.6)
    (5.60)-(5.64) :func:`quadlib.formation.references.follower_reference_horizon` turns the leader's NMPC state
    prediction P_{L,X}(k) into a full 12-state follower reference horizon; the baseline
    :func:`quadlib.formation.references.naive_leader_prediction` holds the leader's CURRENT state constant.

Choices where the thesis is silent or ambiguous (all documented again where they are made):

* Yaw offset.  The thesis only uses psi_i - psi_L = 0.  We allow a constant offset ``delta_i`` and define
  e_ipsi = wrap(psi_i - psi_L - delta_i) (generalising (5.16)); the rotation in (5.17)-(5.18) is then by the
  true relative heading psi_i - psi_L = e_ipsi + delta_i, so B_i uses cos/sin(e_ipsi + delta_i).  For
  delta_i = 0 everything is exactly (5.16)-(5.24).
* psi_L' in (5.19)-(5.23) is the leader's Euler-angle rate taken from its state through (3.19)
  (:func:`quadlib.vehicle.model.euler_rates`, its last row), not its body rate r.
* In (5.62) v_i(k+j) is "the follower's velocity", unknown over the horizon.  We use the reference velocity
  v_i^ref(k+j) of (5.63) itself, i.e. we assume the follower tracks its reference, so the rolled error obeys
  the discretised closed loop e(k+j+1) = (I - T K) e(k+j).
* Follower heading over the horizon (needed to bring v_i^ref back to the earth frame, (5.2)-(5.3)):
  psi_i(k+j) = psi_L(k+j) + delta_i + e_ipsi(k+j), consistent with the rolled error.
* The 12-state follower reference: x, y from (5.64); xdot, ydot from (5.63) in the earth frame; z, zdot are the
  leader's predicted altitude and climb rate ("followers fly at the leader's altitude") for planar offsets,
  and z = z_L + lambda_iz^d, zdot = the vertical channel's v_iz^ref for 3D offsets; psi = psi_L + delta_i;
  phi = theta = p = q = 0 and r = psi_i'^ref.  Zero roll/pitch is justified because the chapter-5 helix needs
  |phi|, |theta| < 0.003 rad; with zero roll/pitch, (3.20) gives psi' = r, so r carries the yaw-rate reference.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from quadlib.core.validate import finite_array, non_negative
from quadlib.formation.schedule import ShapeSchedule
from quadlib.formation.shapes import as_offsets_3d, check_separation
from quadlib.vehicle.model import State, euler_yaw_rate, wrap_to_pi


class FormationErrorIndex(IntEnum):
    """Indices of the formation error e_i = [e_ix, e_iy, e_ipsi] of (5.14)-(5.16) ([m], [m], [rad]) and of its
    vertical channel e_iz [m] (index 3, present only for 3D offsets; our extension)."""

    EX = 0
    EY = 1
    EPSI = 2
    EZ = 3


class BodyVelocityIndex(IntEnum):
    """Indices of v_i = [v_ix, v_iy, psi_i'] of (5.22) ([m/s] body frame, [m/s], [rad/s]) and of the climb rate
    zdot_i [m/s] (index 3, present only for 3D offsets; our extension)."""

    VX = 0
    VY = 1
    PSIDOT = 2
    VZ = 3


#: Length of the thesis's planar error (5.14)-(5.16) and of the 3D error with its vertical channel.
N_ERRORS = 3
N_ERRORS_3D = 4
E = FormationErrorIndex
V = BodyVelocityIndex


def _offset_dim(name: str, offset: np.ndarray) -> int:
    """2 for planar (x, y) offsets, 3 for (x, y, z) offsets; anything else is a ``ValueError``."""
    if offset.ndim < 1 or offset.shape[-1] not in (2, 3):
        raise ValueError(f"{name} must end in 2 (x, y) or 3 (x, y, z) coordinates [m], got shape {offset.shape}")
    return offset.shape[-1]


def _join(*parts: np.ndarray) -> np.ndarray:
    """Concatenate along the last axis after broadcasting the leading axes only."""
    lead = np.broadcast_shapes(*(p.shape[:-1] for p in parts))
    return np.concatenate([np.broadcast_to(p, lead + p.shape[-1:]) for p in parts], axis=-1)


def _check_last(name: str, value: np.ndarray, size: int, dim: int) -> None:
    if value.shape[-1:] != (size,):
        raise ValueError(f"{name} must end in {size} entries for {dim}-coordinate offsets, got shape {value.shape}")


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


def relative_position(x_leader, x_follower, dim: int = 2) -> np.ndarray:
    """lambda_i [m]: the follower's position in the leader's body (heading) frame, shape (..., dim).

    (5.6) lambda_ix = -(x_L - x_i) cos psi_L - (y_L - y_i) sin psi_L,
    (5.7) lambda_iy =  (x_L - x_i) sin psi_L - (y_L - y_i) cos psi_L;
    ``dim = 3`` appends lambda_iz = z_i - z_L (the heading frame is rotated by yaw only).
    ``x_leader``, ``x_follower``: 12-states (..., 12), broadcast against each other.
    """
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 (x, y) or 3 (x, y, z), got {dim!r}")
    xl, xf = np.asarray(x_leader, float), np.asarray(x_follower, float)
    dx = xl[..., State.X] - xf[..., State.X]
    dy = xl[..., State.Y] - xf[..., State.Y]
    psi_l = xl[..., State.PSI]
    c, s = np.cos(psi_l), np.sin(psi_l)
    rows = [-dx * c - dy * s, dx * s - dy * c]
    if dim == 3:
        rows.append(xf[..., State.Z] - xl[..., State.Z])
    return np.stack(rows, axis=-1)


def leader_motion(x_leader) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Leader's body-frame velocities (v_Lx, v_Ly) [m/s] by (5.4)-(5.5) and Euler yaw rate psi_L' [rad/s].

    psi_L' is the Euler-angle rate of (3.19) computed from the leader's state (p, q, r, phi, theta).
    """
    xl = np.asarray(x_leader, float)
    v_lx, v_ly = earth_to_body(xl[..., State.XDOT], xl[..., State.YDOT], xl[..., State.PSI])
    return v_lx, v_ly, euler_yaw_rate(xl)


def leader_velocity(x_leader, dim: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The leader's velocity as the error model takes it: ``(v_L, psi_L')`` with v_L = [v_Lx, v_Ly] (5.4)-(5.5)
    for ``dim = 2`` or [v_Lx, v_Ly, zdot_L] for ``dim = 3``, shape (..., dim) [m/s], and psi_L' (...) [rad/s]."""
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 (x, y) or 3 (x, y, z), got {dim!r}")
    v_lx, v_ly, psidot = leader_motion(x_leader)
    rows = [v_lx, v_ly] if dim == 2 else [v_lx, v_ly, np.asarray(x_leader, float)[..., State.ZDOT]]
    return np.stack(rows, axis=-1), psidot


def formation_error(x_leader, x_follower, offset, yaw_offset=0.0) -> np.ndarray:
    """Formation errors e_i = [e_ix, e_iy, e_ipsi(, e_iz)] ([m], [m], [rad](, [m])), shape (..., 3) or (..., 4).

    (5.14) e_ix = lambda_ix^d - lambda_ix;  (5.15) e_iy = lambda_iy^d - lambda_iy;
    (5.16) e_ipsi = psi_i - psi_L, generalised to wrap(psi_i - psi_L - delta_i) for a heading offset delta_i;
    for 3D offsets also e_iz = lambda_iz^d - (z_i - z_L) (our vertical channel).
    ``offset`` is lambda_i^d (..., 2) or (..., 3) [m] in the leader's heading frame, ``yaw_offset`` delta_i [rad].
    """
    lam_d = np.asarray(offset, float)
    dim = _offset_dim("offset", lam_d)
    lam = relative_position(x_leader, x_follower, dim)
    xl, xf = np.asarray(x_leader, float), np.asarray(x_follower, float)
    e_psi = wrap_to_pi(xf[..., State.PSI] - xl[..., State.PSI] - np.asarray(yaw_offset, float))
    if dim == 2:
        return np.concatenate([lam_d - lam, e_psi[..., None]], axis=-1)
    return _join(lam_d[..., :2] - lam[..., :2], e_psi[..., None], lam_d[..., 2:] - lam[..., 2:])


def desired_position(x_leader, offset) -> np.ndarray:
    """Desired follower position [m] = leader position + R(psi_L) lambda_i^d, eq. (5.64).

    ``x_leader`` (..., 12), ``offset`` (..., 2) -> [x_i^d, y_i^d] (..., 2); ``offset`` (..., 3) ->
    [x_i^d, y_i^d, z_L + lambda_iz^d] (..., 3) (z is not rotated: yaw-only heading frame).
    """
    xl = np.asarray(x_leader, float)
    lam_d = np.asarray(offset, float)
    dim = _offset_dim("offset", lam_d)
    dx, dy = body_to_earth(lam_d[..., 0], lam_d[..., 1], xl[..., State.PSI])
    rows = [xl[..., State.X] + dx, xl[..., State.Y] + dy]
    if dim == 3:
        rows.append(xl[..., State.Z] + lam_d[..., 2])
    return np.stack(rows, axis=-1)


# --- (5.22)-(5.29): error model and Lyapunov controller -------------------------------------------------

def error_model(e, offset, v_leader_body, psidot_leader, yaw_offset=0.0,
                offset_rate=None) -> tuple[np.ndarray, np.ndarray]:
    """A_i(e_i) (..., n) and B_i(e_i) (..., n, n) of the formation error model (5.22), n = 3 (planar) or 4 (3D).

    Parameters
    ----------
    e : formation errors [e_ix, e_iy, e_ipsi] (..., 3) [m, m, rad], or with e_iz appended (..., 4) for 3D offsets
    offset : lambda_i^d (..., 2) or (..., 3) [m]
    v_leader_body : the leader's body-frame velocity [v_Lx, v_Ly] (..., 2) [m/s] of (5.4)-(5.5), with the climb
        rate zdot_L appended (..., 3) for 3D offsets (:func:`leader_velocity`)
    psidot_leader : leader's yaw rate psi_L' (...) [rad/s]
    yaw_offset : heading offset delta_i [rad] (0 in the thesis); B uses the relative heading e_ipsi + delta_i
    offset_rate : d lambda_i^d/dt, same shape as ``offset`` [m/s]; ``None`` = constant offsets (the thesis)

    The thesis (constant offsets):

    (5.23) A = [-(lambda_iy^d - e_iy) psi_L' + v_Lx,  (lambda_ix^d - e_ix) psi_L' + v_Ly,  -psi_L']
    (5.24) B = [[-cos e_ipsi, sin e_ipsi, 0], [-sin e_ipsi, -cos e_ipsi, 0], [0, 0, 1]]

    Our extension.  With time-varying offsets, e = lambda^d(t) - lambda gives de/dt = d lambda^d/dt - d lambda/dt;
    the relative kinematics (5.17)-(5.21) of d lambda/dt do not involve lambda^d (it enters (5.23) only through
    lambda = lambda^d - e), so the one change is an added feed-forward row.  The vertical channel
    e_iz = lambda_iz^d - (z_i - z_L) has de_iz/dt = d lambda_iz^d/dt + zdot_L - zdot_i.  Together, with
    v_i = [v_ix, v_iy, psi_i', zdot_i]:

        A = [d lambda_ix^d/dt - (lambda_iy^d - e_iy) psi_L' + v_Lx,
             d lambda_iy^d/dt + (lambda_ix^d - e_ix) psi_L' + v_Ly,
             -psi_L',
             d lambda_iz^d/dt + zdot_L]
        B = blockdiag(B of (5.24), -1)

    For planar offsets the first three rows are returned; ``offset_rate = None`` is exactly (5.23).
    """
    e = np.asarray(e, float)
    a = _drift(e, offset, v_leader_body, psidot_leader, offset_rate)
    dim = a.shape[-1] - 1
    rel = e[..., E.EPSI] + np.asarray(yaw_offset, float)
    c, s = np.cos(rel), np.sin(rel)
    b = np.zeros(c.shape + (dim + 1, dim + 1))
    b[..., 0, 0], b[..., 0, 1] = -c, s                           # (5.24)
    b[..., 1, 0], b[..., 1, 1] = -s, -c
    b[..., 2, 2] = 1.0
    if dim == 3:
        b[..., 3, 3] = -1.0
    return a, b


def _drift(e: np.ndarray, offset, v_leader_body, psidot_leader, offset_rate) -> np.ndarray:
    """A_i(e_i) of :func:`error_model` (validated shapes), (..., 3) planar or (..., 4) 3D."""
    lam_d = np.asarray(offset, float)
    dim = _offset_dim("offset", lam_d)
    vl = np.asarray(v_leader_body, float)
    _check_last("e", e, dim + 1, dim)
    _check_last("v_leader_body", vl, dim, dim)
    w = np.asarray(psidot_leader, float)
    rows = [-(lam_d[..., 1] - e[..., E.EY]) * w + vl[..., 0],   # (5.23) row 1
            (lam_d[..., 0] - e[..., E.EX]) * w + vl[..., 1],    #        row 2
            -w]                                                 #        row 3
    if dim == 3:
        rows.append(vl[..., 2])                                 # vertical channel
    if offset_rate is not None:
        rate = np.asarray(offset_rate, float)
        _check_last("offset_rate", rate, dim, dim)
        rows[0], rows[1] = rows[0] + rate[..., 0], rows[1] + rate[..., 1]   # feed-forward d lambda^d/dt
        if dim == 3:
            rows[3] = rows[3] + rate[..., 2]
    return np.stack(np.broadcast_arrays(*rows), axis=-1)


def error_model_B_inverse(e, yaw_offset=0.0) -> np.ndarray:
    """Closed-form inverse of B_i(e_i) (5.24), shape (..., 3, 3), or (..., 4, 4) for a 3D error (..., 4).

    The x-y block of B is minus a rotation by the relative heading, so its inverse is minus the transposed
    rotation; det B = 1 (planar) or -1 (3D), hence (5.25) is defined for every e_i.
    """
    e = np.asarray(e, float)
    n = e.shape[-1]
    if n not in (N_ERRORS, N_ERRORS_3D):
        raise ValueError(f"e must end in {N_ERRORS} (planar) or {N_ERRORS_3D} (3D) entries, got shape {e.shape}")
    rel = e[..., E.EPSI] + np.asarray(yaw_offset, float)
    c, s = np.cos(rel), np.sin(rel)
    b_inv = np.zeros(c.shape + (n, n))
    b_inv[..., 0, 0], b_inv[..., 0, 1] = -c, -s
    b_inv[..., 1, 0], b_inv[..., 1, 1] = s, -c
    b_inv[..., 2, 2] = 1.0
    if n == N_ERRORS_3D:
        b_inv[..., 3, 3] = -1.0
    return b_inv


def formation_velocity(e, offset, v_leader_body, psidot_leader, K=None, yaw_offset=0.0,
                       offset_rate=None) -> np.ndarray:
    """Lyapunov formation controller (5.25): v_i^ref = B_i^-1(e_i) (-A_i(e_i) - K_i e_i).

    Returns [v_ix^ref, v_iy^ref, psi_i'^ref] (..., 3) in [m/s] (follower BODY frame) and [rad/s]; for 3D offsets
    also v_iz^ref = zdot_L + d lambda_iz^d/dt + K_iz e_iz [m/s] (..., 4).  ``K`` is the diagonal of K_i [1/s]:
    (K_x, K_y, K_psi) for planar offsets, (K_x, K_y, K_psi, K_z) for 3D ones; ``None`` = all ones (the thesis).
    ``offset_rate`` d lambda_i^d/dt [m/s] is the feed-forward of time-varying offsets (see :func:`error_model`).
    With this input the error model becomes de_i/dt = -K_i e_i, so V = e^T e / 2 (5.26) has
    dV/dt = -e^T K e < 0 (5.29), for constant and time-varying offsets, planar and 3D.
    With e_i = 0, psi_L' = 0 and constant offsets it returns the leader's body velocity and yaw rate.
    """
    e = np.asarray(e, float)
    k_diag = np.ones(e.shape[-1]) if K is None else np.asarray(K, float)
    a = _drift(e, offset, v_leader_body, psidot_leader, offset_rate)                 # A_i(e_i) of (5.23)
    _check_last("K", k_diag, e.shape[-1], np.shape(offset)[-1])
    rhs = -a - k_diag * e
    if e.shape[-1] == N_ERRORS:
        return np.einsum("...ij,...j->...i", error_model_B_inverse(e, yaw_offset), rhs)
    planar = np.einsum("...ij,...j->...i", error_model_B_inverse(e[..., :N_ERRORS], yaw_offset), rhs[..., :N_ERRORS])
    return _join(planar, -rhs[..., N_ERRORS:])                                      # B_zz^-1 = -1


def lyapunov(e) -> np.ndarray:
    """Lyapunov candidate V(e_i) = e_i^T e_i / 2 of (5.26) [m^2 (rad^2 for the heading part)], any error length."""
    e = np.asarray(e, float)
    return 0.5 * np.sum(e * e, axis=-1)


def body_velocity_reference_to_earth(v_ref, psi_follower) -> np.ndarray:
    """Earth-frame (xdot^ref, ydot^ref) [m/s] (..., 2) of body-frame v_i^ref (..., 3) at heading psi_i [rad];
    for a 3D v_i^ref (..., 4) also zdot^ref = v_iz^ref (..., 3).

    The transform of (5.2)-(5.3) applied to the formation controller's output (end of section 5.2.1).
    """
    v = np.asarray(v_ref, float)
    xd, yd = body_to_earth(v[..., V.VX], v[..., V.VY], psi_follower)
    if v.shape[-1] == N_ERRORS_3D:
        return np.stack(np.broadcast_arrays(xd, yd, v[..., V.VZ]), axis=-1)
    return np.stack([xd, yd], axis=-1)


# --- formation geometry -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class FormationGeometry:
    """Desired formation: one offset per follower (constant, or from a shape schedule), heading offsets and the
    formation gains K_i.

    Attributes
    ----------
    offsets : lambda_i^d per follower [m] in the leader's heading frame: (x, y) pairs -- the thesis's planar model
        (5.14)-(5.15), followers at the leader's altitude -- or (x, y, z) triples (our 3D extension with the
        vertical channel).  ``None`` -> the thesis V, or the schedule's first shape when ``schedule`` is given
    yaw_offsets : heading offsets delta_i = psi_i - psi_L at rest [rad] per follower (thesis: 0); ``None`` -> zeros
    K : diagonal of K_i = diag(K_ix, K_iy, K_ipsi) [1/s] of (5.25): either 3 values shared by all followers
        (thesis: (1, 1, 1)) or one triple per follower
    min_separation : smallest allowed distance between two desired positions, the leader's (0, 0, 0) included
        [m].  ``None`` -> 1e-6 m for constant offsets (only forbids two agents on the same point) and the
        schedule's own ``min_separation`` with a schedule (given here, the schedule is re-checked with it)
    K_z : gain K_iz [1/s] of the vertical channel (our extension), one value or one per follower; used with 3D
        offsets or a schedule (planar offsets have no vertical channel, :attr:`K_array_3d` still carries it)
    schedule : a :class:`quadlib.formation.schedule.ShapeSchedule` for time-varying 3D offsets; then
        ``offsets`` must be ``None`` and :meth:`desired_offsets` follows the schedule

    Any number >= 1 of followers is allowed.  Invalid input raises ``ValueError`` naming the field.
    """

    offsets: tuple | None = None
    yaw_offsets: tuple | None = None
    K: tuple = (1.0, 1.0, 1.0)
    min_separation: float | None = None
    K_z: float | tuple = 1.0
    schedule: ShapeSchedule | None = None

    def __post_init__(self) -> None:
        if self.schedule is not None:
            if not isinstance(self.schedule, ShapeSchedule):
                raise ValueError(f"FormationGeometry.schedule must be a ShapeSchedule or None, "
                                 f"got {type(self.schedule).__name__}")
            if self.offsets is not None:
                raise ValueError("FormationGeometry: give either offsets or a schedule, not both (with a schedule "
                                 "the offsets are its first shape)")
            off = self.schedule.phase_offsets[0]
            if self.min_separation is None:
                sep = self.schedule.min_separation
            else:
                sep = non_negative("FormationGeometry.min_separation", self.min_separation)
                self.schedule.check_separation(max(sep, 1e-12))
        else:
            off = ((-2.0, -2.0), (-2.0, 2.0)) if self.offsets is None else self.offsets
            as_offsets_3d("FormationGeometry.offsets", off)
            off = np.asarray(off, dtype=float)
            sep = 1e-6 if self.min_separation is None else non_negative("FormationGeometry.min_separation",
                                                                          self.min_separation)
            check_separation("offsets", off, max(sep, 1e-12), where="FormationGeometry.")
        n = off.shape[0]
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
        k_z = finite_array("FormationGeometry.K_z", self.K_z)
        if k_z.shape not in ((), (n,)) or np.any(k_z <= 0):
            raise ValueError(f"FormationGeometry.K_z must be one positive value or {n} (one per follower) "
                             f"[1/s], got {self.K_z!r}")
        object.__setattr__(self, "offsets", tuple(tuple(float(v) for v in row) for row in off))
        object.__setattr__(self, "min_separation", float(sep))
        object.__setattr__(self, "yaw_offsets", tuple(float(v) for v in yaw))
        object.__setattr__(self, "K", tuple(float(v) for v in k) if k.ndim == 1
                           else tuple(tuple(float(v) for v in row) for row in k))
        object.__setattr__(self, "K_z", float(k_z) if k_z.ndim == 0 else tuple(float(v) for v in k_z))

    @classmethod
    def thesis_v_shape(cls) -> "FormationGeometry":
        """The 'V' of section 5.3: lambda^d = (-2, -2) and (-2, 2) m, zero heading offsets, K = diag(1, 1, 1)."""
        return cls(offsets=((-2.0, -2.0), (-2.0, 2.0)), yaw_offsets=(0.0, 0.0), K=(1.0, 1.0, 1.0))

    @property
    def n_followers(self) -> int:
        return len(self.offsets)

    @property
    def planar(self) -> bool:
        """True for the thesis's planar model ((x, y) offsets, no schedule): errors have 3 entries, not 4."""
        return self.schedule is None and len(self.offsets[0]) == 2

    @property
    def n_errors(self) -> int:
        """Length of each follower's error e_i: 3 (planar, (5.14)-(5.16)) or 4 (with the vertical channel)."""
        return N_ERRORS if self.planar else N_ERRORS_3D

    @property
    def offsets_array(self) -> np.ndarray:
        """lambda^d of every follower as given, shape (n_followers, 2) or (n_followers, 3) [m]; with a schedule
        its first shape (n_followers, 3)."""
        return np.array(self.offsets, dtype=float)

    @property
    def offsets_3d(self) -> np.ndarray:
        """lambda^d of every follower with z = 0 for planar offsets, shape (n_followers, 3) [m]."""
        return as_offsets_3d("FormationGeometry.offsets", self.offsets)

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
    def K_array_3d(self) -> np.ndarray:
        """diag(K_x, K_y, K_psi, K_z) of every follower, shape (n_followers, 4) [1/s] (error order of e_i)."""
        k_z = np.broadcast_to(np.array(self.K_z, dtype=float), (self.n_followers,))
        return np.column_stack([self.K_array, k_z])

    @property
    def error_gains(self) -> np.ndarray:
        """The K_i that matches e_i: :attr:`K_array` (planar) or :attr:`K_array_3d`, shape (n_followers, n_errors)."""
        return self.K_array if self.planar else self.K_array_3d

    @property
    def desired_distances(self) -> np.ndarray:
        """|lambda_i^d| [m] per follower (thesis: 2 sqrt 2 for both); with a schedule, of its first shape."""
        off = self.offsets_array
        d = np.hypot(off[:, 0], off[:, 1])
        return d if off.shape[1] == 2 else np.hypot(d, off[:, 2])

    def desired_offsets(self, t) -> tuple[np.ndarray, np.ndarray]:
        """lambda_i^d(t) [m] and d lambda_i^d/dt [m/s] of every follower at the times ``t`` [s] (any shape).

        Each of shape t.shape + (n_followers, d) with d = 2 (planar) or 3: the constant offsets and zero rates,
        or the schedule's offsets and rates (:meth:`ShapeSchedule.evaluate`).  Over an NMPC horizon pass
        ``t_k + T * arange(N + 1)`` (the offsets at t + jT of (5.64)).
        """
        if self.schedule is not None:
            offsets, rates, _ = self.schedule.evaluate(t)
            return offsets, rates
        t = finite_array("FormationGeometry.desired_offsets: t", t)
        offsets = np.broadcast_to(self.offsets_array, t.shape + self.offsets_array.shape).copy()
        return offsets, np.zeros_like(offsets)
