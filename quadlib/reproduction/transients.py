"""The start of a run, measured: the criteria behind the thesis's claims about the initial transient
(section 4.6.1: "the PD exhibited oscillations in the beginning of the simulation for the x and y axis, while
the NMPC eliminated these oscillations"; "for the PD, the control actions in the beginning of the simulation
have a higher peak compared to the NMPC control actions").

Oscillation -- :func:`oscillation_count`
    Over the first ``window`` seconds, the samples of the tracking error are classed +1 (e > f a), -1
    (e < -f a) or neither, a = max|e| over the window and f = 5 %; the count is the number of sign changes of
    that sequence (the neither-samples skipped): each is a swing past the reference by more than 5 % of the
    peak error.  A monotone (overdamped) approach counts 0; an overshoot counts 1; a ringing response more.
    A run "oscillates at the start" on an axis if the count is at least 1.

Initial control peak -- :func:`control_peaks`
    Per input, the largest |u_i - u_hover_i| over the first ``window`` seconds, divided by the saturation
    bound |u_max_i| of that input (Table 4.3: 2.1 N, 2 N m), so that thrust and moments compare; the peak of a
    run is the largest of the four.

Both work on anything shaped like :class:`quadlib.simulation.closed_loop.Result` (``t``, ``x``, ``x_ref``,
``u``) and know nothing of the controllers.
"""
from __future__ import annotations

import numpy as np

from quadlib.core.validate import positive
from quadlib.reproduction.metrics import _signal, _time_vector
from quadlib.vehicle.model import STATE_NAMES, State
from quadlib.vehicle.params import InputLimits, QuadParams

#: Length of "the beginning of the simulation" [s] for both criteria.
START_WINDOW_S = 10.0
#: Control peaks are taken over the first seconds only: the initial error is corrected in about 2 s.
CONTROL_WINDOW_S = 2.0
#: Swings past the reference smaller than this fraction of the peak error are not counted.
SWING_FRACTION = 0.05
#: Names of the four inputs, order of (3.24).
INPUT_NAMES = ("T", "M_phi", "M_theta", "M_psi")


def oscillation_count(t, e, window: float = START_WINDOW_S, fraction: float = SWING_FRACTION) -> int:
    """Number of swings of the error ``e`` (K,) past zero by more than ``fraction`` of its peak over the first
    ``window`` seconds of the sample times ``t`` (K,) [s] (module docstring)."""
    t = _time_vector(t)
    e = _signal("e", e, t)
    window = positive("window", window)
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction must be in (0, 1), got {fraction}")
    a = e[t <= t[0] + window]
    peak = float(np.max(np.abs(a)))
    if peak == 0.0:
        return 0
    signs = np.sign(a[np.abs(a) > fraction * peak])
    return int(np.count_nonzero(np.diff(signs)))


def control_peaks(t, u, window: float = CONTROL_WINDOW_S, params: QuadParams = QuadParams(),
                  limits: InputLimits = InputLimits()) -> dict[str, float]:
    """Per input (:data:`INPUT_NAMES`) the peak |u_i - u_hover_i| / |u_max_i| over the first ``window``
    seconds, and ``"max"`` the largest of them (module docstring).  ``u`` (K-1, 4) holds the inputs applied
    over the periods starting at ``t[:-1]``."""
    t = _time_vector(t)
    u = np.asarray(u, dtype=float)
    if u.shape != (t.size - 1, len(INPUT_NAMES)):
        raise ValueError(f"u must have shape (len(t) - 1, 4) = ({t.size - 1}, 4), got {u.shape}")
    window = positive("window", window)
    hover = np.array([params.hover_thrust, 0.0, 0.0, 0.0])
    bound = np.abs(np.asarray(limits.u_max, dtype=float))
    keep = t[:-1] < t[0] + window
    peaks = np.max(np.abs(u[keep] - hover), axis=0) / bound
    out = {name: float(p) for name, p in zip(INPUT_NAMES, peaks)}
    out["max"] = float(peaks.max())
    return out


def transient_summary(result, axes=("x", "y"), window: float = START_WINDOW_S,
                      control_window: float = CONTROL_WINDOW_S) -> dict:
    """``{"oscillations": {axis: count}, "control_peaks": {input: peak, "max": peak}}`` of a closed-loop run."""
    t = _time_vector(result.t)
    osc = {}
    for axis in axes:
        i = State(STATE_NAMES.index(axis))
        osc[axis] = oscillation_count(t, result.x_ref[:, i] - result.x[:, i], window)
    return {"oscillations": osc, "control_peaks": control_peaks(t, result.u, control_window)}
