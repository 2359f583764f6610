"""Tests of quadlib.reproduction.metrics on signals with known answers, and against python-control."""
from __future__ import annotations

import json
import math
from types import SimpleNamespace

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadlib.control.pd import CascadePD, PDGains
from quadlib.core.paths import THESIS_REPORTED
from quadlib.reproduction.metrics import (
    error_pct,
    estimation_rms,
    fraction_within_3sigma,
    overshoot_pct,
    settling_time,
    tracking_table,
)
from quadlib.simulation.closed_loop import run_closed_loop
from quadlib.vehicle.model import N_STATES, STATE_NAMES, State
from quadlib.vehicle.reference import chapter4_reference


def second_order_step(t, zeta: float, wn: float):
    """Unit step response of wn^2 / (s^2 + 2 zeta wn s + wn^2), 0 < zeta < 1."""
    wd = wn * np.sqrt(1 - zeta ** 2)
    return 1 - np.exp(-zeta * wn * t) / np.sqrt(1 - zeta ** 2) * np.sin(wd * t + np.arccos(zeta))


def analytic_overshoot(zeta: float) -> float:
    return 100 * np.exp(-zeta * np.pi / np.sqrt(1 - zeta ** 2))


# --- settling time ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("tau,e0", [(2.0, 0.3), (0.5, -4.0)])
def test_settling_time_of_exponential_decay_is_tau_ln20(tau, e0):
    dt = 1e-3
    t = np.arange(0, 10 * tau, dt)
    tr = settling_time(t, e0 * np.exp(-t / tau))
    assert tr == pytest.approx(tau * np.log(20), abs=dt)


@pytest.mark.parametrize("zeta,wn", [(0.3, 2.0), (0.6, 1.0), (0.9, 5.0)])
def test_settling_time_agrees_with_control_step_info(zeta, wn):
    sys = control.tf([wn ** 2], [1, 2 * zeta * wn, wn ** 2])
    T = np.linspace(0, 30 / (zeta * wn), 6001)
    T, y = control.step_response(sys, T)
    info = control.step_info(y, T=T, yfinal=1.0, SettlingTimeThreshold=0.05)
    assert settling_time(T, 1.0 - y, 0.05) == pytest.approx(info["SettlingTime"], abs=1e-12)


def test_settling_time_edge_cases():
    t = np.linspace(0, 10, 1001)
    assert settling_time(t, np.sin(t)) == math.inf          # never settles
    assert settling_time(t, np.zeros_like(t)) == 0.0         # nothing to settle
    e = np.exp(-t)
    e[t > 8] = 0.5                                           # leaves the band again at t = 8
    assert settling_time(t, e) == math.inf
    assert settling_time(t, e, t_end=7.9) == pytest.approx(np.log(20), abs=0.01)
    assert settling_time(t, e, threshold=0.6) == pytest.approx(t[np.argmax(np.exp(-t) < 0.6)], abs=1e-12)


@settings(max_examples=30, deadline=None)
@given(scale=st.floats(1e-3, 1e3), sign=st.sampled_from([-1.0, 1.0]), tau=st.floats(0.2, 3.0))
def test_settling_time_is_invariant_to_scaling_and_sign(scale, sign, tau):
    t = np.linspace(0, 20, 2001)
    e = np.exp(-t / tau) * np.cos(3 * t)
    assert settling_time(t, sign * scale * e) == settling_time(t, e)


# --- overshoot --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("zeta", [0.2, 0.5, 0.7])
@pytest.mark.parametrize("y0,level", [(0.0, 1.0), (0.0, 0.5), (2.0, 1.0)])
def test_overshoot_of_second_order_step_matches_analytic(zeta, y0, level):
    t = np.arange(0, 40, 1e-3)
    y = y0 + (level - y0) * second_order_step(t, zeta, wn=1.5)
    assert overshoot_pct(t, y, level, y0) == pytest.approx(analytic_overshoot(zeta), abs=1e-3)


def test_overshoot_agrees_with_control_and_handles_no_overshoot():
    sys = control.tf([4.0], [1, 1.6, 4.0])  # zeta = 0.4
    T, y = control.step_response(sys, np.linspace(0, 20, 4001))
    expected = control.step_info(y, T=T, yfinal=1.0)["Overshoot"]
    assert expected == pytest.approx(analytic_overshoot(0.4), abs=1e-3)
    assert overshoot_pct(T, 2.0 + 3.0 * y, 5.0, 2.0) == pytest.approx(expected, rel=1e-9)  # shifted and scaled
    t = np.linspace(0, 10, 1001)
    assert overshoot_pct(t, 0.5 * (1 - np.exp(-t)), 0.5, 0.0) == 0.0   # first order: none
    assert overshoot_pct(t, -0.1 * t, 0.5, 0.0) == 0.0                 # wrong direction: none
    with pytest.raises(ValueError, match="step"):
        overshoot_pct(t, np.ones_like(t), 1.0, 1.0)


