"""Prediction-based follower references, thesis section 5.2.3.6, eqs. (5.60)-(5.64) -- the thesis's contribution.

:func:`follower_reference_horizon` turns the leader's NMPC state prediction P_{L,X}(k) into a full 12-state
follower reference horizon; :func:`naive_leader_prediction` is the baseline that holds the leader's CURRENT
state constant over the horizon; :func:`pd_follower_reference` is the one-instant command of a PD follower.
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
    leader_motion,
)
from quadlib.vehicle.model import N_STATES, State

# --- (5.60)-(5.64): prediction-based follower references ------------------------------------------------

@dataclass
class ReferenceHorizon:
    """A follower's reference over the NMPC horizon j = 0..N, built from a leader state horizon.

    Attributes
    ----------
    states : X_i^ref(k+j), shape (N+1, 12), order of (3.24) -- the reference matrix R_{i,X}(k) of (5.51)
    v_body : v_i^ref(k+j) = [v_ix, v_iy, psi_i'] of (5.63), shape (N+1, 3) [m/s, m/s, rad/s]
    errors : rolled formation errors e_i(k+j) of (5.62), shape (N+1, 3) [m, m, rad]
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


def follower_reference_horizon(leader_prediction, x_follower, offset, dt: float, K=(1.0, 1.0, 1.0),
                               yaw_offset: float = 0.0) -> ReferenceHorizon:
    """Follower reference horizon from the leader's predicted states, section 5.2.3.6.

    Parameters
    ----------
    leader_prediction : P_{L,X}(k) of (5.60), shape (N+1, 12) -- the leader NMPC's predicted states, or
        :func:`naive_leader_prediction` for the naive scheme
    x_follower : the follower's current (estimated) state (12,); only x, y, psi enter e_i(k)
    offset : lambda_i^d (2,) [m];  dt : the sampling time T of (5.62) [s];  K : diag(K_i) (3,) [1/s]
    yaw_offset : heading offset delta_i [rad]

    Steps
    -----
    1. (5.61) leader body velocities v_Lx, v_Ly from the predicted xdot, ydot, psi; psi_L' from the predicted
       state by (3.19).
    2. e_i(k) from the leader's predicted state at j = 0 (equal to its current state: the NMPC's initial
       condition) and the follower's current state, (5.14)-(5.16).
    3. For j = 0..N: v_i^ref(k+j) by (5.63); then (5.62) e(k+j+1) = e(k+j) + T [A(e) + B(e) v(k+j)] with the
       follower's unknown future velocity v(k+j) replaced by v_i^ref(k+j) (the follower is assumed to track
       it), which makes the rolled error obey e(k+j+1) = (I - T K) e(k+j).
    4. Earth-frame velocity references by (5.2)-(5.3) at the follower heading psi_L + delta_i + e_ipsi(k+j).
    5. Position references by (5.64); z, zdot = the leader's predicted altitude and climb rate;
       psi = psi_L + delta_i; phi = theta = p = q = 0; r = psi_i'^ref (see the module docstring).
    """
    pred = finite_array("leader_prediction", leader_prediction)
    if pred.ndim != 2 or pred.shape[1] != N_STATES or pred.shape[0] < 2:
        raise ValueError(f"leader_prediction must have shape (N+1, 12) with N >= 1, got {pred.shape}")
    xf = finite_array("x_follower", x_follower, (N_STATES,))
    lam_d = finite_array("offset", offset, (2,))
    dt = positive("dt", dt)
    k_diag = finite_array("K", K, (3,))
    if np.any(k_diag <= 0):
        raise ValueError(f"K must have positive entries, got {K!r}")
    yaw_offset = finite_scalar("yaw_offset", yaw_offset)

    n1 = pred.shape[0]
    v_lx, v_ly, psidot_l = leader_motion(pred)                                       # (5.61)
    v_l = np.stack([v_lx, v_ly], axis=-1)
    e0 = formation_error(pred[0], xf, lam_d, yaw_offset)                             # (5.14)-(5.16)
    # (5.62) with v := v^ref of (5.63) is e(k+j+1) = e(k+j) + T (-K e(k+j)), so e(k+j) = (I - T K)^j e(k):
    # the closed form of the roll-out (tests compare it with iterating (5.62) literally)
    errors = e0 * (1.0 - dt * k_diag) ** np.arange(n1)[:, None]
    v_body = formation_velocity(errors, lam_d, v_l, psidot_l, k_diag, yaw_offset)    # (5.63), all j at once

    psi_l = pred[:, State.PSI]
    psi_f = psi_l + yaw_offset + errors[:, E.EPSI]
    ref = np.zeros((n1, N_STATES))
    ref[:, [State.X, State.Y]] = desired_position(pred, lam_d)                      # (5.64)
    ref[:, [State.XDOT, State.YDOT]] = body_velocity_reference_to_earth(v_body, psi_f)   # (5.63) -> earth
    ref[:, State.Z] = pred[:, State.Z]
    ref[:, State.ZDOT] = pred[:, State.ZDOT]
    ref[:, State.PSI] = psi_l + yaw_offset
    ref[:, State.R] = v_body[:, V.PSIDOT]
    return ReferenceHorizon(states=ref, v_body=v_body, errors=errors)


def pd_follower_reference(x_leader, x_follower, offset, K=(1.0, 1.0, 1.0), yaw_offset: float = 0.0) -> tuple:
    """One-instant formation command for a velocity-tracking (PD) follower, section 5.2.1-5.2.2.

    Returns ``(v_ref, z_ref, zdot_ref, e)``: v_i^ref (..., 3) of (5.25) in the follower's body frame, the
    leader's altitude z_L [m] and climb rate [m/s] (followers fly at the leader's altitude), and the
    formation error e_i (..., 3) of (5.14)-(5.16).  Broadcasts over a batch of followers (..., 12).
    """
    xl = np.asarray(x_leader, float)
    e = formation_error(xl, x_follower, offset, yaw_offset)
    v_lx, v_ly, psidot_l = leader_motion(xl)
    v_ref = formation_velocity(e, offset, np.stack([v_lx, v_ly], axis=-1), psidot_l, K, yaw_offset)
    return v_ref, xl[..., State.Z], xl[..., State.ZDOT], e
