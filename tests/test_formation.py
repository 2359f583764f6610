"""Chapter 5: formation kinematics and controller (quadlib.formation.geometry), follower PD and its GA
(quadlib.formation.follower_pd), the multi-agent engine (quadlib.simulation.formation)."""
import json
from dataclasses import replace

import numpy as np
import pytest

from quadlib.core.paths import THESIS_REPORTED
from quadlib.estimation.noise import NoiseModel
from quadlib.formation.follower_pd import FOLLOWER_GAIN_NAMES, FollowerPD, FollowerPDGains
from quadlib.formation.geometry import (
    FormationGeometry,
    V,
    body_to_earth,
    body_velocity_reference_to_earth,
    desired_position,
    earth_to_body,
    error_model,
    error_model_B_inverse,
    formation_error,
    formation_velocity,
    leader_motion,
    lyapunov,
)
from quadlib.formation.references import follower_reference_horizon, naive_leader_prediction, pd_follower_reference
from quadlib.simulation.formation import NOT_NMPC, AgentSpec, FormationResult, FormationScenario, run_formation
from quadlib.tuning.follower import (
    FollowerGAConfig,
    FollowerTuningCase,
    follower_cost_terms,
    leader_trajectory,
    tune_follower_pd,
)
from quadlib.vehicle.model import N_STATES, State
from quadlib.vehicle.params import QuadParams

SQRT8 = 2.0 * np.sqrt(2.0)


# --- smooth random planar trajectories (analytic derivatives) -------------------------------------------

def _smooth(rng, n_terms=3):
    """Random sum of sinusoids s(t) and its derivative."""
    a, w, ph = rng.uniform(-1, 1, n_terms), rng.uniform(0.2, 1.5, n_terms), rng.uniform(0, 2 * np.pi, n_terms)
    return (lambda t: np.sum(a * np.sin(np.multiply.outer(t, w) + ph), axis=-1),
            lambda t: np.sum(a * w * np.cos(np.multiply.outer(t, w) + ph), axis=-1))


def _planar_states(t, x, y, psi):
    """12-states (len(t), 12) with position, velocity, heading and r = psi' (phi = theta = 0)."""
    out = np.zeros(np.shape(t) + (N_STATES,))
    out[..., State.X], out[..., State.XDOT] = x[0](t), x[1](t)
    out[..., State.Y], out[..., State.YDOT] = y[0](t), y[1](t)
    out[..., State.PSI], out[..., State.R] = psi[0](t), psi[1](t)   # psi' = r at zero roll/pitch (3.20)
    return out


# --- formation controller (5.25) --------------------------------------------------------------------------

def test_zero_error_returns_leader_velocity(rng):
    for _ in range(20):
        xl = np.zeros(N_STATES)
        xl[[State.X, State.Y, State.XDOT, State.YDOT]] = rng.normal(size=4)
        xl[State.PSI] = rng.uniform(-np.pi, np.pi)
        v_lx, v_ly, psidot = leader_motion(xl)
        assert psidot == 0.0
        lam_d = rng.uniform(-3, 3, 2)
        v = formation_velocity(np.zeros(3), lam_d, [v_lx, v_ly], psidot)
        np.testing.assert_allclose(v, [v_lx, v_ly, 0.0], atol=1e-14)
        # ... and in the earth frame it is exactly the leader's velocity (follower heading = leader's)
        np.testing.assert_allclose(body_velocity_reference_to_earth(v, xl[State.PSI]),
                                   xl[[State.XDOT, State.YDOT]], atol=1e-14)
        # a turning leader: e = 0 gives the rigid-body velocity v_L + psi' x lambda^d
        w = rng.normal()
        v = formation_velocity(np.zeros(3), lam_d, [v_lx, v_ly], w)
        np.testing.assert_allclose(v, [v_lx - w * lam_d[1], v_ly + w * lam_d[0], w], atol=1e-14)


