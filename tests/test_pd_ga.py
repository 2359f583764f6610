import numpy as np
import pytest

from quadlib.control.pd import PD_DT, CascadePD, PDGains
from quadlib.simulation.scenarios import chapter4_x0, run_chapter4_pd
from quadlib.tuning.ga import GAConfig, cost_terms, total_cost, tune_pd
from quadlib.vehicle.model import State
from quadlib.vehicle.params import InputLimits
from quadlib.vehicle.reference import chapter4_reference


@pytest.fixture(scope="module")
def pd_run():
    return run_chapter4_pd(PDGains.thesis_table_4_3(), 20.0)


def test_pd_saturations_hold(pd_run):
    lim = InputLimits()
    assert np.all(pd_run.u >= lim.u_min - 1e-12) and np.all(pd_run.u <= lim.u_max + 1e-12)
    assert np.all(np.abs(pd_run.signals["theta_ref"]) <= lim.tilt_ref_max)
    assert np.all(np.abs(pd_run.signals["phi_ref"]) <= lim.tilt_ref_max)
    assert pd_run.u[:, 0].max() == pytest.approx(lim.thrust_max)  # the thrust bound is actually reached


def test_pd_saturation_clips_large_errors():
    ref = chapter4_reference()
    pd = CascadePD(PDGains.thesis_table_4_3(), ref, PD_DT)
    x = chapter4_x0()
    x[State.X], x[State.Y], x[State.Z] = 50.0, -50.0, -30.0
    u = pd(0.0, x)
    assert u[0] == pytest.approx(2.1)
    assert abs(pd.signals["theta_ref"]) == pytest.approx(1.05) and abs(pd.signals["phi_ref"]) == pytest.approx(1.05)


def test_pd_thrust_never_negative():
    ref = chapter4_reference()
    pd = CascadePD(PDGains.thesis_table_4_3(), ref, PD_DT)
    x = chapter4_x0()
    x[State.Z], x[State.ZDOT] = 20.0, 5.0  # far above the reference, climbing: PD asks for negative thrust
    assert pd(0.0, x)[0] == 0.0


def test_pd_tracks_the_helix(pd_run):
    err = np.abs(pd_run.x_ref[:, :3] - pd_run.x[:, :3])
    assert err[pd_run.t > 10].max() < 0.02
    settled = (pd_run.t > 16) & (pd_run.t < 19.9)  # yaw reference steps at 10 s and 20 s
    assert np.abs(pd_run.x_ref[settled, State.PSI] - pd_run.x[settled, State.PSI]).max() < 0.01


def test_pd_roll_sign_moves_towards_y_reference():
    """A y error must produce a roll that accelerates towards the reference (model convention (3.10))."""
    from quadlib.vehicle.model import dynamics
    from quadlib.vehicle.params import QuadParams
    ref = chapter4_reference()
    pd = CascadePD(PDGains.thesis_table_4_3(), ref, PD_DT)
    x = np.zeros(12)
    x[State.Y] = -1.0  # reference y(0) = 0 is at +1 m
    pd(0.0, x)
    x[State.PHI] = pd.signals["phi_ref"]
    assert dynamics(x, np.array([QuadParams().hover_thrust, 0, 0, 0]))[State.YDOT] > 0


def test_batched_pd_equals_individual_runs():
    cfg = GAConfig(t_final=3.0)
    ref, x0 = chapter4_reference(), chapter4_x0()
    g = np.array([PDGains.thesis_table_4_3().as_array(), [0.5, 0.3, 10, 2, 10, 2, 5, 2]])
    batch = cost_terms(g, ref, x0, cfg)
    single = np.vstack([cost_terms(row, ref, x0, cfg) for row in g])
    assert np.allclose(batch, single, rtol=1e-12)


def test_gains_theta_vector_round_trip():
    g = PDGains.thesis_table_4_3()
    theta = g.theta_vector()
    assert theta.shape == (12,)
    assert PDGains.from_theta_vector(theta) == g
    bad = theta.copy(); bad[2] += 1
    with pytest.raises(ValueError, match="kPx = kPy"):
        PDGains.from_theta_vector(bad)


def test_ga_is_reproducible_and_improves():
    cfg = GAConfig(generations=4, population=6, t_final=4.0, seed=3)
    ref, x0 = chapter4_reference(), chapter4_x0()
    a = tune_pd(ref, x0, cfg, progress=False)
    b = tune_pd(ref, x0, cfg, progress=False)
    assert a.gains == b.gains and a.cost == b.cost
    assert a.cost < a.initial_population_best  # improves on its initial population
    assert np.all(np.diff(a.best_per_generation) <= 1e-12)  # elitism: best never gets worse
    assert total_cost(a.gains.as_array(), ref, x0, cfg)[0] == pytest.approx(a.cost)
    c = tune_pd(ref, x0, GAConfig(generations=4, population=6, t_final=4.0, seed=4), progress=False)
    assert c.gains != a.gains


@pytest.mark.parametrize("kwargs, match", [
    ({"w1": 0.5, "w2": 0.4}, "w1 \\+ w2"),
    ({"generations": 0}, "generations"),
    ({"population": 1}, "population"),
    ({"t_final": -1.0}, "t_final"),
    ({"lower": (0,) * 8, "upper": (0,) * 8}, "bounds"),
])
def test_bad_ga_config(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GAConfig(**kwargs)


def test_bad_gains():
    with pytest.raises(ValueError, match="kp_z"):
        PDGains(0.4, 0.1, -1.0, 2.0, 8.0, 1.0, 7.0, 1.0)
    with pytest.raises(ValueError, match="shape"):
        CascadePD(np.ones(7), chapter4_reference(), PD_DT)