# --- error (%) --------------------------------------------------------------------------------------------

def test_error_pct_of_constant_offset():
    t = np.arange(0, 100.001, 0.01)
    y_ref = 2 * np.sin(0.1 * t)
    y = y_ref + 0.05
    y[t < 50] += 1.0  # a transient outside the window does not count
    assert error_pct(t, y, y_ref, window=40.0) == pytest.approx(100 * 0.05 / 2.0, rel=1e-9)
    assert error_pct(t, y, y_ref, window=10.0, t_end=45.0) == pytest.approx(100 * 1.05 / 2.0, rel=1e-9)
    assert error_pct(t, y_ref, y_ref, window=5.0) == 0.0


def test_error_pct_wraps_angles():
    t = np.linspace(0, 10, 101)
    y = np.full_like(t, np.pi - 0.005)
    y_ref = np.full_like(t, -np.pi + 0.005)
    assert error_pct(t, y, y_ref, 5.0, angular=True) == pytest.approx(100 * 0.01 / (np.pi - 0.005))
    assert error_pct(t, y, y_ref, 5.0) > 100.0


@pytest.mark.parametrize("call,match", [
    (lambda t, y: error_pct(t, y[:-1], y, 1.0), "y"),
    (lambda t, y: error_pct(t, y, y, 0.0), "window"),
    (lambda t, y: error_pct(t, y, y, -1.0), "window"),
    (lambda t, y: error_pct(t, y, y, 100.0), "window"),
    (lambda t, y: error_pct(t, np.where(t > 5, np.nan, y), y, 1.0), "finite"),
    (lambda t, y: error_pct(t[::-1], y, y, 1.0), "increasing"),
    (lambda t, y: error_pct(t, y, np.zeros_like(y), 1.0), "zero"),
    (lambda t, y: settling_time(t, y[:-2]), "e"),
    (lambda t, y: settling_time(t, y, threshold=1.5), "threshold"),
    (lambda t, y: settling_time(t, np.where(t > 5, np.inf, y)), "finite"),
    (lambda t, y: overshoot_pct(t, y, 1.0, 0.0, t_end=20.0), "t_end"),
    (lambda t, y: overshoot_pct(t[:3], y, 1.0, 0.0), "y"),
])
def test_bad_input_raises_value_error(call, match):
    t = np.linspace(0, 10, 101)
    with pytest.raises(ValueError, match=match):
        call(t, 1.0 + np.sin(t))


# --- tables from a Result -----------------------------------------------------------------------------------

def synthetic_result():
    """x tracks a sine after a 0.3 m exponential transient with a 1 cm offset; psi is a known 2nd-order step."""
    t = np.arange(0, 40.0 + 1e-9, 0.01)
    x_ref = np.zeros((t.size, N_STATES))
    x = np.zeros_like(x_ref)
    x_ref[:, State.X] = 2 * np.sin(0.1 * t)
    x[:, State.X] = x_ref[:, State.X] - 0.3 * np.exp(-t / 2.0) - 0.01
    x_ref[:, State.Z] = 0.1 * t
    x[:, State.Z] = 0.1 * t
    x_ref[:, State.PSI] = np.where(t < 20.0, 0.5, 0.0)
    x[:, State.PSI] = np.where(t < 20.0, 0.5 * second_order_step(t, 0.5, 2.0), 3.0)  # junk after the switch
    return SimpleNamespace(t=t, x=x, x_ref=x_ref, x_hat=None, P_diag=None)


def test_tracking_table_on_known_signals():
    res = synthetic_result()
    table = tracking_table(res, axes=("x", "z", "psi"), window=10.0, yaw_switch_times=[20.0, 40.0])
    assert table["x"]["error_pct"] == pytest.approx(100 * 0.01 / 2.0, rel=1e-5)  # exp(-t/2) tail ~1e-7
    # |e| = 0.3 exp(-t/2) + 0.01 enters the band 0.05 * 0.31 when exp(-t/2) = 0.0055 / 0.3
    assert table["x"]["tr5_s"] == pytest.approx(2.0 * np.log(0.3 / (0.05 * 0.31 - 0.01)), abs=0.01)
    assert table["x"]["overshoot_pct"] is None
    assert table["z"] == {"error_pct": 0.0, "tr5_s": 0.0, "overshoot_pct": None}
    psi = table["psi"]
    assert psi["overshoot_pct"] == pytest.approx(analytic_overshoot(0.5), abs=1e-2)
    first = res.t < 20.0
    assert psi["tr5_s"] == pytest.approx(settling_time(res.t[first], 0.5 - res.x[first, State.PSI]), abs=1e-12)
    assert 1.0 < psi["tr5_s"] < 5.0
    assert psi["error_pct"] < 1e-3  # the junk after the switch is not in the window


