"""Named formation shapes for any number of followers, and the separation check every formation goes through.

Beyond the thesis (which flies one planar V of two followers, section 5.3).  A shape is a set of desired
offsets lambda_i^d = (x, y, z) [m], one per follower, in the leader's HEADING frame (the body frame of
(5.6)-(5.7) rotated by the leader's yaw only: x forward, y to the left, z up; roll and pitch do not tilt the
formation).  The leader sits at (0, 0, 0).

Every named shape takes ``(n_followers, spacing)`` and places the slots so that the smallest distance between
any two agents of the shape, THE LEADER INCLUDED, is exactly ``spacing`` [m] (tests check it for 1..30
followers):

=================  ===========================================================================================
``v``              :func:`v_shape` -- two arms behind the leader at +-``half_angle`` (thesis: 45 deg), slots
                   ``spacing`` apart along each arm; ``v_shape(2, 2 sqrt 2)`` is the thesis V (-2, -2), (-2, 2)
``line_abreast``   :func:`line_abreast` -- beside the leader on its y axis, alternately right and left
``line_in_trail``  :func:`line_in_trail` -- one behind the other on the leader's -x axis
``diamond``        :func:`diamond` -- the square lattice turned 45 deg with the leader at its front vertex,
                   filled shell by shell (3 followers: the classic diamond; 8: the 3x3 diamond)
``circle``         :func:`ring` -- evenly on a circle around the leader, radius max(spacing, chord radius)
``column``         :func:`vertical_column` -- stacked above the leader (3D)
``cone``           :func:`cone` -- rings on a cone with its apex at the leader, opening backwards (3D)
=================  ===========================================================================================

:func:`check_separation` is the one implementation of "no two desired positions closer than
``min_separation``" used by :class:`quadlib.formation.geometry.FormationGeometry` and
:class:`quadlib.formation.schedule.ShapeSchedule`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadlib.core.validate import finite_array, in_range, positive, positive_int

#: Number of coordinates of a 3D offset (x, y, z) in the leader's heading frame.
OFFSET_DIM = 3
#: Relative rounding allowance of the separation check: a shape built at exactly ``spacing`` (whose distances
#: carry the rounding of sin/cos) passes ``min_separation = spacing``.
RELATIVE_TOLERANCE = 1e-9


def as_offsets_3d(name: str, offsets) -> np.ndarray:
    """``offsets`` as a float array (n, 3) [m]; planar (n, 2) offsets get z = 0.  Raises ``ValueError``."""
    try:
        off = np.asarray(offsets, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a list of (x, y) or (x, y, z) offsets, got {offsets!r}") from exc
    if off.ndim != 2 or off.shape[1] not in (2, 3):
        raise ValueError(f"{name} must have shape (n_followers, 2) or (n_followers, 3), got {offsets!r}")
    if off.shape[0] < 1:
        raise ValueError(f"{name} must hold at least one follower, got none")
    finite_array(name, off)
    return np.pad(off, ((0, 0), (0, OFFSET_DIM - off.shape[1])))


def _point(row) -> str:
    return "(" + ", ".join(f"{float(v):.4g}" for v in row) + ")"


def check_separation(field: str, offsets, min_separation: float, where: str = "") -> None:
    """Raise ``ValueError`` if two desired positions of ``offsets`` (n, 2|3) [m] are closer than
    ``min_separation`` [m] (less :data:`RELATIVE_TOLERANCE`); the leader's spot (0, 0, 0) counts as one of them.

    The message starts with ``where`` + ``field`` and names the two agents, their offsets and their distance.
    """
    off = np.asarray(offsets, float)
    pos = np.pad(off, ((0, 0), (0, OFFSET_DIM - off.shape[1])))
    to_leader = np.linalg.norm(pos, axis=-1)
    limit = min_separation * (1.0 - RELATIVE_TOLERANCE)
    i = int(np.argmin(to_leader))
    if to_leader[i] < limit:
        raise ValueError(f"{where}{field}[{i}] = {_point(off[i])} puts follower {i} {to_leader[i]:.3g} m from the "
                         f"leader's spot (0, 0, 0), closer than min_separation = {min_separation:g} m")
    if len(pos) < 2:
        return
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    d[np.tril_indices(len(pos))] = np.inf
    j, i = np.unravel_index(int(np.argmin(d)), d.shape)
    if d[j, i] < limit:
        same = " (the same point)" if d[j, i] < 1e-12 else ""
        raise ValueError(f"{where}{field}[{j}] = {_point(off[j])} and {field}[{i}] = {_point(off[i])} put followers "
                         f"{j} and {i} {d[j, i]:.3g} m apart{same}, closer than min_separation = {min_separation:g} m")


def closest_distance(offsets) -> float:
    """Smallest distance [m] between two agents of ``offsets`` (n, 2|3), the leader at the origin included."""
    pos = np.vstack([np.zeros(OFFSET_DIM), as_offsets_3d("offsets", offsets)])
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    return float(np.min(d[np.triu_indices(len(pos), k=1)]))


@dataclass(frozen=True)
class FormationShape:
    """A named set of desired offsets, one (x, y, z) [m] per follower in the leader's heading frame.

    ``offsets`` may be given as (x, y) pairs (z = 0); they are stored as (x, y, z) tuples.
    """

    name: str
    offsets: tuple

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"FormationShape.name must be a non-empty string, got {self.name!r}")
        off = as_offsets_3d(f"FormationShape({self.name!r}).offsets", self.offsets)
        object.__setattr__(self, "offsets", tuple(tuple(float(v) for v in row) for row in off))

    @property
    def n_followers(self) -> int:
        return len(self.offsets)

    @property
    def offsets_array(self) -> np.ndarray:
        """The offsets, shape (n_followers, 3) [m]."""
        return np.array(self.offsets, dtype=float)


# --- named shapes -------------------------------------------------------------------------------------------

def _arguments(shape: str, n_followers, spacing) -> tuple[int, float]:
    return (positive_int(f"{shape}: n_followers", n_followers), positive(f"{shape}: spacing", spacing))


def _alternate_sides(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Rank 1, 1, 2, 2, ... and side -1, +1, -1, +1, ... of follower 0..n-1 (right first, as the thesis's F1)."""
    k = np.arange(n)
    return k // 2 + 1.0, np.where(k % 2 == 0, -1.0, 1.0)