def test_B_inverse_and_frames(rng):
    e = rng.normal(size=(50, 3))
    yaw = rng.uniform(-1, 1, 50)
    _, B = error_model(e, rng.normal(size=(50, 2)), rng.normal(size=(50, 2)), rng.normal(size=50), yaw)
    np.testing.assert_allclose(B @ error_model_B_inverse(e, yaw), np.broadcast_to(np.eye(3), (50, 3, 3)), atol=1e-14)
    vx, vy, psi = rng.normal(size=(3, 50))
    np.testing.assert_allclose(earth_to_body(*body_to_earth(vx, vy, psi), psi), (vx, vy), atol=1e-14)


@pytest.mark.parametrize("yaw_offset", [0.0, 0.4])
def test_error_model_matches_finite_difference_of_kinematics(rng, yaw_offset):
    """(5.22)-(5.24) against a central difference of e(t) built from (5.6)-(5.7), (5.14)-(5.16)."""
    lx, ly, lpsi, fx, fy, fpsi = (_smooth(rng) for _ in range(6))
    lam_d = rng.uniform(-3, 3, 2)
    t = np.linspace(0.0, 10.0, 201)
    h = 1e-5
    xl, xf = _planar_states(t, lx, ly, lpsi), _planar_states(t, fx, fy, fpsi)
    e_dot_fd = (formation_error(_planar_states(t + h, lx, ly, lpsi), _planar_states(t + h, fx, fy, fpsi),
                                lam_d, yaw_offset)
                - formation_error(_planar_states(t - h, lx, ly, lpsi), _planar_states(t - h, fx, fy, fpsi),
                                  lam_d, yaw_offset)) / (2 * h)
    e = formation_error(xl, xf, lam_d, yaw_offset)
    v_lx, v_ly, psidot_l = leader_motion(xl)
    a, b = error_model(e, lam_d, np.stack([v_lx, v_ly], -1), psidot_l, yaw_offset)
    v_fx, v_fy, psidot_f = leader_motion(xf)        # the follower's own body velocity (5.4)-(5.5) and yaw rate
    e_dot_model = a + np.einsum("kij,kj->ki", b, np.stack([v_fx, v_fy, psidot_f], -1))
    assert np.max(np.abs(e_dot_fd)) > 0.1            # the trajectory actually moves
    np.testing.assert_allclose(e_dot_model, e_dot_fd, atol=1e-6)


def test_lyapunov_decreases_along_closed_loop_kinematics(rng):
    """Follower kinematics (5.2)-(5.3) driven by (5.25) behind a moving, turning leader: V = e'e/2 decreases
    and each error decays as exp(-K_j t) (de/dt = -K e)."""
    lx, ly, lpsi = (_smooth(rng) for _ in range(3))
    lam_d, K, yaw_offset = np.array([-2.0, 1.5]), np.array([1.0, 2.0, 0.5]), 0.3

    def f(t, s):  # s = [x_i, y_i, psi_i]
        xl = _planar_states(np.array(t), lx, ly, lpsi)
        xf = np.zeros(N_STATES)
        xf[[State.X, State.Y, State.PSI]] = s
        v_ref, _, _, _ = pd_follower_reference(xl, xf, lam_d, K, yaw_offset)
        return np.array([*body_to_earth(v_ref[V.VX], v_ref[V.VY], s[2]), v_ref[V.PSIDOT]])

    dt, s, t = 1e-3, np.array([1.0, -1.0, -0.5]), 0.0
    errors = []
    for _ in range(3000):
        xf = np.zeros(N_STATES)
        xf[[State.X, State.Y, State.PSI]] = s
        errors.append(formation_error(_planar_states(np.array(t), lx, ly, lpsi), xf, lam_d, yaw_offset))
        k1 = f(t, s); k2 = f(t + dt / 2, s + dt / 2 * k1); k3 = f(t + dt / 2, s + dt / 2 * k2); k4 = f(t + dt, s + dt * k3)
        s, t = s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), t + dt
    errors = np.array(errors)
    lyap = lyapunov(errors)                          # (5.26)
    assert lyap[0] > 1.0
    assert np.all(np.diff(lyap) < 0.0)
    tt = dt * np.arange(len(errors))
    np.testing.assert_allclose(errors, errors[0] * np.exp(-np.outer(tt, K)), atol=1e-8)


# --- prediction-based references (5.60)-(5.64) ------------------------------------------------------------

