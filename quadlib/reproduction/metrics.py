"""Performance metrics of the thesis's result tables (4.5, 4.6, 5.3, 5.4), defined precisely.

The thesis prints three columns, "Error (%)", "T_r(5%) (s)" and "Overshoot (%)", without defining any of
them (nor the simulation length).  Our definitions, used everywhere in the project:

Error (%) -- :func:`error_pct`
    Steady-state relative tracking error: the RMS of the tracking error over the final ``window`` seconds
    of the run, relative to the largest magnitude of the reference over the whole run::

        Error = 100 * sqrt( mean_{t in [t_end - window, t_end]} (y(t) - y_ref(t))^2 ) / max_t |y_ref(t)|

    Alternatives considered: the RMS over the whole run (dominated by the initial transient, which T_r
    already measures, and by the yaw steps); the IAE / ISE of the GA cost (4.15) (not a percentage);
    normalising by the reference's RMS or range (undefined for a constant reference and, for z = 0.1 t,
    no better motivated); the maximum error in the window (sensitive to one noisy sample).  Note that for
    z the normaliser max|z_ref| = 0.1 t_f grows with the run length, so Error(%) of z depends on it.

T_r(5%) -- :func:`settling_time`
    Settling time of the tracking error: the time after which |e(t)| stays below 5 % of its peak |e| over
    [t_0, t_end], as a step-response settling time applied to the error::

        T_r = t_{k*+1} - t_0,   k* = max{ k : |e(t_k)| >= 0.05 * max_j |e(t_j)| }

    (sample convention of ``control.step_info``; ``inf`` if the last sample is still outside the band;
    0 if e is identically 0).  For a step of y from y_0 to y_f, e = y_f - y peaks at |y_f - y_0| at t_0
    (unless it overshoots by more than 100 %), so T_r equals the classical 5 % settling time.  For the
    yaw square wave it is computed on the first step only, [t_0, first switch).

Overshoot (%) -- :func:`overshoot_pct`
    Percentage overshoot of a step response from y_0 to the level y_f::

        OS = 100 * max(0, max_t (y(t) - y_0) / (y_f - y_0) - 1)

    computed with ``control.step_info`` on ``y - y_0`` with ``yfinal = y_f - y_0``.  Only the yaw has a
    step reference, so only psi gets an overshoot (``None`` for x, y, z: the thesis's "/").

This module knows nothing of CasADi or of the controllers: it works on arrays and on anything shaped like
:class:`quadlib.simulation.closed_loop.Result` (``t``, ``x``, ``x_ref``, and ``x_hat``, ``P_diag`` for estimation
metrics).
"""
from __future__ import annotations

import math
from typing import Iterable, Sequence

import control
import numpy as np

from quadlib.core.validate import finite_scalar, positive
from quadlib.vehicle.model import N_STATES, STATE_NAMES, State, wrap_to_pi

#: Threshold of T_r(5%): the error band is 5 % of the peak error.
SETTLING_THRESHOLD = 0.05
#: Default length of the Error(%) window [s] (clipped to half the run, see :func:`tracking_table`).
DEFAULT_WINDOW_S = 10.0
#: States whose errors are angles, wrapped to (-pi, pi] before any metric.
ANGLE_STATES = (State.PHI, State.THETA, State.PSI)
#: Normaliser of Error (%) for an angle whose reference is identically zero (the followers' yaw) [rad].
ANGLE_SCALE = math.pi
#: Relative tolerance on time comparisons [-] (sample times are k * dt in floating point).
_T_EPS = 1e-9


# --- validation -----------------------------------------------------------------------------------------

def _time_vector(t) -> np.ndarray:
    try:
        t = np.asarray(t, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"t must be a numeric 1-D array, got {t!r}") from exc
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"t must be a 1-D array of at least 2 sample times [s], got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("t must be finite (found NaN/inf)")
    if not np.all(np.diff(t) > 0):
        raise ValueError("t must be strictly increasing")
    return t