def _shape(name: str, x, y, z) -> FormationShape:
    return FormationShape(name, tuple(zip(*(np.broadcast_arrays(x, y, z)))))


def v_shape(n_followers: int, spacing: float = 2.0 * np.sqrt(2.0), half_angle: float = np.pi / 4) -> FormationShape:
    """A V opening backwards: follower k on arm (right, left, right, ...) at rank r = k // 2 + 1,
    lambda^d = r spacing (-cos a, -+sin a, 0) with a = ``half_angle`` [rad] in [pi/6, pi/2] (below pi/6 the
    two arms' first slots come closer than ``spacing``).  ``v_shape(2)`` is the thesis V (-2, -2), (-2, 2).
    """
    n, s = _arguments("v_shape", n_followers, spacing)
    a = in_range("v_shape: half_angle", half_angle, np.pi / 6, np.pi / 2, "rad")
    rank, side = _alternate_sides(n)
    return _shape("v", -rank * s * np.cos(a), side * rank * s * np.sin(a), 0.0)


def line_abreast(n_followers: int, spacing: float = 2.0) -> FormationShape:
    """Followers beside the leader on its y axis, alternately right and left: lambda^d = (0, -+r spacing, 0)."""
    n, s = _arguments("line_abreast", n_followers, spacing)
    rank, side = _alternate_sides(n)
    return _shape("line_abreast", 0.0, side * rank * s, 0.0)


def line_in_trail(n_followers: int, spacing: float = 2.0) -> FormationShape:
    """Followers one behind the other on the leader's -x axis: lambda_k^d = (-(k + 1) spacing, 0, 0)."""
    n, s = _arguments("line_in_trail", n_followers, spacing)
    return _shape("line_in_trail", -s * np.arange(1.0, n + 1), 0.0, 0.0)