def test_reference_horizon_in_formation_is_a_rigid_motion(rng):
    """With e(k) = 0 the rolled error stays 0 and the velocity references (5.63) are the derivative of the
    position references (5.64) along a turning leader's predicted trajectory."""
    lx, ly, lpsi = (_smooth(rng) for _ in range(3))
    dt, N, lam_d = 0.05, 40, np.array([-2.0, 2.0])
    t = dt * np.arange(N + 1)
    pred = _planar_states(t, lx, ly, lpsi)
    pred[:, State.Z], pred[:, State.ZDOT] = 1.0 + 0.1 * t, 0.1
    xf = np.zeros(N_STATES)
    xf[[State.X, State.Y]] = desired_position(pred[0], lam_d)
    xf[State.PSI] = pred[0, State.PSI]
    h = follower_reference_horizon(pred, xf, lam_d, dt)
    np.testing.assert_allclose(h.errors, 0.0, atol=1e-12)
    ref = h.states
    assert ref.shape == (N + 1, N_STATES)
    np.testing.assert_allclose(ref[:, [State.Z, State.ZDOT]], pred[:, [State.Z, State.ZDOT]])
    np.testing.assert_allclose(ref[:, State.PSI], pred[:, State.PSI])
    np.testing.assert_allclose(ref[:, [State.PHI, State.THETA, State.P, State.Q]], 0.0)
    np.testing.assert_allclose(ref[:, State.R], pred[:, State.R])
    vel_fd = (ref[2:, [State.X, State.Y]] - ref[:-2, [State.X, State.Y]]) / (2 * dt)
    np.testing.assert_allclose(ref[1:-1, [State.XDOT, State.YDOT]], vel_fd, atol=2e-3)


def test_reference_horizon_rolls_error_and_naive_holds_leader(rng):
    dt, N, K = 0.05, 30, np.array([1.0, 0.5, 2.0])
    xl = np.zeros(N_STATES)
    xl[[State.X, State.Y, State.XDOT, State.YDOT, State.PSI]] = [1.0, 2.0, 0.3, -0.2, 0.4]
    pred = naive_leader_prediction(xl, N)
    assert pred.shape == (N + 1, N_STATES) and np.all(pred == xl)
    xf = np.zeros(N_STATES)
    xf[[State.X, State.Y, State.PSI]] = [-1.0, 0.5, 0.2]
    h = follower_reference_horizon(pred, xf, [-2.0, -2.0], dt, K)
    decay = (1.0 - dt * K) ** np.arange(N + 1)[:, None]                    # (5.62) with v := v^ref
    np.testing.assert_allclose(h.errors, h.errors[0] * decay, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(h.errors[0], formation_error(xl, xf, [-2.0, -2.0]))
    # naive: every position reference is the leader's current spot plus the rotated offset (5.64)
    np.testing.assert_allclose(h.states[:, [State.X, State.Y]], np.tile(desired_position(xl, [-2.0, -2.0]), (N + 1, 1)))
    # row 0 is the one-instant PD command
    v_ref, z_ref, zdot_ref, e = pd_follower_reference(xl, xf, [-2.0, -2.0], K)
    np.testing.assert_allclose(h.v_body[0], v_ref)
    np.testing.assert_allclose(h.errors[0], e)


# --- bad inputs --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, match", [
    (dict(offsets=((-2, -2), (-2, -2))), "same point"),
    (dict(offsets=((0, 0), (-2, 2))), "leader's spot"),
    (dict(offsets=()), "offsets"),
    (dict(offsets=((-2, -2),), K=(1, 0, 1)), "K must be positive"),
    (dict(offsets=((-2, -2),), K=(1, -1, 1)), "K must be positive"),
    (dict(offsets=((-2, -2),), K=(1, 1)), "K must have 3"),
    (dict(offsets=((-2, -2), (-2, 2)), yaw_offsets=(0.0,)), "yaw_offsets"),
    (dict(offsets=((-2, np.nan),)), "offsets must be finite"),
    (dict(offsets=(-2, -2)), "offsets must have shape"),
])
def test_geometry_rejects_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        FormationGeometry(**kwargs)


