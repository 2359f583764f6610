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
from quadlib.formation.geometry import FormationGeometry
from quadlib.formation.references import (
    ReferenceHorizon,
    follower_reference_horizon,
    follower_reference_horizons,
    naive_leader_prediction,
)
from quadlib.simulation.agent import Agent
from quadlib.simulation.faults import FaultInjector
from quadlib.vehicle.model import State


POSITION = [State.X, State.Y, State.Z]


def relative_offsets(offsets: np.ndarray, anchor) -> np.ndarray:
    """Offsets (or rates) (..., n_f, d) of the original formation re-expressed from the slot ``anchor`` (...,)
    of an elected leader: lambda_j - lambda_anchor, the anchor's own row NaN; where ``anchor`` < 0 (the
    original leader leads) unchanged."""
    off = np.array(offsets, dtype=float)
    anchor = np.broadcast_to(np.asarray(anchor), off.shape[:-2])
    elected = anchor >= 0
    if not np.any(elected):
        return off
    a = np.where(elected, anchor, 0)
    base = np.take_along_axis(off, a[..., None, None], axis=-2)             # (..., 1, d)
    out = np.where(elected[..., None, None], off - base, off)
    out[(np.arange(off.shape[-2]) == a[..., None]) & elected[..., None]] = np.nan
    return out


