"""Time-varying formations: a schedule of shapes with smooth transitions (beyond the thesis, issue 15).

The thesis holds one constant offset lambda_i^d per follower (5.14)-(5.15).  A :class:`ShapeSchedule` makes
the offsets a function of time, lambda_i^d(t), built from a list of phases ``(start, shape)``:

* before the second phase starts, the first shape holds;
* at ``start_k`` every follower leaves its slot of shape k-1 and moves to its slot of shape k along the
  straight segment between them (in the leader's heading frame), with the common blend

      lambda_i^d(t) = lambda_i^{k-1} + s(tau) (lambda_i^k - lambda_i^{k-1}),  tau = (t - start_k) / D_k in [0, 1],
      s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5                                     (quintic "smootherstep")

  over the transition duration D_k, then holds shape k.  s(0) = 0, s(1) = 1 and s', s'' vanish at both ends,
  so lambda^d, d lambda^d/dt = s'(tau) / D_k (...) and d^2 lambda^d/dt^2 = s''(tau) / D_k^2 (...) are
  continuous everywhere (C2): the rate enters the formation controller (5.25) as a feed-forward
  (:func:`quadlib.formation.geometry.error_model`) and must not jump.

Which follower goes to which slot (``assignment``):

* ``"min_distance"`` (default): at each shape change, the slots of the new shape are assigned to minimise the
  sum of SQUARED distances between each follower's old and new slot (scipy's ``linear_sum_assignment``).  With
  synchronised straight-line motions this is the assignment of CAPT (Turpin, Michael & Kumar, "CAPT:
  Concurrent assignment and planning of trajectories for multiple robots", IJRR 2014), which keeps the
  followers apart during the transition when their start and goal slots are well separated (they prove it
  for a separation of 2 sqrt 2 robot radii); the leader, fixed at the origin, is not part of that argument, so
  every transition is still checked below.
* ``"index"``: follower i always takes slot i of every shape (the shapes' own slot order).

Bad input, rejected with a ``ValueError`` that names the phase, the shape, the time and the agents:
unordered or overlapping phases (each transition must end before the next phase starts), shapes with
different numbers of followers, a shape whose slots violate ``min_separation``, and a transition during
which two desired positions -- the leader's included -- come closer than ``min_separation``.  Because every
agent's relative position is linear in the common blend value s, the closest approach of each pair during a
transition is computed exactly (the distance from the origin to a segment), not sampled; the tests compare it
with a dense time grid.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import brentq, linear_sum_assignment

from quadlib.core.validate import finite_array, finite_scalar, positive
from quadlib.formation.shapes import (
    RELATIVE_TOLERANCE,
    FormationShape,
    check_separation,
    diamond,
    line_abreast,
    ring,
    v_shape,
)

#: How followers are assigned to the slots of a new shape (see the module docstring).
ASSIGNMENTS = ("min_distance", "index")


def smootherstep(tau) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The quintic blend s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 and its first two derivatives in tau.

    ``tau`` is clipped to [0, 1] (before the blend s = 0, after it s = 1, both with zero derivatives).
    """
    tau = np.clip(np.asarray(tau, float), 0.0, 1.0)
    s = tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)
    ds = 30.0 * tau ** 2 * (1.0 - tau) ** 2
    dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau)
    return s, ds, dds


@dataclass(frozen=True)
class ShapePhase:
    """One phase of a :class:`ShapeSchedule`.

    Attributes
    ----------
    start : time [s] at which the transition into ``shape`` begins
    shape : the formation shape (a :class:`quadlib.formation.shapes.FormationShape`, or offsets (n, 2|3) [m])
    transition : blend duration D [s] from the previous shape; ``None`` -> the schedule's default.  The first
        phase has no transition (its shape holds from the beginning): ``None`` or 0.
    """

    start: float
    shape: FormationShape
    transition: float | None = None