def test_geometry_any_number_of_followers():
    g = FormationGeometry(offsets=[(-1.0, 1.0), (-2, 2), (-3, 3), (-1, -1), (-2, -2)], K=[[1, 1, 1]] * 5)
    assert g.n_followers == 5 and g.K_array.shape == (5, 3) and g.yaw_offsets == (0.0,) * 5
    np.testing.assert_allclose(FormationGeometry.thesis_v_shape().desired_distances, [SQRT8, SQRT8])


def test_scenario_rejects_bad_input():
    base = FormationScenario.thesis("pd", t_final=1.0)
    heavy = AgentSpec("F1", base.followers[0].x0, "pd", QuadParams(m=0.25))
    with pytest.raises(ValueError, match=r"'F1' has params .*identical agents"):
        replace(base, followers=(heavy, base.followers[1]))
    with pytest.raises(ValueError, match="2 offsets but there are 1 followers"):
        replace(base, followers=base.followers[:1])
    with pytest.raises(ValueError, match="unique"):
        replace(base, followers=(base.followers[0], base.followers[0]))
    with pytest.raises(ValueError, match="controller must be one of"):
        AgentSpec("F3", (0.0,) * 12, "lqr")
    with pytest.raises(ValueError, match="noise is required"):
        replace(base, estimator=True)
    with pytest.raises(ValueError, match="follower_reference must be one of"):
        replace(base, follower_reference="oracle")
    nmpc_followers = tuple(replace(f, controller="nmpc") for f in base.followers)
    with pytest.raises(ValueError, match="needs the leader's NMPC predictions"):
        replace(base, followers=nmpc_followers, dt=0.05)
    with pytest.raises(ValueError, match="x0 must have shape"):
        AgentSpec("L", (0.0,) * 10)


# --- follower PD and GA --------------------------------------------------------------------------------

def test_follower_gains_table_5_1():
    table = json.loads(THESIS_REPORTED.read_text())["table_5_1_follower_pd"]
    g = FollowerPDGains.thesis_table_5_1()
    assert (g.kp_v, g.kp_z, g.kd_z, g.kp_att, g.kd_att, g.kp_psidot) == (
        table["xdot"]["kP"], table["z"]["kP"], table["z"]["kD"], table["phi"]["kP"], table["phi"]["kD"],
        table["psidot"]["kP"])
    assert table["ydot"]["kP"] == table["xdot"]["kP"]                        # the symmetry x = y, phi = theta
    assert (table["theta"]["kP"], table["theta"]["kD"]) == (table["phi"]["kP"], table["phi"]["kD"])
    assert table["xdot"]["kD"] == table["psidot"]["kD"] == 0                  # P-only velocity and yaw-rate loops
    assert FollowerPDGains.from_theta_vector(g.theta_vector()) == g
    assert FollowerPDGains.from_array(g.as_array()) == g
    with pytest.raises(ValueError, match="kPx = kPy"):
        FollowerPDGains.from_theta_vector([1, 2, 3, 4, 5, 6, 5, 6, 7])
    with pytest.raises(ValueError, match="kp_z must be >= 0"):
        replace(g, kp_z=-1.0)


def test_follower_pd_batch_equals_single_and_saturates(rng):
    gains = np.abs(rng.normal(1.0, 0.3, size=(4, len(FOLLOWER_GAIN_NAMES))))
    x = rng.normal(0, 0.2, size=(4, N_STATES))
    v_ref = rng.normal(0, 0.5, size=(4, 3))
    batch = FollowerPD(gains, 0.01)
    u_batch = np.stack([batch(x, v_ref, 1.0, 0.1) for _ in range(2)])
    for i in range(4):
        single = FollowerPD(gains[i], 0.01)
        np.testing.assert_allclose(np.stack([single(x[i], v_ref[i], 1.0, 0.1) for _ in range(2)]), u_batch[:, i])
    pd = FollowerPD(FollowerPDGains.thesis_table_5_1(), 0.01)
    u = pd(np.zeros(N_STATES), [50.0, -50.0, 0.0], 10.0, 0.0)
    assert abs(pd.signals["theta_ref"]) == pytest.approx(1.05) and abs(pd.signals["phi_ref"]) == pytest.approx(1.05)
    assert u[0] == pytest.approx(2.1) and np.all(np.abs(u[1:]) <= 2.0)