def test_tracking_table_structure_matches_reported_json():
    reported = json.loads(THESIS_REPORTED.read_text())["table_4_5_full_state"]["PD"]
    ref = chapter4_reference()
    x0 = np.zeros(N_STATES)
    x0[State.X] = x0[State.Y] = 0.3
    res = run_closed_loop(CascadePD(PDGains.thesis_table_4_3(), ref, 0.01), ref, x0, 12.0, 0.01)
    table = tracking_table(res, yaw_switch_times=ref.yaw.switch_times(12.0))
    assert set(table) == set(reported)
    for axis in reported:
        assert set(table[axis]) == set(reported[axis])
        assert (table[axis]["overshoot_pct"] is None) == (reported[axis]["overshoot_pct"] is None)
        assert np.isfinite(table[axis]["error_pct"]) and table[axis]["tr5_s"] < 12.0
    assert table["psi"]["overshoot_pct"] < 1.0  # the PD yaw loop (zeta ~ 1) does not overshoot


def test_tracking_table_rejects_bad_axes_and_batches():
    res = synthetic_result()
    with pytest.raises(ValueError, match="psidot"):
        tracking_table(res, axes=("psidot",))
    batched = SimpleNamespace(t=res.t, x=np.stack([res.x, res.x], axis=1), x_ref=res.x_ref)
    with pytest.raises(ValueError, match="result.x"):
        tracking_table(batched)


# --- estimation metrics ---------------------------------------------------------------------------------------

def test_estimation_rms_and_3sigma_fraction():
    rng = np.random.default_rng(0)
    n = 20000
    t = np.arange(n) * 0.01
    x = rng.normal(size=(n, N_STATES))
    sigma = np.linspace(0.1, 1.2, N_STATES)
    err = rng.normal(size=(n, N_STATES)) * sigma
    x_hat = x + err
    x[:, State.PSI], x_hat[:, State.PSI] = -np.pi + 0.005, np.pi - 0.005  # wrapped error 0.01 rad
    P_diag = np.tile(sigma ** 2, (n, 1))
    res = SimpleNamespace(t=t, x=x, x_ref=x, x_hat=x_hat, P_diag=P_diag)
    rms = estimation_rms(res)
    assert set(rms) == set(STATE_NAMES)
    assert rms["psi"] == pytest.approx(0.01)
    assert rms["x"] == pytest.approx(sigma[State.X], rel=0.03)
    frac = fraction_within_3sigma(res, (State.X, "zdot", State.R))
    assert set(frac) == {"x", "zdot", "r"}
    for v in frac.values():
        assert v == pytest.approx(0.9973, abs=0.002)
    overconfident = SimpleNamespace(t=t, x=x, x_ref=x, x_hat=x_hat, P_diag=P_diag / 100)
    assert fraction_within_3sigma(overconfident)["y"] == pytest.approx(0.2358, abs=0.01)  # P(|N| < 0.3)
    assert estimation_rms(res, t_start=100.0)["x"] == pytest.approx(
        np.sqrt(np.mean(err[t >= 100.0, State.X] ** 2)))
    with pytest.raises(ValueError, match="estimate"):
        estimation_rms(SimpleNamespace(t=t, x=x, x_ref=x, x_hat=None, P_diag=None))
    with pytest.raises(ValueError, match="state"):
        fraction_within_3sigma(res, ("w",))



def test_yaw_segment_ends_before_the_preview_of_the_next_step():
    """With preview, the anticipation of the next yaw step must not count as the response to this one."""
    from types import SimpleNamespace
    t = np.arange(0.0, 20.0, 0.05)
    x = np.zeros((t.size, 12)); x_ref = np.zeros((t.size, 12))
    x_ref[:, State.PSI] = np.where(t < 10.0, 0.5, 0.0)
    x[:, State.PSI] = 0.5 * (1 - np.exp(-t / 0.3))
    x[t >= 5.0, State.PSI] -= 0.05 * (t[t >= 5.0] - 5.0) / 5.0  # drifts towards the next level
    run = SimpleNamespace(t=t, x=x, x_ref=x_ref)
    naive = tracking_table(run, axes=("psi",), yaw_switch_times=[10.0])["psi"]
    aware = tracking_table(run, axes=("psi",), yaw_switch_times=[10.0], preview_s=5.0)["psi"]
    assert naive["tr5_s"] == np.inf and naive["error_pct"] > 1.0
    assert aware["tr5_s"] == pytest.approx(0.3 * np.log(20), abs=0.06) and aware["error_pct"] < 0.05
    with pytest.raises(ValueError, match="preview_s"):
        tracking_table(run, axes=("psi",), yaw_switch_times=[10.0], preview_s=-1.0)


