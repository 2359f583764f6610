"""Prediction-based follower references, thesis section 5.2.3.6, eqs. (5.60)-(5.64) -- the thesis's contribution.

:func:`follower_reference_horizon` turns the leader's NMPC state prediction P_{L,X}(k) into a full 12-state
follower reference horizon; :func:`naive_leader_prediction` is the baseline that holds the leader's CURRENT
state constant over the horizon; :func:`pd_follower_reference` is the one-instant command of a PD follower.
Both take planar (x, y) offsets (the thesis) or 3D (x, y, z) offsets, constant or time-varying with their rates
(a :class:`quadlib.formation.schedule.ShapeSchedule` evaluated at t + jT over the horizon).
The modelling choices (follower velocity over the horizon, heading, the 12-state reference) are listed in
:mod:`quadlib.formation.geometry`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadlib.core.validate import finite_array, finite_scalar, positive
from quadlib.formation.geometry import (
    E,
    V,
    body_velocity_reference_to_earth,
    desired_position,
    formation_error,
    formation_velocity,
    leader_velocity,
)
from quadlib.vehicle.model import N_STATES, State

# --- (5.60)-(5.64): prediction-based follower references ------------------------------------------------

@dataclass
class ReferenceHorizon:
    """A follower's reference over the NMPC horizon j = 0..N, built from a leader state horizon.

    Attributes
    ----------
    states : X_i^ref(k+j), shape (N+1, 12), order of (3.24) -- the reference matrix R_{i,X}(k) of (5.51)
    v_body : v_i^ref(k+j) = [v_ix, v_iy, psi_i'] of (5.63), shape (N+1, 3) [m/s, m/s, rad/s]; for 3D offsets
        with v_iz^ref [m/s] appended, (N+1, 4)
    errors : rolled formation errors e_i(k+j) of (5.62), shape (N+1, 3) [m, m, rad]; for 3D offsets with e_iz
        [m] appended, (N+1, 4)
    """

    states: np.ndarray
    v_body: np.ndarray
    errors: np.ndarray


def naive_leader_prediction(x_leader, horizon: int) -> np.ndarray:
    """The NAIVE leader 'prediction': the leader's current state held constant, shape (N+1, 12).

    Baseline for :func:`follower_reference_horizon` when no leader prediction is used.
    """
    xl = finite_array("x_leader", x_leader, (N_STATES,))
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
    return np.tile(xl, (int(horizon) + 1, 1))


def _offsets_and_gains(offset, offset_rate, K, n1: int | None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Validated lambda^d, its rate and diag(K) for planar or 3D offsets, constant or one per horizon step."""
    lam_d = finite_array("offset", offset)
    shapes = ((2,), (3,)) if n1 is None else ((2,), (3,), (n1, 2), (n1, 3))
    if lam_d.shape not in shapes:
        raise ValueError(f"offset must have shape {' or '.join(map(str, shapes))} ((x, y) or (x, y, z) [m]"
                         f"{'' if n1 is None else ', constant or one per horizon step'}), got shape {lam_d.shape}")
    dim = lam_d.shape[-1]
    rate = None
    if offset_rate is not None:
        rate = finite_array("offset_rate", offset_rate)
        if rate.shape != lam_d.shape:
            raise ValueError(f"offset_rate must have the shape of offset {lam_d.shape}, got shape {rate.shape}")
    k_diag = np.ones(dim + 1) if K is None else finite_array("K", K)
    if k_diag.shape != (dim + 1,):
        raise ValueError(f"K must have {dim + 1} entries for {dim}-coordinate offsets (diag(K_x, K_y, K_psi"
                         f"{', K_z' if dim == 3 else ''})), got {K!r}")
    if np.any(k_diag <= 0):
        raise ValueError(f"K must have positive entries, got {K!r}")
    return lam_d, rate, k_diag


def follower_reference_horizon(leader_prediction, x_follower, offset, dt: float, K=None,
                               yaw_offset: float = 0.0, offset_rate=None) -> ReferenceHorizon:
    """Follower reference horizon from the leader's predicted states, section 5.2.3.6.

    Parameters
    ----------
    leader_prediction : P_{L,X}(k) of (5.60), shape (N+1, 12) -- the leader NMPC's predicted states, or
        :func:`naive_leader_prediction` for the naive scheme
    x_follower : the follower's current (estimated) state (12,); only x, y, psi (and z for 3D offsets) enter e_i(k)
    offset : lambda_i^d [m]: (2,) planar (the thesis) or (3,) 3D, constant; or (N+1, 2|3), its value at
        t_k + jT for j = 0..N (a time-varying formation)
    dt : the sampling time T of (5.62) [s]
    K : diag(K_i) [1/s], (3,) planar or (4,) 3D (with K_z); ``None`` = all ones
    yaw_offset : heading offset delta_i [rad]
    offset_rate : d lambda_i^d/dt [m/s], the shape of ``offset``; ``None`` = constant offsets

    Steps
    -----
    1. (5.61) leader body velocities v_Lx, v_Ly from the predicted xdot, ydot, psi (and the climb rate zdot_L
       for 3D offsets); psi_L' from the predicted state by (3.19).
    2. e_i(k) from the leader's predicted state at j = 0 (equal to its current state: the NMPC's initial
       condition), the follower's current state and lambda^d(t_k), (5.14)-(5.16) (+ e_iz).
    3. For j = 0..N: v_i^ref(k+j) by (5.63), with the offset-rate feed-forward for time-varying offsets; then
       (5.62) e(k+j+1) = e(k+j) + T [A(e) + B(e) v(k+j)] with the follower's unknown future velocity v(k+j)
       replaced by v_i^ref(k+j) (the follower is assumed to track it), which makes the rolled error obey
       e(k+j+1) = (I - T K) e(k+j) -- also with time-varying offsets, because the feed-forward cancels their rate.
    4. Earth-frame velocity references by (5.2)-(5.3) at the follower heading psi_L + delta_i + e_ipsi(k+j).
    5. Position references by (5.64) with lambda^d(t_k + jT); z, zdot = the leader's predicted altitude and climb
       rate for planar offsets, z = z_L + lambda_iz^d (the z offset is not rotated) and zdot = v_iz^ref for 3D
       ones; psi = psi_L + delta_i; phi = theta = p = q = 0; r = psi_i'^ref (see the module docstring of
       :mod:`quadlib.formation.geometry`).
    """
    pred = finite_array("leader_prediction", leader_prediction)
    if pred.ndim != 2 or pred.shape[1] != N_STATES or pred.shape[0] < 2:
        raise ValueError(f"leader_prediction must have shape (N+1, 12) with N >= 1, got {pred.shape}")
    xf = finite_array("x_follower", x_follower, (N_STATES,))
    lam_d, rate, k_diag = _offsets_and_gains(offset, offset_rate, K, pred.shape[0])
    return _roll_out(pred, xf, lam_d, rate, k_diag, positive("dt", dt), finite_scalar("yaw_offset", yaw_offset))


def follower_reference_horizons(leader_predictions, x_followers, offsets, dt: float, K, yaw_offsets,
                                offset_rates=None) -> ReferenceHorizon:
    """:func:`follower_reference_horizon` for F followers at once (one formation's followers in one period).

    ``leader_predictions`` (F, N+1, 12) (each follower's copy of P_{L,X}(k): link faults may give one of them
    the naive prediction), ``x_followers`` (F, 12), ``offsets`` (F, 2|3) constant or (F, N+1, 2|3), ``K``
    (F, 3|4), ``yaw_offsets`` (F,), ``offset_rates`` the shape of ``offsets`` or ``None``.  Returns a
    :class:`ReferenceHorizon` whose arrays have the leading axis F; row i is exactly what
    :func:`follower_reference_horizon` gives follower i (tested).
    """
    pred = finite_array("leader_predictions", leader_predictions)
    if pred.ndim != 3 or pred.shape[2] != N_STATES or pred.shape[1] < 2:
        raise ValueError(f"leader_predictions must have shape (F, N+1, 12) with N >= 1, got {pred.shape}")
    n_f, n1 = pred.shape[:2]
    xf = finite_array("x_followers", x_followers, (n_f, N_STATES))
    lam_d = finite_array("offsets", offsets)
    if lam_d.shape not in ((n_f, 2), (n_f, 3), (n_f, n1, 2), (n_f, n1, 3)):
        raise ValueError(f"offsets must have shape (F, 2|3) or (F, N+1, 2|3) = ({n_f}, [{n1},] 2|3), "
                         f"got shape {lam_d.shape}")
    rate = None if offset_rates is None else finite_array("offset_rates", offset_rates, lam_d.shape)
    dim = lam_d.shape[-1]
    k_diag = finite_array("K", K, (n_f, dim + 1))
    if np.any(k_diag <= 0):
        raise ValueError(f"K must have positive entries, got {K!r}")
    yaw = finite_array("yaw_offsets", yaw_offsets, (n_f,))
    return _roll_out(pred, xf, lam_d, rate, k_diag, positive("dt", dt), yaw)


def _roll_out(pred, xf, lam_d, rate, k_diag, dt: float, yaw_offset) -> ReferenceHorizon:
    """Steps 1-5 of :func:`follower_reference_horizon` on validated arrays with any leading batch axes:
    ``pred`` (..., N+1, 12), ``xf`` (..., 12), ``lam_d``/``rate`` (..., d) constant or (..., N+1, d), ``k_diag``
    (..., d+1), ``yaw_offset`` (...)."""
    n1, dim = pred.shape[-2], lam_d.shape[-1]
    constant = lam_d.ndim == xf.ndim
    over_horizon = (lambda a: None if a is None else np.asarray(a)[..., None, :]) if constant else (lambda a: a)
    lam_h, rate_h = over_horizon(lam_d), over_horizon(rate)            # (..., 1 or N+1, d)
    k_h = k_diag[..., None, :]
    yaw = np.asarray(yaw_offset, float)
    yaw_h = yaw[..., None]

    v_l, psidot_l = leader_velocity(pred, dim)                                       # (5.61)
    e0 = formation_error(pred[..., 0, :], xf, lam_d if constant else lam_d[..., 0, :], yaw)   # (5.14)-(5.16)
    # (5.62) with v := v^ref of (5.63) is e(k+j+1) = e(k+j) + T (-K e(k+j)), so e(k+j) = (I - T K)^j e(k):
    # the closed form of the roll-out (tests compare it with iterating (5.62) literally)
    errors = e0[..., None, :] * (1.0 - dt * k_h) ** np.arange(n1)[:, None]
    v_body = formation_velocity(errors, lam_h, v_l, psidot_l, k_h, yaw_h, rate_h)     # (5.63), all j at once

    psi_l = pred[..., State.PSI]
    psi_f = psi_l + yaw_h + errors[..., E.EPSI]
    position = desired_position(pred, lam_h)                                         # (5.64)
    velocity = body_velocity_reference_to_earth(v_body, psi_f)                       # (5.63) -> earth
    ref = np.zeros(pred.shape)
    ref[..., State.X:State.Y + 1] = position[..., :2]
    ref[..., State.XDOT:State.YDOT + 1] = velocity[..., :2]
    if dim == 2:
        ref[..., State.Z] = pred[..., State.Z]
        ref[..., State.ZDOT] = pred[..., State.ZDOT]
    else:
        ref[..., State.Z] = position[..., 2]
        ref[..., State.ZDOT] = velocity[..., 2]
    ref[..., State.PSI] = psi_l + yaw_h
    ref[..., State.R] = v_body[..., V.PSIDOT]
    return ReferenceHorizon(states=ref, v_body=v_body, errors=errors)


def pd_follower_reference(x_leader, x_follower, offset, K=None, yaw_offset: float = 0.0,
                          offset_rate=None) -> tuple:
    """One-instant formation command for a velocity-tracking (PD) follower, section 5.2.1-5.2.2.

    Returns ``(v_ref, z_ref, zdot_ref, e)``: v_i^ref (..., 3) of (5.25) in the follower's body frame, the
    desired altitude z_ref [m] and its rate zdot_ref [m/s], and the formation error e_i (..., 3) of
    (5.14)-(5.16).  Planar offsets (the thesis): z_ref, zdot_ref are the leader's altitude and climb rate (the
    followers fly at the leader's altitude).  3D offsets: z_ref = z_L + lambda_iz^d, zdot_ref = zdot_L +
    d lambda_iz^d/dt (the exact rate of z_ref, for the follower's altitude PD (5.38)-(5.39)), and v_ref, e get
    the vertical channel's v_iz^ref = zdot_ref + K_z e_iz and e_iz appended, (..., 4).  ``offset_rate`` is
    d lambda^d/dt of a time-varying formation (``None``: constant offsets).  Broadcasts over a batch of
    followers (..., 12).
    """
    xl = np.asarray(x_leader, float)
    lam_d = np.asarray(offset, float)
    e = formation_error(xl, x_follower, lam_d, yaw_offset)
    v_l, psidot_l = leader_velocity(xl, lam_d.shape[-1])
    v_ref = formation_velocity(e, lam_d, v_l, psidot_l, K, yaw_offset, offset_rate)
    if lam_d.shape[-1] == 2:
        return v_ref, xl[..., State.Z], xl[..., State.ZDOT], e
    z_ref = xl[..., State.Z] + lam_d[..., 2]
    zdot_ref = xl[..., State.ZDOT] + (0.0 if offset_rate is None else np.asarray(offset_rate, float)[..., 2])
    return v_ref, z_ref, zdot_ref, e