def test_follower_ga_is_vectorised_and_improves():
    case = FollowerTuningCase()
    config = FollowerGAConfig(generations=3, population=6, t_final=6.0, seed=1)
    leader = leader_trajectory(case, config.t_final, config.dt)
    gains = np.array([FollowerPDGains.thesis_table_5_1().as_array(), [0.5, 5, 2, 4, 1.5, 0.5], [2.5, 15, 4, 15, 4, 3]])
    batch = follower_cost_terms(gains, leader, case, config)
    rows = np.vstack([follower_cost_terms(g, leader, case, config) for g in gains])
    np.testing.assert_allclose(batch, rows, rtol=1e-12)
    res = tune_follower_pd(config, case, progress=False)
    assert res.cost <= res.initial_population_best
    assert np.all(res.gains.as_array() >= config.lower) and np.all(res.gains.as_array() <= config.upper)
    assert res.best_per_generation == sorted(res.best_per_generation, reverse=True)
    assert config.w1 == 0.9 and config.w2 == 0.1


# --- multi-agent runs ----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def pd_formation():
    return run_formation(FormationScenario.thesis("pd", t_final=30.0))


def test_pd_formation_distance_converges(pd_formation):
    r = pd_formation
    d = r.leader_distance()
    settled = r.t >= 10.0
    assert np.all(np.abs(d[0] - np.sqrt(2.0)) < 1e-12)                    # starts 1.41 m away
    assert np.all(np.abs(d[settled] / SQRT8 - 1.0) < 0.05)                  # within 5 % after 10 s
    assert np.all(np.abs(d[-1] / SQRT8 - 1.0) < 0.01)
    np.testing.assert_allclose(r.x[-1, 1:, State.Z], r.x[-1, 0, State.Z], atol=0.05)   # leader's altitude
    assert np.all(r.formation_error_rms(t_start=10.0) < 0.01)
    assert r.formation_error_est is None and r.predictions is None
    assert np.all(r.solve_success == NOT_NMPC)


def test_four_followers_run():
    geometry = FormationGeometry(offsets=((-2, -2), (-2, 2), (-4, -4), (-4, 4)))
    base = FormationScenario.thesis("pd")
    followers = tuple(AgentSpec(f"F{i + 1}", tuple(np.r_[0.5 * np.array(o), np.zeros(10)]), "pd")
                      for i, o in enumerate(geometry.offsets))
    r = run_formation(replace(base, followers=followers, geometry=geometry, t_final=15.0))
    assert r.x.shape == (1501, 5, 12) and r.formation_error.shape == (1501, 4, 3) and r.distances.shape == (1501, 5, 5)
    np.testing.assert_allclose(r.leader_distance()[-1], geometry.desired_distances, rtol=0.01)
    assert np.all(r.distances[-1][~np.eye(5, dtype=bool)] > 1.0)             # nobody collides


def _mixed_scenario(**kw):
    from quadlib.control.nmpc import NMPCSettings
    base = FormationScenario.thesis("nmpc", t_final=0.5, estimator=True, noise=NoiseModel(), seed=7,
                                    nmpc=NMPCSettings(horizon=10))
    followers = (base.followers[0], replace(base.followers[1], controller="pd"))
    return replace(base, followers=followers, **kw)