# --- candidate definitions on analytic signals --------------------------------------------------------------

from quadlib.reproduction.metrics import (  # noqa: E402
    ERROR_DEFINITIONS,
    SETTLING_DEFINITIONS,
    error_end_relative,
    error_norm_relative,
    error_whole_run_mean_abs,
    error_whole_run_rms,
    settling_final_reference,
    settling_relative_reference,
)


def test_error_candidates_on_a_ramp_with_a_constant_lag():
    t = np.linspace(0.0, 20.0, 2001)
    y_ref = 0.1 * t
    e = np.full(t.size, 0.022)                                   # the lag k_D/k_P z'_ref of a D on -z'
    assert error_end_relative(t, e, y_ref) == pytest.approx(100 * 0.022 / 2.0)
    assert error_whole_run_rms(t, e, y_ref) == pytest.approx(100 * 0.022 / 2.0)
    assert error_whole_run_mean_abs(t, -e, y_ref) == pytest.approx(100 * 0.022 / 2.0)
    assert error_norm_relative(t, e, y_ref) == pytest.approx(100 * 0.022 / np.sqrt(np.mean(y_ref ** 2)))
    assert ERROR_DEFINITIONS["last_window_rms"](t, e, y_ref, 10.0) == pytest.approx(100 * 0.022 / 2.0)
    assert error_end_relative(t, e, np.zeros(t.size), scale=np.pi) == pytest.approx(100 * 0.022 / np.pi)
    with pytest.raises(ValueError, match="undefined"):
        error_end_relative(t, e, np.zeros(t.size))


def test_error_candidates_tell_transient_from_steady_state():
    t = np.linspace(0.0, 20.0, 20001)
    e = np.exp(-t)                                               # decays to ~2e-9
    y_ref = np.ones(t.size)
    assert error_end_relative(t, e, y_ref) == pytest.approx(100 * np.exp(-20.0))
    assert error_whole_run_mean_abs(t, e, y_ref) == pytest.approx(100 * (1 - np.exp(-20)) / 20, rel=1e-3)
    assert error_whole_run_rms(t, e, y_ref) == pytest.approx(100 * np.sqrt((1 - np.exp(-40)) / 40), rel=1e-3)


def test_relative_reference_settling_of_a_lag_on_a_ramp_is_lag_over_threshold_slope():
    dt = 1e-3
    t = np.arange(0.0, 20.0 + dt / 2, dt)
    e = np.full(t.size, 0.022)
    # |e| > 0.05 * 0.1 t until t = 0.022 / 0.005 = 4.4 s (French 'temps de reponse a 5 %')
    assert settling_relative_reference(t, e, 0.1 * t) == pytest.approx(4.4, abs=2 * dt)
    # against the final reference 0.05 * 2 m = 0.1 m the lag is always inside the band
    assert settling_final_reference(t, e, 0.1 * t) == 0.0
    # ours (5 % of the peak error) never settles on a constant error
    assert SETTLING_DEFINITIONS["peak_fraction"](t, e, 0.1 * t) == math.inf


def test_relative_reference_settling_of_a_delayed_step():
    dt = 1e-3
    t = np.arange(0.0, 10.0, dt)
    y_ref = np.where(t >= 1.0, 0.5, 0.0)
    y = np.where(t >= 1.0, 0.5 * (1 - np.exp(-(t - 1.0) / 0.2)), 0.0)
    tr = settling_relative_reference(t, y_ref - y, y_ref)
    assert tr == pytest.approx(1.0 + 0.2 * np.log(20), abs=2 * dt)          # counted from t = 0
    assert settling_relative_reference(t, y_ref - y, y_ref, scale=0.5) == pytest.approx(tr)


def test_unknown_definition_names_are_refused():
    r = SimpleNamespace(t=np.linspace(0, 1, 11), x=np.zeros((11, N_STATES)), x_ref=np.ones((11, N_STATES)))
    with pytest.raises(ValueError, match="error_definition must be one of"):
        tracking_table(r, axes=("x",), error_definition="max_abs")
    with pytest.raises(ValueError, match="settling_definition must be one of"):
        tracking_table(r, axes=("x",), settling_definition="rise")