def diamond(n_followers: int, spacing: float = 2.0) -> FormationShape:
    """The square lattice turned 45 deg behind the leader, which sits at its front vertex.

    Lattice point (i, j), i, j >= 0, lies at spacing / sqrt 2 * (-(i + j), j - i, 0); followers fill the shells
    max(i, j) = 1, 2, ... in order, nearest to the leader first, right before left.  3 followers give the
    classic four-ship diamond, 8 the full 3x3 diamond; other counts leave the last shell partly filled.
    """
    n, s = _arguments("diamond", n_followers, spacing)
    points, shell = [], 1
    while len(points) < n:
        ring = [(i, j) for i in range(shell + 1) for j in range(shell + 1) if max(i, j) == shell]
        points += sorted(ring, key=lambda ij: (ij[0] + ij[1], ij[1] - ij[0] > 0, abs(ij[1] - ij[0])))
        shell += 1
    ij = np.array(points[:n], dtype=float)
    h = s / np.sqrt(2.0)
    return _shape("diamond", -h * (ij[:, 0] + ij[:, 1]), h * (ij[:, 1] - ij[:, 0]), 0.0)


def ring(n_followers: int, spacing: float = 2.0) -> FormationShape:
    """Followers evenly on a horizontal circle around the leader, symmetric about the leader's -x axis.

    Radius R = max(spacing, spacing / (2 sin(pi / n))): no follower closer than ``spacing`` to the leader or
    to its neighbours on the circle (chord 2 R sin(pi / n)).
    """
    n, s = _arguments("ring", n_followers, spacing)
    radius = s if n == 1 else max(s, s / (2.0 * np.sin(np.pi / n)))
    angle = np.pi + 2.0 * np.pi * (np.arange(n) - (n - 1) / 2.0) / n
    return _shape("circle", radius * np.cos(angle), radius * np.sin(angle), 0.0)


def vertical_column(n_followers: int, spacing: float = 2.0) -> FormationShape:
    """Followers stacked above the leader: lambda_k^d = (0, 0, (k + 1) spacing) (z up, (3.10))."""
    n, s = _arguments("vertical_column", n_followers, spacing)
    return _shape("column", 0.0, 0.0, s * np.arange(1.0, n + 1))


def cone(n_followers: int, spacing: float = 2.0, half_angle: float = np.pi / 6) -> FormationShape:
    """Rings on a cone with its apex at the leader and its axis along the leader's -x axis.

    Ring m = 1, 2, ... lies m spacing from the apex along the cone's generators (x = -m spacing cos a, radius
    r_m = m spacing sin a, a = ``half_angle`` in [0, pi/2] rad; 0 is a line in trail, pi/2 a flat disc) and holds the most slots whose chord
    2 r_m sin(pi / n_m) is at least ``spacing``; the first slot of each ring is at the top (+z), and the last
    ring holds the remaining followers evenly spread.  Points on different rings are at least one generator
    step (``spacing``) apart.
    """
    n, s = _arguments("cone", n_followers, spacing)
    a = in_range("cone: half_angle", half_angle, 0.0, np.pi / 2, "rad")
    xs, ys, zs, m = [], [], [], 1
    while len(xs) < n:
        r = m * s * np.sin(a)
        fits = 1 if 2.0 * r < s * (1.0 - RELATIVE_TOLERANCE) else int(
            np.floor(np.pi / np.arcsin(min(1.0, s / (2.0 * r))) + RELATIVE_TOLERANCE))
        k = min(fits, n - len(xs))
        phi = 2.0 * np.pi * np.arange(k) / k
        xs += [-m * s * np.cos(a)] * k
        ys += list(r * np.sin(phi))
        zs += list(r * np.cos(phi))
        m += 1
    return _shape("cone", np.array(xs), np.array(ys), np.array(zs))


#: The named shapes by name (see the module docstring); each maps (n_followers, spacing, **params) to a shape.
SHAPES = {
    "v": v_shape,
    "line_abreast": line_abreast,
    "line_in_trail": line_in_trail,
    "diamond": diamond,
    "circle": ring,
    "column": vertical_column,
    "cone": cone,
}


def make_shape(name: str, n_followers: int, spacing: float, **params) -> FormationShape:
    """The named shape ``name`` (a key of :data:`SHAPES`) for ``n_followers`` at ``spacing`` [m]."""
    if name not in SHAPES:
        raise ValueError(f"shape name must be one of {sorted(SHAPES)}, got {name!r}")
    return SHAPES[name](n_followers, spacing, **params)