def test_save_load_round_trip(tmp_path):
    r = run_formation(_mixed_scenario())
    assert r.predictions.shape == (10, 3, 11, 12) and np.all(np.isnan(r.predictions[:, 2]))
    assert set(np.unique(r.solve_success[:, [0, 1]])) == {1} and np.all(r.solve_success[:, 2] == NOT_NMPC)
    path = r.save(tmp_path / "formation.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["formation.npz"]   # no temporary file left behind
    back = FormationResult.load(path)
    for name in ("t", "x", "u", "x_ref", "v_ref", "formation_error", "relative_position", "distances", "solve_time",
                 "solve_iterations", "solve_cost", "solve_success", "x_hat", "P_diag", "z", "formation_error_est",
                 "predictions", "reference_horizons"):
        a, b = getattr(r, name), getattr(back, name)
        assert a is not None and a.dtype == b.dtype and a.shape == b.shape, name
        assert np.array_equal(a, b, equal_nan=True), name
    assert back.counters == r.counters and back.meta == r.meta
    assert r.counters["F1"]["ekf_updates"] == 11 and r.counters["L"]["nmpc_failures"] == 0
    one = back.agent_result("F1")
    assert np.array_equal(one.x, r.x[:, 1]) and one.info["solve_time"].shape == (10,)


def test_one_generator_per_run_is_deterministic():
    a = run_formation(_mixed_scenario(t_final=0.2))
    b = run_formation(_mixed_scenario(t_final=0.2))
    c = run_formation(_mixed_scenario(t_final=0.2, seed=8))
    assert np.array_equal(a.x, b.x) and np.array_equal(a.z, b.z) and np.array_equal(a.x_hat, b.x_hat)
    assert not np.array_equal(a.z, c.z)
    assert not np.array_equal(a.z[:, 1], a.z[:, 2] - a.z[0, 2] + a.z[0, 1])   # agents draw different noise


def test_ekf_pd_formation_keeps_shape():
    """EKF-based PD formation (section 5.3.2) with the thesis filter tuning (4.79) and the default noise."""
    r = run_formation(FormationScenario.thesis("pd", estimator=True, t_final=15.0, seed=3))
    assert np.all(np.abs(r.leader_distance()[r.t >= 8.0] / SQRT8 - 1.0) < 0.05)
    assert np.all(r.formation_error_rms(t_start=8.0) < 0.15)
    assert r.formation_error_est.shape == r.formation_error.shape


def test_prediction_based_nmpc_not_worse_than_naive():
    """Section 5.2.3.6: NMPC followers whose reference horizon comes from the leader's predicted states vs the
    leader's current state held constant.  The followers start on their formation slots, so the formation
    error measures only how well each scheme keeps the shape behind the moving leader."""
    from quadlib.control.nmpc import NMPCSettings
    rms = {}
    for mode in ("prediction", "naive"):
        sc = FormationScenario.thesis("nmpc", t_final=5.0, follower_reference=mode, nmpc=NMPCSettings(horizon=20))
        in_slot = tuple(replace(f, x0=tuple(np.r_[o, np.zeros(10)])) for f, o in zip(sc.followers, sc.geometry.offsets))
        r = run_formation(replace(sc, followers=in_slot))
        assert np.all(r.solve_success == 1)
        assert r.reference_horizons.shape == (100, 3, 21, 12)
        rms[mode] = r.formation_error_rms()
    assert np.all(rms["prediction"] <= rms["naive"]), rms


def test_reference_horizon_closed_form_equals_iterating_5_62():
    """The vectorised roll-out equals iterating (5.62) with v := v^ref step by step."""
    from quadlib.formation.geometry import error_model, formation_error, formation_velocity, leader_motion
    from quadlib.formation.references import follower_reference_horizon
    rng = np.random.default_rng(7)
    n1, dt, K, lam = 21, 0.05, np.array([1.0, 0.8, 1.2]), np.array([-2.0, 2.0])
    pred = np.zeros((n1, 12))
    pred[:, 0] = np.linspace(0, 1, n1); pred[:, 1] = np.linspace(0, 0.5, n1)
    pred[:, 3], pred[:, 4] = 0.2, 0.1
    pred[:, 8] = np.linspace(0, 0.3, n1); pred[:, 11] = 0.3
    xf = rng.normal(size=12) * 0.5
    h = follower_reference_horizon(pred, xf, lam, dt, K)
    v_lx, v_ly, psidot = leader_motion(pred)
    e = formation_error(pred[0], xf, lam, 0.0)
    for j in range(n1):
        v = formation_velocity(e, lam, np.array([v_lx[j], v_ly[j]]), psidot[j], K, 0.0)
        assert np.allclose(h.errors[j], e, atol=1e-13) and np.allclose(h.v_body[j], v, atol=1e-12)
        a, b = error_model(e, lam, np.array([v_lx[j], v_ly[j]]), psidot[j], 0.0)
        e = e + dt * (a + b @ v)