class FormationSlots:
    """The desired offsets lambda_j^d(t) every follower slot j flies, relative to the CURRENT leader.

    Constant offsets or a :class:`quadlib.formation.schedule.ShapeSchedule` (:class:`FormationGeometry`), with
    their rates (the feed-forward of (5.63)).  After a leader election (:mod:`.election`) the formation is
    re-anchored on the new leader's slot a: follower j then flies lambda_j^d(t) - lambda_a^d(t) (and the rate
    difference) from the new leader -- the same shape around a new origin, exact in the new leader's heading
    frame when the heading offsets delta are zero.
    """

    def __init__(self, geometry: FormationGeometry) -> None:
        self.geometry = geometry
        self.anchor: int | None = None

    def offsets(self, j, times: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(lambda_j^d, d lambda_j^d/dt) at ``times`` [s] (rows,): constant (2|3,) and ``None`` for a fixed
        shape flown from the original leader (the thesis's path, unchanged), else (rows, 2|3) each.  For an
        array of slots ``j`` (F,): (F, 2|3) and ``None``, or (F, rows, 2|3) each."""
        geo = self.geometry
        if geo.schedule is None and self.anchor is None:
            return geo.offsets_array[j], None
        off, rate = geo.desired_offsets(times)
        anchor = -1 if self.anchor is None else self.anchor
        off, rate = relative_offsets(off, anchor)[:, j], relative_offsets(rate, anchor)[:, j]
        return (off, rate) if np.ndim(j) == 0 else (np.moveaxis(off, 1, 0), np.moveaxis(rate, 1, 0))


class NeighbourBoard:
    """What the agents broadcast to each other for collision avoidance: every agent's predicted positions of the
    PREVIOUS control period, shifted one period (as the leader's prediction, but one period old, so that every
    follower sees the same information whatever its place in the per-step order).

    An NMPC agent's broadcast is its plan P_X(k-1) (rows 1.., the last row repeated to fill the horizon); an
    agent without a plan (PD, or before the first period) broadcasts its feedback position held constant (the
    naive prediction).  Follower i's NMPC avoids the ``neighbours`` agents (leader included) nearest to it
    now; with fewer agents the remaining rows are switched off.
    """

    def __init__(self, agents: list, rows: int, neighbours: int) -> None:
        self.agents, self.rows, self.neighbours = agents, rows, neighbours
        self.previous: list[np.ndarray | None] = [None] * len(agents)

    def record(self) -> None:
        """Keep every agent's plan of the period that just ended (called after each period)."""
        for i, a in enumerate(self.agents):
            pred = getattr(a.controller, "last_info", {}).get("prediction")
            ok = pred is not None and np.all(np.isfinite(pred))
            self.previous[i] = np.array(pred)[:, POSITION] if ok else None

    def trajectory(self, i: int) -> np.ndarray:
        """Agent ``i``'s broadcast predicted positions over this period's horizon, (rows, 3) [m]."""
        prev = self.previous[i]
        if prev is None:
            return np.tile(self.agents[i].feedback[POSITION], (self.rows, 1))
        shifted = prev[1:self.rows + 1]
        return np.vstack([shifted, np.tile(shifted[-1], (self.rows - len(shifted), 1))])

    def around(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(positions (M, rows, 3), active (M,)) of the M = ``neighbours`` agents nearest to agent ``i``."""
        others = [m for m in range(len(self.agents)) if m != i]
        trajectories = np.array([self.trajectory(m) for m in others]).reshape(len(others), self.rows, 3)
        here = self.agents[i].feedback[POSITION]
        order = np.argsort(np.linalg.norm(trajectories[:, 0] - here, axis=-1), kind="stable")[:self.neighbours]
        positions = np.zeros((self.neighbours, self.rows, 3))
        positions[:len(order)] = trajectories[order]
        return positions, np.arange(self.neighbours) < len(order)


class ElectedReference:
    """The reference of a follower elected leader: the mission reference translated by the constant earth-frame
    vector ``shift`` [m] (its slot at the election instant), so that it takes over the mission without a jump;
    with a :class:`NeighbourBoard` it keeps avoiding the others (``neighbour_positions``)."""

    def __init__(self, reference, shift: np.ndarray, board: NeighbourBoard | None, index: int) -> None:
        self.reference, self.shift, self.board, self.index = reference, np.asarray(shift, float), board, index

    def states(self, t) -> np.ndarray:
        x = np.array(self.reference.states(t), dtype=float)
        x[..., POSITION] += self.shift
        return x

    @property
    def neighbour_positions(self):
        return None if self.board is None else self.board.around(self.index)


class FollowerGuidance:
    """The formation reference of one follower for the current control period.

    Parameters
    ----------
    leader : the leader's :class:`~quadlib.simulation.agent.Agent` (it has acted when the follower senses):
        its ``feedback`` state, and in ``'prediction'`` mode its NMPCController's ``last_info['prediction']``
        P_{L,X}(k) (5.60)
    slots, j : the formation's :class:`FormationSlots` and this follower's slot j (its offsets lambda_j^d(t)
        and rates, from a fixed shape or a schedule, relative to the current leader)
    K, yaw_offset : diag(K_i) (3,) planar or (4,) 3D [1/s], delta_i [rad]
    dt : control period T [s];  rows : rows of the reference horizon (N+1 for an NMPC follower, 2 for PD)
    use_prediction : build the horizon from P_{L,X}(k) (row 0 := the leader's feedback state); else, or when
        the prediction is lost (``injector``, :class:`quadlib.simulation.faults.PredictionLoss`), from the
        leader's feedback state held constant (the naive scheme)
    injector : the follower's fault injector
    x_ref, v_ref, errors : (K+1, 12), (K+1, n_e), (K+1, n_e) arrays (n_e = 3 planar, 4 3D) receiving row 0 of
        every horizon (the follower's reference, its formation command v_i^ref (5.25) and its formation error
        from feedback)
    horizons : optional (K, rows', 12) array (rows' >= rows) receiving every full reference horizon
    """

    def __init__(self, leader: Agent, slots: FormationSlots, j: int, K, yaw_offset: float, dt: float, rows: int,
                 use_prediction: bool, injector: FaultInjector, x_ref: np.ndarray, v_ref: np.ndarray,
                 errors: np.ndarray, horizons: np.ndarray | None = None) -> None:
        self.leader, self.slots, self.j, self.K, self.yaw_offset, self.dt = leader, slots, j, K, yaw_offset, dt
        self.index = j + 1                       # this follower's place in the fleet (0 = the original leader)
        self.rows, self.use_prediction, self.injector = rows, use_prediction, injector
        self.x_ref, self.v_ref, self.errors, self.horizons = x_ref, v_ref, errors, horizons
        self.neighbours: NeighbourBoard | None = None
        self.current: ReferenceHorizon | None = None
        self.link_ok = True

    def update(self, k: int, t: float, x_feedback: np.ndarray) -> None:
        """Build the reference horizon of control step ``k`` at time ``t`` [s] from the leader's broadcast and
        this follower's feedback state, and record it (a batch of one of :meth:`update_all`)."""
        self.update_all(k, t, [self], [x_feedback])

    @staticmethod
    def update_all(k: int, t: float, guidances: list[FollowerGuidance], feedbacks: list[np.ndarray]) -> None:
        """:meth:`update` for several followers of one formation at once: their horizons (5.60)-(5.64) in one
        batched call per horizon length (:func:`quadlib.formation.references.follower_reference_horizons`)."""
        by_rows: dict[int, list[int]] = {}
        for i, g in enumerate(guidances):
            by_rows.setdefault(g.rows, []).append(i)
        for rows, members in by_rows.items():
            group = [guidances[i] for i in members]
            first = group[0]
            offsets, rates = first.slots.offsets(np.array([g.j for g in group]), t + first.dt * np.arange(rows))
            h = follower_reference_horizons(np.stack([g._leader_prediction(k) for g in group]),
                                            np.stack([feedbacks[i] for i in members]), offsets, first.dt,
                                            np.stack([g.K for g in group]), np.array([g.yaw_offset for g in group]),
                                            rates)                                       # (5.61)-(5.64)
            for n, g in enumerate(group):
                g._accept(k, ReferenceHorizon(h.states[n], h.v_body[n], h.errors[n]))

    def _leader_prediction(self, k: int) -> np.ndarray:
        """P_{L,X}(k) (rows, 12) as this follower received it (row 0 := the leader's feedback state), or the
        naive prediction (the naive scheme, a PD follower, or a lost link); sets :attr:`link_ok`."""
        leader_prediction = None
        self.link_ok = True
        if self.use_prediction:
            broadcast = self.leader.controller.last_info["prediction"]
            # the fault schedule's link faults hit the ORIGINAL leader's links (before any election)
            leader_prediction = broadcast if self.slots.anchor is not None else self.injector.receive(k, broadcast)
            self.link_ok = leader_prediction is not None
        if leader_prediction is None:
            return naive_leader_prediction(self.leader.feedback, self.rows - 1)
        leader_prediction = np.array(leader_prediction[:self.rows], dtype=float)
        leader_prediction[0] = self.leader.feedback                # P_{L,X}(k) row 0 := the leader's state
        return leader_prediction

    def _accept(self, k: int, h: ReferenceHorizon, whole: bool = True) -> None:
        """Make ``h`` the current horizon and record it (row 0; with ``whole`` the whole horizon too, when the
        run records horizons)."""
        self.current = h
        self.x_ref[k], self.v_ref[k], self.errors[k] = h.states[0], h.v_body[0], h.errors[0]
        if whole and self.horizons is not None:
            self.horizons[k, :self.rows] = h.states

    def finish(self, k: int, t: float, x_feedback: np.ndarray) -> None:
        """Record the instantaneous reference at the last sample ``k`` (no control step: naive, one row)."""
        offset, rate = self.slots.offsets(self.j, t + self.dt * np.arange(2))
        self._accept(k, follower_reference_horizon(naive_leader_prediction(self.leader.feedback, 1), x_feedback,
                                                   offset, self.dt, self.K, self.yaw_offset, rate), whole=False)

    @property
    def neighbour_positions(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(positions (M, N+1, 3) [m], active (M,)) of the neighbours this follower's NMPC keeps away from, or
        ``None`` when the run has no avoidance (see :class:`NeighbourBoard`)."""
        return None if self.neighbours is None else self.neighbours.around(self.index)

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