def _signal(name: str, y, t: np.ndarray) -> np.ndarray:
    try:
        y = np.asarray(y, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric 1-D array, got {y!r}") from exc
    if y.shape != t.shape:
        raise ValueError(f"{name} must have the same length as t ({t.size}), got shape {y.shape}")
    if not np.all(np.isfinite(y)):
        raise ValueError(f"{name} must be finite (found NaN/inf at index {int(np.argmax(~np.isfinite(y)))})")
    return y


def _t_end(t: np.ndarray, t_end) -> float:
    if t_end is None:
        return float(t[-1])
    te = finite_scalar("t_end", t_end)
    if te < t[0] + _T_EPS * max(1.0, abs(t[0])) or te > t[-1] * (1 + _T_EPS) + _T_EPS:
        raise ValueError(f"t_end must lie in (t[0], t[-1]] = ({t[0]}, {t[-1]}], got {t_end!r}")
    return te


# --- the three table columns ----------------------------------------------------------------------------

def error_pct(t, y, y_ref, window: float, t_end: float | None = None, angular: bool = False,
              scale: float | None = None) -> float:
    """Error (%): 100 * RMS(y - y_ref) over [t_end - window, t_end] / max over the run of |y_ref|.

    ``scale`` replaces max|y_ref| as the normaliser where the reference is identically zero (the
    followers' yaw: we normalise by pi rad, the range of a wrapped angle, see :data:`ANGLE_SCALE`).

    Parameters
    ----------
    t : sample times (K,) [s], strictly increasing
    y, y_ref : signal and its reference (K,), same unit
    window : length of the final averaging window [s], 0 < window <= t_end - t[0]
    t_end : end of the window [s] (default: the last sample)
    angular : wrap the error to (-pi, pi] (for angles in rad)

    Returns the error in percent of max|y_ref|.  Raises ``ValueError`` on bad input or if y_ref is
    identically 0 (the relative error is then undefined).
    """
    t = _time_vector(t)
    y = _signal("y", y, t)
    y_ref = _signal("y_ref", y_ref, t)
    window = positive("window", window)
    te = _t_end(t, t_end)
    tol = _T_EPS * max(1.0, abs(te))
    if window > te - t[0] + tol:
        raise ValueError(f"window={window} s is longer than the available span [{t[0]}, {te}] s")
    mask = (t >= te - window - tol) & (t <= te + tol)
    e = y - y_ref
    if angular:
        e = wrap_to_pi(e)
    scale = float(np.max(np.abs(y_ref))) if scale is None else positive("scale", scale)
    if scale == 0.0:
        raise ValueError("y_ref is identically zero: the relative error of error_pct is undefined "
                         "(pass an explicit scale)")
    return float(100.0 * np.sqrt(np.mean(e[mask] ** 2)) / scale)


def settling_time(t, e, threshold: float = SETTLING_THRESHOLD, t_end: float | None = None) -> float:
    """T_r(threshold): time [s] from t[0] after which |e| stays below ``threshold`` x its peak on [t0, t_end].

    ``e`` is the tracking error (K,) (any unit).  Sample convention of ``control.step_info``: the result is
    the time of the first sample after the last one with |e| >= threshold * peak.  Returns ``inf`` if the
    sample at ``t_end`` is still outside the band and 0.0 if e is identically zero.
    """
    t = _time_vector(t)
    e = _signal("e", e, t)
    threshold = positive("threshold", threshold)
    if threshold >= 1.0:
        raise ValueError(f"threshold must be in (0, 1), got {threshold}")
    te = _t_end(t, t_end)
    keep = t <= te + _T_EPS * max(1.0, abs(te))
    t, a = t[keep], np.abs(e[keep])
    peak = float(a.max())
    if peak == 0.0:
        return 0.0
    last_outside = int(np.flatnonzero(a >= threshold * peak)[-1])
    if last_outside == a.size - 1:
        return math.inf
    return float(t[last_outside + 1] - t[0])


def overshoot_pct(t, y, y_ref_level: float, y0: float, t_end: float | None = None) -> float:
    """Overshoot (%) of the step response y from ``y0`` to ``y_ref_level`` over [t[0], t_end].

    ``100 * max(0, max (y - y0) / (y_ref_level - y0) - 1)``, computed by ``control.step_info`` (python-control)
    on ``y - y0`` with ``yfinal = y_ref_level - y0``.  A response that never passes the level has 0 %
    overshoot.  Raises ``ValueError`` if the step is zero.
    """
    t = _time_vector(t)
    y = _signal("y", y, t)
    level = finite_scalar("y_ref_level", y_ref_level)
    y0 = finite_scalar("y0", y0)
    step = level - y0
    if step == 0.0:
        raise ValueError("y_ref_level equals y0: there is no step, the overshoot is undefined")
    te = _t_end(t, t_end)
    keep = t <= te + _T_EPS * max(1.0, abs(te))
    t, y = t[keep], y[keep]
    if np.max((y - y0) / step) <= 1.0:
        return 0.0  # never passes the level (step_info's rise-time search needs the 90 % crossing)
    info = control.step_info(y - y0, T=t, yfinal=step, SettlingTimeThreshold=SETTLING_THRESHOLD)
    return float(info["Overshoot"])


# --- candidate definitions, scored against the thesis (quadlib.reproduction.profiles) -------------------------
#
# The thesis defines neither column, so each candidate below is a reading of "Error (%)" or "T_r(5%)" that a
# MATLAB/Simulink user could have meant.  All take the error e (K,) (angles already wrapped), the reference
# y_ref (K,) on the sample times t (K,), and ``scale``, a constant normaliser replacing the reference where it
# is identically zero (the followers' yaw).

def _normaliser(name: str, value: float) -> float:
    if not np.isfinite(value) or value == 0.0:
        raise ValueError(f"{name} of the reference is {value}: the relative error is undefined (pass a scale)")
    return float(value)


def error_last_window_rms(t, e, y_ref, window: float = DEFAULT_WINDOW_S, scale: float | None = None) -> float:
    """Ours: 100 RMS(e) over the final ``window`` seconds / max|y_ref| (see :func:`error_pct`)."""
    t = _time_vector(t)
    e, y_ref = _signal("e", e, t), _signal("y_ref", y_ref, t)
    return error_pct(t, e + y_ref, y_ref, window, scale=scale)


def error_whole_run_rms(t, e, y_ref, window: float | None = None, scale: float | None = None) -> float:
    """100 RMS(e) over the whole run / max|y_ref| (``window`` unused)."""
    t = _time_vector(t)
    e, y_ref = _signal("e", e, t), _signal("y_ref", y_ref, t)
    norm = _normaliser("max|y_ref|", float(np.max(np.abs(y_ref))) if scale is None else positive("scale", scale))
    return float(100.0 * np.sqrt(np.mean(e ** 2)) / norm)


def error_whole_run_mean_abs(t, e, y_ref, window: float | None = None, scale: float | None = None) -> float:
    """100 mean|e| over the whole run / max|y_ref| (``window`` unused)."""
    t = _time_vector(t)
    e, y_ref = _signal("e", e, t), _signal("y_ref", y_ref, t)
    norm = _normaliser("max|y_ref|", float(np.max(np.abs(y_ref))) if scale is None else positive("scale", scale))
    return float(100.0 * np.mean(np.abs(e)) / norm)


def error_norm_relative(t, e, y_ref, window: float | None = None, scale: float | None = None) -> float:
    """100 ||e||_2 / ||y_ref||_2 over the whole run (MATLAB's ``norm(e)/norm(ref)``; with ``scale``,
    ||y_ref|| is replaced by scale sqrt(K))."""
    t = _time_vector(t)
    e, y_ref = _signal("e", e, t), _signal("y_ref", y_ref, t)
    ref_rms = float(np.sqrt(np.mean(y_ref ** 2))) if scale is None else positive("scale", scale)
    return float(100.0 * np.sqrt(np.mean(e ** 2)) / _normaliser("RMS(y_ref)", ref_rms))


def error_end_relative(t, e, y_ref, window: float | None = None, scale: float | None = None) -> float:
    """The relative error at the end of the run: 100 |e(t_f)| / |y_ref(t_f)| (``window`` unused)."""
    t = _time_vector(t)
    e, y_ref = _signal("e", e, t), _signal("y_ref", y_ref, t)
    norm = _normaliser("|y_ref(t_f)|", abs(float(y_ref[-1])) if scale is None else positive("scale", scale))
    return float(100.0 * abs(e[-1]) / norm)


def _last_exit(t: np.ndarray, outside: np.ndarray) -> float:
    """Time from t[0] to the first sample after the last one flagged ``outside`` (0 if none, inf if the last)."""
    idx = np.flatnonzero(outside)
    if idx.size == 0:
        return 0.0
    if idx[-1] == t.size - 1:
        return math.inf
    return float(t[idx[-1] + 1] - t[0])


def settling_peak_fraction(t, e, y_ref, threshold: float = SETTLING_THRESHOLD, scale: float | None = None) -> float:
    """Ours: |e| stays below ``threshold`` x its peak (see :func:`settling_time`; ``y_ref``, ``scale`` unused)."""
    return settling_time(t, e, threshold)


def settling_relative_reference(t, e, y_ref, threshold: float = SETTLING_THRESHOLD,
                                scale: float | None = None) -> float:
    """French 'temps de reponse a 5 %' on the relative error: the time after which
    |e(t)| <= threshold |y_ref(t)| for good (last sample with |e| > threshold |y_ref| plus one sample);
    ``scale`` replaces |y_ref(t)| by a constant."""
    t = _time_vector(t)
    e, y_ref = _signal("e", e, t), _signal("y_ref", y_ref, t)
    band = threshold * (np.abs(y_ref) if scale is None else positive("scale", scale))
    return _last_exit(t, np.abs(e) > band)


def settling_final_reference(t, e, y_ref, threshold: float = SETTLING_THRESHOLD,
                             scale: float | None = None) -> float:
    """Classical settling band around the final value: last time |e(t)| > threshold |y_ref(t_f)| (plus one
    sample); ``scale`` replaces |y_ref(t_f)|."""
    t = _time_vector(t)
    e, y_ref = _signal("e", e, t), _signal("y_ref", y_ref, t)
    band = threshold * (abs(float(y_ref[-1])) if scale is None else positive("scale", scale))
    return _last_exit(t, np.abs(e) > band)


#: Candidate definitions of the Error (%) column, by name ("last_window_rms" is ours, the as_written one).
ERROR_DEFINITIONS = {
    "last_window_rms": error_last_window_rms,
    "whole_run_rms": error_whole_run_rms,
    "whole_run_mean_abs": error_whole_run_mean_abs,
    "norm_relative": error_norm_relative,
    "end_relative": error_end_relative,
}
#: Candidate definitions of the T_r(5%) column, by name ("peak_fraction" is ours, the as_written one).
SETTLING_DEFINITIONS = {
    "peak_fraction": settling_peak_fraction,
    "relative_reference": settling_relative_reference,
    "final_reference": settling_final_reference,
}


def _definition(kind: str, name: str, table: dict):
    if name not in table:
        raise ValueError(f"{kind} must be one of {sorted(table)}, got {name!r}")
    return table[name]


# --- tables from a closed-loop Result ----------------------------------------------------------------------

def _state_index(name) -> State:
    if isinstance(name, State):
        return name
    if isinstance(name, (int, np.integer)) and not isinstance(name, bool) and 0 <= int(name) < N_STATES:
        return State(int(name))
    if isinstance(name, str) and name in STATE_NAMES:
        return State(STATE_NAMES.index(name))
    raise ValueError(f"unknown state/axis {name!r}; expected one of {STATE_NAMES}")


def _result_arrays(result, need_estimate: bool = False):
    t = _time_vector(getattr(result, "t", None))
    x = np.asarray(result.x, dtype=float)
    if x.shape != (t.size, N_STATES):
        raise ValueError(f"result.x must have shape (len(t), 12) = ({t.size}, 12) (unbatched run), got {x.shape}")
    if not need_estimate:
        x_ref = np.asarray(result.x_ref, dtype=float)
        if x_ref.shape != x.shape:
            raise ValueError(f"result.x_ref must have shape {x.shape}, got {x_ref.shape}")
        return t, x, x_ref
    if getattr(result, "x_hat", None) is None or getattr(result, "P_diag", None) is None:
        raise ValueError("result has no estimate (x_hat, P_diag): run it with an estimator")
    x_hat = np.asarray(result.x_hat, dtype=float)
    P_diag = np.asarray(result.P_diag, dtype=float)
    if x_hat.shape != x.shape or P_diag.shape != x.shape:
        raise ValueError(f"result.x_hat and result.P_diag must have shape {x.shape}")
    return t, x, x_hat, P_diag


def tracking_table(result, axes: Sequence[str] = ("x", "y", "z", "psi"), window: float | None = None,
                   yaw_switch_times: Iterable[float] | None = None,
                   threshold: float = SETTLING_THRESHOLD,
                   preview_s: float = 0.0, error_definition: str = "last_window_rms",
                   settling_definition: str = "peak_fraction",
                   yaw_step_time: float = 0.0) -> dict[str, dict[str, float | None]]:
    """Error (%), T_r(5%) [s] and Overshoot (%) per axis, structured like reported.json's tables.

    Returns ``{axis: {"error_pct": float, "tr5_s": float, "overshoot_pct": float | None}}``.

    * x, y, z (and any other non-yaw state): Error and T_r over the whole run, overshoot ``None``.
    * psi with ``yaw_switch_times`` (e.g. ``reference.yaw.switch_times(t_final)``) or a delayed first step:
      all three metrics on the first yaw step, made at ``yaw_step_time`` [s] (0, or the delayed step of the
      ``as_run`` profile) and held until the next switch: the samples with t < that switch (all of them if
      the run ends first).  T_r is counted from t[0] (the run's
      clock, as the thesis's 1.63 s hints), the overshoot on the step from the yaw at the step time to the
      reference level, the Error on the segment (for ``last_window_rms`` over its final ``min(window, half the
      step)`` seconds: a window containing a later switch would measure the next step's transient).
    * psi without switch times: like the other axes, plus the overshoot if the reference is constant and
      differs from the initial yaw (else ``None``).

    ``error_definition`` / ``settling_definition``: names in :data:`ERROR_DEFINITIONS` /
    :data:`SETTLING_DEFINITIONS` (default: ours).  ``window`` [s] defaults to ``min(DEFAULT_WINDOW_S, half the
    run)``.  Angle errors are wrapped.

    ``preview_s`` [s]: how far ahead the controller sees the reference (the NMPC's horizon N T; 0 for the
    PD).  A controller with preview starts turning towards the NEXT yaw level ``preview_s`` before the
    switch, so the first yaw step's segment ends ``preview_s`` before the next switch: the yaw metrics
    measure the response to the step, not the anticipation of the next one.
    """
    error_fn = _definition("error_definition", error_definition, ERROR_DEFINITIONS)
    settling_fn = _definition("settling_definition", settling_definition, SETTLING_DEFINITIONS)
    t, x, x_ref = _result_arrays(result)
    duration = float(t[-1] - t[0])
    window = min(DEFAULT_WINDOW_S, 0.5 * duration) if window is None else positive("window", window)
    step_time = finite_scalar("yaw_step_time", yaw_step_time)
    switches = np.sort(np.asarray(list(yaw_switch_times), dtype=float)) if yaw_switch_times is not None else np.zeros(0)
    if switches.size and not np.all(np.isfinite(switches)):
        raise ValueError("yaw_switch_times must be finite")
    step_tol = _T_EPS * max(1.0, abs(step_time))
    switches = switches[(switches > max(t[0], step_time) + step_tol) & (switches <= t[-1] + _T_EPS)]
    table: dict[str, dict[str, float | None]] = {}
    for axis in axes:
        i = _state_index(axis)
        name = STATE_NAMES[i]
        angular = i in ANGLE_STATES
        y, y_ref = x[:, i], x_ref[:, i]
        e = y_ref - y
        if angular:
            e = wrap_to_pi(e)
        overshoot: float | None = None
        if i == State.PSI and (switches.size or step_time > t[0] + step_tol):
            if preview_s < 0 or not np.isfinite(preview_s):
                raise ValueError(f"preview_s must be a finite number >= 0 [s], got {preview_s!r}")
            seg_end = switches[0] - preview_s if switches.size else math.inf
            seg = t < seg_end - _T_EPS * max(1.0, abs(seg_end)) if switches.size else np.ones(t.size, bool)
            step = seg & (t >= step_time - step_tol)
            ts, yrs, es = t[seg], y_ref[seg], e[seg]
            if np.count_nonzero(step) < 2:
                raise ValueError(f"the first yaw step [{step_time}, {seg_end}) holds fewer than 2 samples "
                                 f"(next switch {switches[0]} s, preview {preview_s} s)")
            w = min(window, 0.5 * float(t[step][-1] - t[step][0]))
            err = error_fn(ts, es, yrs, w)
            tr = settling_fn(ts, es, yrs, threshold)
            y_step, yr_step = y[step], y_ref[step]
            if np.ptp(yr_step) == 0.0 and yr_step[0] != y_step[0]:
                overshoot = overshoot_pct(t[step], y_step, float(yr_step[0]), float(y_step[0]))
        else:
            err = error_fn(t, e, y_ref, window)
            tr = settling_fn(t, e, y_ref, threshold)
            if i == State.PSI and np.ptp(y_ref) == 0.0 and y_ref[0] != y[0]:
                overshoot = overshoot_pct(t, y, float(y_ref[0]), float(y[0]))
        table[name] = {"error_pct": err, "tr5_s": tr, "overshoot_pct": overshoot}
    return table


# --- estimation quality --------------------------------------------------------------------------------------

def _estimation_error(result, t_start: float | None):
    t, x, x_hat, P_diag = _result_arrays(result, need_estimate=True)
    err = x_hat - x
    for i in ANGLE_STATES:
        err[:, i] = wrap_to_pi(err[:, i])
    keep = np.ones(t.size, bool) if t_start is None else t >= finite_scalar("t_start", t_start) - _T_EPS
    if not keep.any():
        raise ValueError(f"t_start={t_start} leaves no samples")
    if not np.all(np.isfinite(err[keep])) or not np.all(np.isfinite(P_diag[keep])):
        raise ValueError("result.x_hat / result.P_diag contain NaN/inf")
    return err[keep], P_diag[keep]


def estimation_rms(result, t_start: float | None = None) -> dict[str, float]:
    """RMS of the estimation error x_hat - x per state (angle errors wrapped), from ``t_start`` [s] on.

    Returns ``{state name: RMS}`` in the state's unit (m, m/s, rad, rad/s).
    """
    err, _ = _estimation_error(result, t_start)
    rms = np.sqrt(np.mean(err ** 2, axis=0))
    return {STATE_NAMES[i]: float(rms[i]) for i in State}


def fraction_within_3sigma(result, states: Sequence = (State.X, State.Y, State.Z), n_sigma: float = 3.0,
                           t_start: float | None = None) -> dict[str, float]:
    """Fraction of samples with |x_hat_i - x_i| <= n_sigma * sqrt(P_ii) per requested state.

    For a consistent filter with Gaussian errors the 3-sigma fraction is about 0.997; far lower values mean
    the filter is over-confident (P too small), values of exactly 1 with tiny errors mean it is very
    conservative.  ``states``: :class:`State` members or names.
    """
    n_sigma = positive("n_sigma", n_sigma)
    err, P_diag = _estimation_error(result, t_start)
    if np.any(P_diag < 0):
        raise ValueError("result.P_diag has negative variances")
    out = {}
    for s in states:
        i = _state_index(s)
        out[STATE_NAMES[i]] = float(np.mean(np.abs(err[:, i]) <= n_sigma * np.sqrt(P_diag[:, i])))
    return out


def follower_tracking_table(result, follower: int, window: float | None = None,
                            threshold: float = SETTLING_THRESHOLD, error_definition: str = "last_window_rms",
                            settling_definition: str = "peak_fraction") -> dict[str, dict[str, float | None]]:
    """Table 5.3/5.4 metrics of follower ``follower`` (1 = F1) of a
    :class:`quadlib.simulation.formation.FormationResult`.

    Axes x, y, z, psi (against the follower's reference: positions of (5.64), the leader's altitude and
    heading) and the velocity loops xdot, ydot (earth frame, against the formation controller's references)
    and psidot (the Euler yaw rate of (3.19) against psi'_ref of (5.25)).  Error (%) and T_r(5%) as in
    :func:`tracking_table` (definitions by name); the yaw reference is identically 0 in the thesis scenario,
    so it is normalised by :data:`ANGLE_SCALE` instead of the reference.  No overshoot (the thesis prints none).
    """
    from quadlib.vehicle.model import euler_rates

    error_fn = _definition("error_definition", error_definition, ERROR_DEFINITIONS)
    settling_fn = _definition("settling_definition", settling_definition, SETTLING_DEFINITIONS)
    t = _time_vector(result.t)
    i = int(follower)
    if not 1 <= i < result.x.shape[1]:
        raise ValueError(f"follower must be in 1..{result.x.shape[1] - 1} (0 is the leader), got {follower!r}")
    x, x_ref = result.x[:, i], result.x_ref[:, i]
    duration = float(t[-1] - t[0])
    window = min(DEFAULT_WINDOW_S, 0.5 * duration) if window is None else positive("window", window)
    signals = {name: (x[:, idx], x_ref[:, idx]) for name, idx in
               (("x", State.X), ("y", State.Y), ("z", State.Z), ("psi", State.PSI),
                ("xdot", State.XDOT), ("ydot", State.YDOT))}
    signals["psidot"] = (euler_rates(x)[:, 2], result.v_ref[:, i - 1, 2])
    table: dict[str, dict[str, float | None]] = {}
    for name, (y, y_ref) in signals.items():
        angular = name == "psi"
        e = wrap_to_pi(y_ref - y) if angular else y_ref - y
        scale = ANGLE_SCALE if angular else None
        table[name] = {"error_pct": error_fn(t, e, y_ref, window, scale=scale),
                       "tr5_s": settling_fn(t, e, y_ref, threshold, scale=scale)}
    return table