@dataclass(frozen=True)
class ShapeSchedule:
    """Desired offsets lambda_i^d(t) (x, y, z) [m] in the leader's heading frame from a list of shapes.

    Attributes
    ----------
    phases : :class:`ShapePhase` or ``(start, shape)`` / ``(start, shape, transition)`` tuples, in increasing
        time order; every shape holds the same number of followers
    transition : default blend duration D [s] of a shape change (> 0)
    min_separation : smallest allowed distance [m] between two desired positions (the leader's included) at any
        time; our default 1 m is 2.5 times the 0.4 m rotor-to-rotor span of the Table 4.2 vehicle
        (arm length 0.2 m)
    assignment : ``"min_distance"`` (default) or ``"index"``, see the module docstring

    After validation ``phases`` holds :class:`ShapePhase` objects with the transition resolved (0 for the
    first), :attr:`slots` the slot of each follower in each shape and :attr:`phase_offsets` the offsets in
    FOLLOWER order.  Evaluate with :meth:`evaluate` (vectorised over t).
    """

    phases: tuple
    transition: float = 3.0
    min_separation: float = 1.0
    assignment: str = "min_distance"
    slots: np.ndarray = field(init=False, repr=False, compare=False)
    phase_offsets: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        default_d = positive("ShapeSchedule.transition", self.transition)
        min_sep = positive("ShapeSchedule.min_separation", self.min_separation)
        if self.assignment not in ASSIGNMENTS:
            raise ValueError(f"ShapeSchedule.assignment must be one of {ASSIGNMENTS}, got {self.assignment!r}")
        if isinstance(self.phases, (str, bytes)) or not hasattr(self.phases, "__len__") or len(self.phases) < 1:
            raise ValueError(f"ShapeSchedule.phases must be a non-empty list of (start, shape) phases, "
                             f"got {self.phases!r}")
        phases = tuple(self._phase(k, p, default_d) for k, p in enumerate(self.phases))
        object.__setattr__(self, "phases", phases)
        n = phases[0].shape.n_followers
        for k, p in enumerate(phases[1:], start=1):
            prev = phases[k - 1]
            if p.shape.n_followers != n:
                raise ValueError(f"ShapeSchedule.phases[{k}] shape {p.shape.name!r} has {p.shape.n_followers} "
                                 f"followers but phases[0] shape {phases[0].shape.name!r} has {n}")
            if not p.start > prev.start:
                raise ValueError(f"ShapeSchedule.phases[{k}] ({p.shape.name!r}) starts at t = {p.start:g} s, not "
                                 f"after phases[{k - 1}] ({prev.shape.name!r}) at t = {prev.start:g} s: the phases "
                                 f"must be in increasing time order")
            if prev.start + prev.transition > p.start:
                raise ValueError(f"ShapeSchedule.phases[{k - 1}] ({prev.shape.name!r}): its transition "
                                 f"t = {prev.start:g}..{prev.start + prev.transition:g} s overlaps phases[{k}] "
                                 f"({p.shape.name!r}) starting at t = {p.start:g} s")
        slots = [np.arange(n)]
        offsets = [phases[0].shape.offsets_array]
        for p in phases[1:]:
            target = p.shape.offsets_array
            if self.assignment == "index":
                slot = np.arange(n)
            else:
                cost = np.sum((offsets[-1][:, None, :] - target[None, :, :]) ** 2, axis=-1)
                rows, slot = linear_sum_assignment(cost)
                slot = slot[np.argsort(rows)]
            slots.append(slot)
            offsets.append(target[slot])
        object.__setattr__(self, "slots", np.array(slots))
        object.__setattr__(self, "phase_offsets", np.array(offsets))
        self.check_separation(min_sep)

    @staticmethod
    def _phase(k: int, p, default_d: float) -> ShapePhase:
        if isinstance(p, ShapePhase):
            start, shape, transition = p.start, p.shape, p.transition
        elif isinstance(p, (tuple, list)) and len(p) in (2, 3):
            start, shape, transition = (*p, None)[:3]
        else:
            raise ValueError(f"ShapeSchedule.phases[{k}] must be a ShapePhase or a (start, shape[, transition]) "
                             f"tuple, got {p!r}")
        start = finite_scalar(f"ShapeSchedule.phases[{k}].start", start)
        if not isinstance(shape, FormationShape):
            shape = FormationShape(f"phases[{k}]", shape)
        if k == 0:
            if transition is not None and transition != 0:
                raise ValueError(f"ShapeSchedule.phases[0].transition must be None or 0 (the first shape holds "
                                 f"from the start, there is nothing to blend from), got {transition!r}")
            transition = 0.0
        else:
            transition = default_d if transition is None else positive(
                f"ShapeSchedule.phases[{k}].transition", transition)
        return ShapePhase(start, shape, transition)

    # --- evaluation ------------------------------------------------------------------------------------------

    @property
    def n_followers(self) -> int:
        return self.phase_offsets.shape[1]

    @property
    def starts(self) -> np.ndarray:
        """Phase start times [s], shape (n_phases,)."""
        return np.array([p.start for p in self.phases])

    @property
    def t_settled(self) -> float:
        """Time [s] at which the last transition ends (the last shape holds from then on)."""
        return self.phases[-1].start + self.phases[-1].transition

    def evaluate(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """lambda^d(t) [m], d lambda^d/dt [m/s] and d^2 lambda^d/dt^2 [m/s^2], each of shape t.shape + (n, 3).

        Follower order (see :attr:`slots`); vectorised over any array of times ``t`` [s].
        """
        t = finite_array("ShapeSchedule.evaluate: t", t)
        starts = self.starts
        durations = np.array([p.transition for p in self.phases])
        k = np.maximum(np.searchsorted(starts, t, side="right") - 1, 0)
        first = k == 0
        d = np.where(first, 1.0, durations[k])
        tau = np.where(first, 1.0, (t - starts[k]) / d)
        s, ds, dds = smootherstep(tau)
        prev, target = self.phase_offsets[np.maximum(k - 1, 0)], self.phase_offsets[k]
        delta = target - prev
        offsets = (1.0 - s)[..., None, None] * prev + s[..., None, None] * target   # exact at s = 0 and s = 1
        rates = (ds / d)[..., None, None] * delta
        accelerations = (dds / d ** 2)[..., None, None] * delta
        return offsets, rates, accelerations

    def offsets(self, t) -> np.ndarray:
        """lambda^d(t) only, shape t.shape + (n, 3) [m]."""
        return self.evaluate(t)[0]

    # --- separation --------------------------------------------------------------------------------------------

    def closest_approaches(self) -> list[tuple[float, float, int, int]]:
        """Per transition k = 1..n_phases-1, the closest approach of two desired positions during it:
        ``(distance [m], time [s], a, b)`` with agents a < b numbered leader = -1, followers 0..n-1.

        Exact: relative positions are linear in the blend value s, so each pair's minimum over s in [0, 1] is
        the distance from the origin to a segment; the time is where s(tau) reaches that s.
        """
        out = []
        for k in range(1, len(self.phases)):
            p0 = np.vstack([np.zeros(3), self.phase_offsets[k - 1]])   # row 0 = the leader
            p1 = np.vstack([np.zeros(3), self.phase_offsets[k]])
            a, b = np.triu_indices(len(p0), k=1)
            d0 = p0[a] - p0[b]
            step = (p1[a] - p1[b]) - d0
            norm2 = np.sum(step ** 2, axis=-1)
            s_star = np.clip(-np.sum(d0 * step, axis=-1) / np.where(norm2 > 0, norm2, 1.0), 0.0, 1.0)
            dist = np.linalg.norm(d0 + s_star[:, None] * step, axis=-1)
            worst = int(np.argmin(dist))
            s_w = float(s_star[worst])
            tau = 0.0 if s_w <= 0.0 else 1.0 if s_w >= 1.0 else brentq(lambda x: smootherstep(x)[0] - s_w, 0.0, 1.0)
            phase = self.phases[k]
            out.append((float(dist[worst]), phase.start + tau * phase.transition, int(a[worst]) - 1,
                        int(b[worst]) - 1))
        return out

    def check_separation(self, min_separation: float) -> None:
        """Raise ``ValueError`` if any shape, or any instant of any transition, brings two desired positions (the
        leader's included) closer than ``min_separation`` [m]."""
        min_sep = positive("min_separation", min_separation)
        for k, p in enumerate(self.phases):
            check_separation("offsets", self.phase_offsets[k], min_sep,
                             where=f"ShapeSchedule.phases[{k}] shape {p.shape.name!r} (from t = {p.start:g} s): ")
        for k, (dist, t, a, b) in enumerate(self.closest_approaches(), start=1):
            if dist < min_sep * (1.0 - RELATIVE_TOLERANCE):
                who = f"follower {b} and the leader" if a < 0 else f"followers {a} and {b}"
                prev, p = self.phases[k - 1], self.phases[k]
                raise ValueError(f"ShapeSchedule: during the transition from phases[{k - 1}] {prev.shape.name!r} "
                                 f"to phases[{k}] {p.shape.name!r} (t = {p.start:g}..{p.start + p.transition:g} s) "
                                 f"{who} come {dist:.3g} m apart at t = {t:.4g} s, closer than "
                                 f"min_separation = {min_sep:g} m")


def shape_tour(n_followers: int, spacing: float = 2.0, first_change: float = 4.0, hold: float = 2.0,
               transition: float = 3.0, max_speed: float | None = 2.0, diamond_lift: float = 1.5,
               min_separation: float = 1.0) -> ShapeSchedule:
    """The tour of shapes of notebook 08: V -> line abreast -> diamond -> circle, each at ``spacing`` [m].

    The first change starts at ``first_change`` [s]; each shape then holds ``hold`` [s] after its transition
    ends.  A transition lasts ``transition`` [s], or longer so that no slot moves faster than ``max_speed``
    [m/s] relative to the leader (the blend's peak rate is 15/8 of the mean: D >= 1.875 max_i |dlambda_i| /
    max_speed; ``None``: always ``transition``) -- wide formations need it (measured: 20 followers with 3 s
    transitions lag their slots by up to 3.3 m and sink up to 6 m).  The diamond flies ``diamond_lift`` [m]
    above the leader (3D): flat, the diamond -> circle transition of 10 or more followers passes through the
    leader's spot; lifted, the exact separation check passes for up to 8 and from 16 to at least 20 followers.
    Raises ``ValueError`` when a transition brings two agents closer than ``min_separation`` [m].
    """
    lifted = FormationShape("diamond", diamond(n_followers, spacing).offsets_array + [0.0, 0.0, diamond_lift])
    shapes = (v_shape(n_followers, spacing), line_abreast(n_followers, spacing), lifted, ring(n_followers, spacing))
    durations = [positive("shape_tour: transition", transition)] * (len(shapes) - 1)
    if max_speed is not None:                    # the assignment does not depend on the timing: take it first
        positive("shape_tour: max_speed", max_speed)
        slots = ShapeSchedule(tuple((float(k), s_, 0.5) if k else (0.0, s_) for k, s_ in enumerate(shapes)),
                              min_separation=min_separation).phase_offsets
        moves = np.linalg.norm(np.diff(slots, axis=0), axis=-1).max(axis=-1)
        durations = [max(d, 1.875 * float(m) / max_speed) for d, m in zip(durations, moves)]
    phases, start = [(0.0, shapes[0])], first_change
    for shape, d in zip(shapes[1:], durations):
        phases.append((start, shape, d))
        start += d + hold
    return ShapeSchedule(tuple(phases), min_separation=min_separation)
