"""The followers of a formation run: their guidance (the formation reference, refreshed every control period from
the leader's broadcast) and the follower PD under the engines' one controller signature ``(t, x) -> u``.

A follower's agent (:class:`quadlib.simulation.agent.Agent`) refreshes its :class:`FollowerGuidance` just before
its controller acts; the controller then reads the reference from it like any other reference:

* an NMPC follower is a plain :class:`quadlib.control.nmpc.NMPCController` whose ``reference`` is the guidance
  (``guidance.states(t + T arange(N+1))`` is the horizon R_{i,X}(k) of (5.51), built by (5.60)-(5.64));
* a PD follower is a :class:`PDFollowerController`: the follower PD (5.30)-(5.41) on the formation command
  v_i^ref (5.25) and the leader's altitude of the guidance.
"""
from __future__ import annotations

import numpy as np

from quadlib.formation.follower_pd import FollowerPD
from quadlib.formation.references import ReferenceHorizon, follower_reference_horizon, naive_leader_prediction
from quadlib.simulation.agent import Agent
from quadlib.simulation.faults import FaultInjector
from quadlib.vehicle.model import State


class FollowerGuidance:
    """The formation reference of one follower for the current control period.

    Parameters
    ----------
    leader : the leader's :class:`~quadlib.simulation.agent.Agent` (it has acted when the follower senses):
        its ``feedback`` state, and in ``'prediction'`` mode its NMPCController's ``last_info['prediction']``
        P_{L,X}(k) (5.60)
    offset, K, yaw_offset : the follower's slot lambda_i^d (2,) [m], diag(K_i) (3,) [1/s], delta_i [rad]
    dt : control period T [s];  rows : rows of the reference horizon (N+1 for an NMPC follower, 2 for PD)
    use_prediction : build the horizon from P_{L,X}(k) (row 0 := the leader's feedback state); else, or when
        the prediction is lost (``injector``, :class:`quadlib.simulation.faults.PredictionLoss`), from the
        leader's feedback state held constant (the naive scheme)
    injector : the follower's fault injector
    x_ref, v_ref, errors : (K+1, 12), (K+1, 3), (K+1, 3) arrays receiving row 0 of every horizon (the
        follower's reference, its formation command v_i^ref (5.25) and its formation error from feedback)
    horizons : optional (K, rows', 12) array (rows' >= rows) receiving every full reference horizon
    """

    def __init__(self, leader: Agent, offset, K, yaw_offset: float, dt: float, rows: int, use_prediction: bool,
                 injector: FaultInjector, x_ref: np.ndarray, v_ref: np.ndarray, errors: np.ndarray,
                 horizons: np.ndarray | None = None) -> None:
        self.leader, self.offset, self.K, self.yaw_offset, self.dt = leader, offset, K, yaw_offset, dt
        self.rows, self.use_prediction, self.injector = rows, use_prediction, injector
        self.x_ref, self.v_ref, self.errors, self.horizons = x_ref, v_ref, errors, horizons
        self.current: ReferenceHorizon | None = None

    def update(self, k: int, t: float, x_feedback: np.ndarray) -> None:
        """Build the reference horizon of control step ``k`` from the leader's broadcast and record it."""
        leader_prediction = None
        if self.use_prediction:
            leader_prediction = self.injector.receive(k, self.leader.controller.last_info["prediction"])
        if leader_prediction is None:
            leader_prediction = naive_leader_prediction(self.leader.feedback, self.rows - 1)
        else:
            leader_prediction = np.array(leader_prediction[:self.rows], dtype=float)
            leader_prediction[0] = self.leader.feedback            # P_{L,X}(k) row 0 := the leader's state
        self._set(k, leader_prediction, x_feedback)
        if self.horizons is not None:
            self.horizons[k, :self.rows] = self.current.states

    def finish(self, k: int, x_feedback: np.ndarray) -> None:
        """Record the instantaneous reference at the last sample ``k`` (no control step: naive, one row)."""
        self._set(k, naive_leader_prediction(self.leader.feedback, 1), x_feedback)

    def _set(self, k: int, leader_prediction: np.ndarray, x_feedback: np.ndarray) -> None:
        h = follower_reference_horizon(leader_prediction, x_feedback, self.offset, self.dt, self.K,
                                       self.yaw_offset)                                   # (5.61)-(5.64)
        self.current = h
        self.x_ref[k], self.v_ref[k], self.errors[k] = h.states[0], h.v_body[0], h.errors[0]

    def states(self, t) -> np.ndarray:
        """The reference as a controller reads it: at the current step's horizon times ``t`` (rows,), the
        horizon (rows, 12) built by :meth:`update`."""
        if np.shape(t) != (self.rows,):
            raise ValueError(f"the formation reference covers the {self.rows} samples of the current horizon, "
                             f"asked for times of shape {np.shape(t)}")
        return self.current.states


class PDFollowerController:
    """The follower PD (5.30)-(5.41) with the engines' controller signature ``(t, x) -> u``: it tracks the formation
    command v_i^ref (5.25) of its :class:`FollowerGuidance` at the leader's altitude and climb rate."""

    def __init__(self, pd: FollowerPD, guidance: FollowerGuidance) -> None:
        self.pd, self.guidance = pd, guidance

    def reset(self) -> None:
        self.pd.reset()

    @property
    def signals(self) -> dict[str, np.ndarray]:
        return self.pd.signals

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray:
        h = self.guidance.current
        return self.pd(x, h.v_body[0], h.states[0, State.Z], h.states[0, State.ZDOT])    # (5.30)-(5.41)
