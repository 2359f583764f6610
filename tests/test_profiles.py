"""Each as_run switch changes what it claims to change; the profiles and their scoring."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from quadlib.control.pd import CascadePD, PDGains
from quadlib.estimation.ekf import EKF, EKFSettings, exact_continuous_jacobian
from quadlib.reproduction import profile_evidence as E
from quadlib.reproduction import profiles as P
from quadlib.reproduction.results import thesis_reported
from quadlib.simulation.closed_loop import run_closed_loop
from quadlib.simulation.scenarios import chapter4_x0
from quadlib.tuning.ga import GAConfig, total_cost
from quadlib.vehicle.model import N_STATES, State, dynamics, hover_input, hover_state, plant_step
from quadlib.vehicle.params import QuadParams
from quadlib.vehicle.reference import ConstantYaw, Helix, YawSquareWave


# --- PD derivative on the measurement ---------------------------------------------------------------------

def _climb(derivative: str, t_final: float = 30.0):
    """Cascade PD (Table 4.3 gains) on the vertical ramp z_ref = 0.1 t, starting on the ramp."""
    ref = Helix(radius=0.0, omega=0.1, climb_rate=0.1, yaw=ConstantYaw(0.0))
    gains = PDGains.thesis_table_4_3()
    pd = CascadePD(gains, ref, 0.01, derivative=derivative)
    x0 = ref.states(0.0)
    return gains, run_closed_loop(pd, ref, x0, t_final, 0.01)


def test_d_on_measurement_leaves_the_lag_kd_over_kp_times_the_climb_rate():
    gains, r = _climb("measurement")
    lag = r.x_ref[-1, State.Z] - r.x[-1, State.Z]
    assert lag == pytest.approx(gains.kd_z / gains.kp_z * 0.1, rel=1e-4)      # 0.02197 m


def test_d_on_error_tracks_the_ramp_without_lag():
    _, r = _climb("error")
    assert abs(r.x_ref[-1, State.Z] - r.x[-1, State.Z]) < 1e-6


def test_d_on_measurement_acts_on_minus_the_rates():
    ref = Helix()
    x = hover_state((0.1, -0.2, 0.3))
    x[[State.XDOT, State.YDOT, State.ZDOT]] = (0.3, -0.1, 0.2)
    x[[State.P, State.Q]] = (0.05, -0.04)
    gains = PDGains(1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0)
    on_meas = CascadePD(gains, ref, 0.01, derivative="measurement")
    on_err = CascadePD(gains, ref, 0.01, derivative="error")
    u_m, u_e = on_meas(0.0, x), on_err(0.0, x)
    r = ref.states(0.0)
    p = QuadParams()
    # altitude (4.10) with k_D on -z' instead of on z'_ref - z'
    assert u_m[0] - u_e[0] == pytest.approx(-gains.kd_z * r[State.ZDOT] / 1.0, rel=1e-12)
    assert u_m[0] == pytest.approx(p.m * p.g + gains.kp_z * (r[State.Z] - x[State.Z]) - gains.kd_z * x[State.ZDOT])
    with pytest.raises(ValueError, match="derivative must be one of"):
        CascadePD(gains, ref, 0.01, derivative="reference")


# --- Euler plant (4.49) ------------------------------------------------------------------------------------

def test_euler_plant_matches_4_49_step_for_step():
    p = QuadParams()
    ref = Helix()
    r = run_closed_loop(CascadePD(PDGains.thesis_table_4_3(), ref, 0.01), ref, chapter4_x0(), 2.0, 0.01, p,
                        integrator="euler")
    expected = r.x[:-1] + 0.01 * dynamics(r.x[:-1], r.u, p)                     # X(k) = f(X(k-1), U(k-1))
    np.testing.assert_allclose(r.x[1:], expected, rtol=0, atol=1e-12)
    assert r.meta["integrator"] == "euler" and r.meta["substeps"] == 1


def test_euler_and_rk4_plants_differ_and_bad_integrator_is_refused():
    p = QuadParams()
    x = hover_state()
    x[State.P] = 0.5
    u = hover_input(p) + np.array([0.1, 0.01, 0.0, 0.0])
    euler, rk4 = plant_step(x, u, 0.05, p, integrator="euler"), plant_step(x, u, 0.05, p)
    assert np.max(np.abs(euler - rk4)) > 1e-6
    with pytest.raises(ValueError, match="integrator must be one of"):
        plant_step(x, u, 0.05, p, integrator="heun")


# --- yaw step time ---------------------------------------------------------------------------------------

def test_yaw_first_step_at_one_second():
    yaw = YawSquareWave(first_step=1.0)
    t = np.array([0.0, 0.99, 1.0, 10.99, 11.0, 20.99, 21.0])
    np.testing.assert_array_equal(yaw(t), [0, 0, 0.5, 0.5, 0, 0, 0.5])
    np.testing.assert_allclose(yaw.switch_times(25.0), [1.0, 11.0, 21.0])
    np.testing.assert_allclose(YawSquareWave().switch_times(25.0), [10.0, 20.0])
    assert P.reference(P.AS_RUN).yaw.first_step == 1.0 and P.reference(P.AS_WRITTEN).yaw.first_step == 0.0
    with pytest.raises(ValueError, match="first_step"):
        YawSquareWave(first_step=-1.0)


def test_yaw_settling_is_counted_from_t0_and_includes_the_delay():
    """The same PD yaw response, step at 0 or at 1 s: T_r differs by the delay (the thesis's 1.63 s hint)."""
    trs = []
    for step in (0.0, 1.0):
        profile = replace(P.AS_WRITTEN, t_final=8.0, yaw_first_step=step)
        table = P.profile_table(profile, "table_4_5_full_state", {"PD": P.run_chapter4(profile, "PD")})
        trs.append(table["PD"]["psi"]["tr5_s"])
        assert table["PD"]["psi"]["overshoot_pct"] is not None
    assert trs[1] - trs[0] == pytest.approx(1.0, abs=0.02)


# --- EKF process noise per sample vs per second -------------------------------------------------------------

@pytest.mark.parametrize("basis,factor", [("sample", 1.0), ("second", 0.05)])
def test_ekf_q_per_sample_or_per_second(basis, factor):
    settings = EKFSettings.thesis_4_79(0.05, q_time_basis=basis)
    ekf = EKF(settings, x0=hover_state())
    P0 = ekf.P.copy()
    ekf.predict(hover_input())
    Phi = np.eye(N_STATES) + 0.05 * exact_continuous_jacobian(hover_state(), hover_input())
    np.testing.assert_allclose(ekf.P - Phi @ P0 @ Phi.T, factor * settings.Q, atol=1e-15)
    with pytest.raises(ValueError, match="q_time_basis"):
        EKFSettings(dt=0.05, q_time_basis="minute")


# --- GA cost: literal thrust term and the inferred w2 --------------------------------------------------------

def test_inferred_w2_reproduces_the_printed_min_cost():
    profile = replace(P.AS_RUN, t_final=20.0)
    w2 = P.inferred_w2(profile)
    assert 0.0 < w2 < 1.0
    config = P.ga_config(profile)
    assert config.w2 == pytest.approx(w2) and config.thrust_cost == "literal"
    cost = total_cost(PDGains.thesis_table_4_3().as_array(), P.reference(profile), chapter4_x0(), config)[0]
    assert cost == pytest.approx(P.THESIS_MIN_JG, rel=1e-9)


def test_literal_thrust_cost_adds_the_hover_thrust_terms():
    ref, x0, g = Helix(), chapter4_x0(), PDGains.thesis_table_4_3().as_array()
    base = GAConfig(t_final=2.0)
    corrective = total_cost(g, ref, x0, base)[0]
    literal = total_cost(g, ref, x0, replace(base, thrust_cost="literal"))[0]
    # sum u1^2 - (u1 - mg)^2 = sum (2 u1 mg - (mg)^2): at least (mg)^2 t_f when u1 ~ mg
    mg = QuadParams().hover_thrust
    assert literal - corrective == pytest.approx(base.w2 * mg ** 2 * 2.0, rel=0.05)
    with pytest.raises(ValueError, match="thrust_cost"):
        GAConfig(thrust_cost="squared")


# --- profiles --------------------------------------------------------------------------------------------

def test_profiles_by_name_and_unknown_name():
    assert P.get_profile("as_written") == P.AS_WRITTEN and P.get_profile("as_run") == P.AS_RUN
    with pytest.raises(ValueError, match="unknown profile 'as_planned'"):
        P.get_profile("as_planned")
    with pytest.raises(ValueError, match="Profile.pd_derivative"):
        P.Profile("x", pd_derivative="reference")
    with pytest.raises(ValueError, match="unknown switch"):
        P.without_switch(P.AS_RUN, "nothing")


def test_as_run_is_made_of_its_switches_and_without_switch_turns_only_one_off():
    for switch in P.SWITCHES:
        assert all(getattr(P.AS_RUN, f) == v != getattr(P.AS_WRITTEN, f) for f, v in switch.values.items())
        reduced = P.without_switch(P.AS_RUN, switch.name)
        for f in P.Profile.__dataclass_fields__:
            if f != "name":
                assert getattr(reduced, f) == getattr(P.AS_WRITTEN if f in switch.fields else P.AS_RUN, f)
        assert switch.evidence and switch.verdict
    for switch in P.DROPPED_SWITCHES:
        assert all(getattr(P.AS_RUN, f) == getattr(P.AS_WRITTEN, f) for f in switch.fields)
        assert all(getattr(P.with_switch(P.AS_RUN, switch.name), f) == v for f, v in switch.values.items())
    changed = {f for f in P.Profile.__dataclass_fields__ if getattr(P.AS_RUN, f) != getattr(P.AS_WRITTEN, f)}
    assert changed == {"name"} | {f for s in P.SWITCHES for f in s.fields}


def test_score_cells_counts_factor_2_and_median_log_distance():
    thesis = thesis_reported()["table_4_5_full_state"]
    ours = {"table_4_5_full_state": {c: {a: {m: (v * 1.5 if a != "x" else v * 3.0) if v is not None else None
                                             for m, v in cells.items()} for a, cells in axes.items()}
                                     for c, axes in thesis.items()}}
    score = E.score_cells(ours, ("table_4_5_full_state",))
    assert score["n_cells"] == 16
    assert score["n_within_factor_2"] == 12                                      # x (4 cells) is 3x off
    assert score["median_abs_log10"] == pytest.approx(math.log10(1.5))
    ours["table_4_5_full_state"]["PD"]["z"]["error_pct"] = 0.0                    # zero: infinitely far
    cell = [c for c in E.score_cells(ours, ("table_4_5_full_state",))["cells"]
            if c["controller"] == "PD" and c["axis"] == "z" and c["metric"] == "error_pct"][0]
    assert cell["abs_log10"] == math.inf


def test_as_run_reproduces_the_pd_altitude_cells():
    """The headline of the reconstruction: the PD z cells of Table 4.5 from the lag of a D term on -z'."""
    runs = {"PD": P.run_chapter4(P.AS_RUN, "PD")}
    table = P.profile_table(P.AS_RUN, "table_4_5_full_state", runs)["PD"]
    assert table["z"]["error_pct"] == pytest.approx(1.0992, rel=0.01)
    assert table["z"]["tr5_s"] == pytest.approx(4.45, abs=0.1)
    assert table["psi"]["tr5_s"] == pytest.approx(1.63, abs=0.05)
    written = P.profile_table(P.AS_WRITTEN, "table_4_5_full_state", {"PD": P.run_chapter4(P.AS_WRITTEN, "PD")})["PD"]
    assert written["z"]["error_pct"] < 1e-3


# --- the PROFILE parameter of notebooks 02-05 and its folders ------------------------------------------------

@pytest.mark.parametrize("value", ["as_planned", "AS_RUN", None, 1])
def test_profile_parameter_is_validated(value):
    with pytest.raises(ValueError, match=r"PROFILE must be one of \['as_run', 'as_written'\], got"):
        P.profile_parameter(value)
    assert P.profile_parameter("as_run") is P.AS_RUN and P.profile_parameter("as_written") is P.AS_WRITTEN


def test_output_dirs_keep_as_written_at_the_top_and_as_run_apart(tmp_path):
    assert P.output_dirs("as_written", tmp_path) == (tmp_path / "figures", tmp_path / "results")
    figures, results = P.output_dirs(P.AS_RUN, tmp_path)
    assert (figures, results) == (tmp_path / "figures" / "as_run", tmp_path / "results" / "as_run")
    assert figures.is_dir() and results.is_dir()
    with pytest.raises(ValueError, match="PROFILE must be one of"):
        P.output_dirs("as_planned", tmp_path)


def test_notebook_profile_moves_the_outputs_and_takes_the_profile_length(tmp_path):
    from quadlib.reproduction import notebook
    ctx = notebook.setup(False, 0, 60.0, tmp_path)
    profile, same = P.notebook_profile("as_written", ctx)
    assert profile is P.AS_WRITTEN and same == ctx
    profile, run_ctx = P.notebook_profile("as_run", ctx)
    assert run_ctx.results_dir == tmp_path / "results" / "as_run" and run_ctx.t_final == 20.0
    quick = notebook.setup(True, 0, 6.0, tmp_path)
    assert P.notebook_profile("as_run", quick)[1].t_final == 6.0


# --- chapter 5 takes the switches -------------------------------------------------------------------------

def _follower_climb(derivative: str, t_final: float = 30.0):
    """Follower PD (Table 5.1 gains) holding v_ref = 0 while its altitude reference climbs at 0.1 m/s."""
    from quadlib.formation.follower_pd import FollowerPD, FollowerPDGains
    gains = FollowerPDGains.thesis_table_5_1()
    pd, p, dt = FollowerPD(gains, 0.01, derivative=derivative), QuadParams(), 0.01
    x = hover_state()
    x[State.ZDOT] = 0.1
    for k in range(int(t_final / dt)):
        u = pd(x, np.zeros(3), 0.1 * k * dt, 0.1)
        x = plant_step(x, u, dt, p)
    return gains, 0.1 * t_final - x[State.Z]


def test_follower_pd_d_on_measurement_leaves_the_lag_kd_over_kp_times_the_climb_rate():
    gains, lag = _follower_climb("measurement")
    assert lag == pytest.approx(gains.kd_z / gains.kp_z * 0.1, rel=1e-3)       # 0.0375 m: Table 5.3's 1.8758 %
    assert abs(_follower_climb("error")[1]) < 1e-5
    from quadlib.formation.follower_pd import FollowerPD, FollowerPDGains
    with pytest.raises(ValueError, match="derivative must be one of"):
        FollowerPD(FollowerPDGains.thesis_table_5_1(), 0.01, derivative="reference")


def test_chapter5_under_as_run_flies_the_euler_plant_and_the_d_on_measurement_pds():
    from quadlib.formation.follower_pd import FollowerPDGains
    profile = replace(P.AS_RUN, t_final=20.0)
    run = P.run_chapter5(profile, "PD")
    assert run.meta["pd_derivative"] == "measurement" and run.meta["plant_integrator"] == "euler"
    p = QuadParams()
    for i in range(3):                                                           # (4.49) step for step, every agent
        np.testing.assert_allclose(run.x[1:, i], run.x[:-1, i] + 0.01 * dynamics(run.x[:-1, i], run.u[:, i], p),
                                   rtol=0, atol=1e-12)
    g, leader = FollowerPDGains.thesis_table_5_1(), PDGains.thesis_table_4_3()
    assert run.x_ref[-1, 0, State.Z] - run.x[-1, 0, State.Z] == pytest.approx(leader.kd_z / leader.kp_z * 0.1, rel=0.02)
    for i in (1, 2):       # the followers' z cell of Table 5.3 (their reference: the leader's altitude)
        assert run.x_ref[-1, i, State.Z] - run.x[-1, i, State.Z] == pytest.approx(g.kd_z / g.kp_z * 0.1, rel=0.02)
    written = P.run_chapter5(replace(P.AS_WRITTEN, t_final=2.0), "PD")
    assert "pd_derivative" not in written.meta and "plant_integrator" not in written.meta


def test_table_evidence_scores_the_table_and_every_candidate_on_the_same_runs():
    profile = replace(P.AS_RUN, t_final=6.0)
    runs = {"PD": P.run_chapter4(profile, "PD"), "NMPC": P.run_chapter4(profile, "NMPC",
                                                                         nmpc_settings=P.NMPCSettings(horizon=20))}
    ev = E.table_evidence(profile, "table_4_5_full_state", runs, ablate=False)
    assert ev["n_runs"] == 2 and "ablation" not in ev                            # nothing re-simulated
    assert set(ev["candidates"]["error_pct"]) == set(P.ERROR_DEFINITIONS)
    assert ev["candidates"]["error_pct"]["end_relative"]["n_cells"] == ev["score"]["n_cells"] // 2
