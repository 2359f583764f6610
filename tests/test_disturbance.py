"""Plant disturbances and mismatch (issue 14 item 1): wind through the one dynamics definition (3.30), plant-only
mass/inertia mismatch, sensor presets and the random leader-link loss."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import quadlib.simulation.agent as agent_module
from quadlib.estimation import ekf as ekf_module
from quadlib.estimation.noise import SENSOR_PRESETS, NoiseModel
from quadlib.simulation.disturbance import PlantMismatch, Wind
from quadlib.simulation.faults import FaultSchedule, LinkLoss, PredictionLoss
from quadlib.simulation.formation import FormationScenario, run_formation
from quadlib.vehicle.model import State, dynamics_unchecked, plant_step
from quadlib.vehicle.params import QuadParams

P = QuadParams()
HOVER = np.array([P.m * P.g, 0.0, 0.0, 0.0])


def pd_formation(**kw) -> FormationScenario:
    return FormationScenario.thesis(controller="pd", estimator=True, t_final=2.0, seed=4, **kw)


# --- the one dynamics definition ---------------------------------------------------------------------------

def test_zero_external_acceleration_reproduces_the_undisturbed_plant_bit_for_bit():
    rng = np.random.default_rng(0)
    x = rng.normal(0.0, 0.3, (5, 12))
    u = HOVER + rng.normal(0.0, 0.05, (5, 4))
    assert np.array_equal(plant_step(x, u, 0.05, P), plant_step(x, u, 0.05, P, external_accel=np.zeros((5, 3))))


def test_calm_wind_and_nominal_mismatch_reproduce_a_formation_run_bit_for_bit():
    base = run_formation(pd_formation())
    calm = run_formation(pd_formation(wind=Wind(), mismatch=PlantMismatch()))
    for name in ("x", "u", "x_hat", "z"):
        assert np.array_equal(getattr(base, name), getattr(calm, name)), name


def test_constant_force_on_a_hovering_plant_gives_the_analytic_drift():
    # level attitude, hover thrust: x(t) = F t^2 / (2 m) exactly (RK4 integrates a quadratic exactly)
    force = np.array([0.15, -0.06, 0.02])
    dt, n = 0.02, 150
    x = np.zeros(12)
    for _ in range(n):
        x = plant_step(x, HOVER, dt, P, external_accel=force / P.m)
    t = n * dt
    assert np.allclose(x[[State.X, State.Y, State.Z]], force / P.m * t ** 2 / 2, rtol=1e-10, atol=1e-12)
    assert np.allclose(x[[State.XDOT, State.YDOT, State.ZDOT]], force / P.m * t, rtol=1e-10, atol=1e-12)
    assert np.allclose(x[State.PHI:], 0.0)


def test_the_symbolic_and_numeric_models_share_the_external_acceleration():
    x, a = np.zeros(12), np.array([0.5, -0.2, 0.1])
    xdot = np.asarray(dynamics_unchecked(x, HOVER, P))
    stepped = plant_step(x, HOVER, 1e-4, P, substeps=1, external_accel=a)
    assert np.allclose((stepped[[3, 4, 5]] - x[[3, 4, 5]]) / 1e-4, xdot[[3, 4, 5]] + a, atol=1e-9)


def test_external_acceleration_shape_is_checked():
    with pytest.raises(ValueError, match=r"external_accel must have shape \(3,\)"):
        plant_step(np.zeros(12), HOVER, 0.05, P, external_accel=np.zeros(2))


# --- wind ---------------------------------------------------------------------------------------------------

def test_mean_wind_in_a_formation_run_pushes_the_plant_downwind():
    wind = Wind.horizontal(6.0, direction_deg=90.0, drag_coefficient=0.05)
    assert np.allclose(wind.mean_force(), [0.0, 0.3, 0.0], atol=1e-12)
    calm, windy = run_formation(pd_formation()), run_formation(pd_formation(wind=wind))
    # the wind only adds +y force: the downwind excursion of every agent grows, x and z barely move
    dy = windy.x[-1, :, State.Y] - calm.x[-1, :, State.Y]
    assert np.all(dy > 0.01)


def test_gusts_have_the_stationary_intensity_and_correlation_of_the_first_order_filter():
    wind = Wind(gust_intensity=1.5, gust_time_constant=0.5, drag_coefficient=1.0)
    dt, n = 0.05, 40000
    proc = wind.process(dt, np.random.default_rng(1))
    gust = np.array([proc.force() for _ in range(n)])
    assert np.allclose(gust.mean(axis=0), 0.0, atol=0.1)
    assert np.allclose(gust.std(axis=0), 1.5, rtol=0.05)
    lag1 = np.mean(gust[1:] * gust[:-1], axis=0) / gust.var(axis=0)
    assert np.allclose(lag1, np.exp(-dt / 0.5), atol=0.02)


def test_wind_is_deterministic_per_seed_and_leaves_the_noise_draws_alone():
    wind = Wind.horizontal(3.0, gust_intensity=1.0)
    a, b = run_formation(pd_formation(wind=wind)), run_formation(pd_formation(wind=wind))
    assert np.array_equal(a.x, b.x)
    other = run_formation(replace(pd_formation(wind=wind), seed=5))
    assert not np.array_equal(a.x, other.x)
    calm = run_formation(pd_formation())
    # the measurement noise of the first sample is drawn before any wind acts: identical
    assert np.array_equal(a.z[0], calm.z[0])
    noise = a.z[:, 0] - a.x[:, 0, [0, 1, 2, 6, 7, 8]]
    noise_calm = calm.z[:, 0] - calm.x[:, 0, [0, 1, 2, 6, 7, 8]]
    assert np.allclose(noise[:, :5], noise_calm[:, :5], atol=1e-12)    # same draws (yaw may wrap)


@pytest.mark.parametrize("kwargs, field", [
    ({"mean": (1.0, 2.0)}, "Wind.mean"), ({"mean": (np.nan, 0, 0)}, "Wind.mean"),
    ({"gust_intensity": -1.0}, "Wind.gust_intensity"), ({"gust_time_constant": 0.0}, "Wind.gust_time_constant"),
    ({"drag_coefficient": -0.1}, "Wind.drag_coefficient"),
])
def test_bad_wind_is_refused_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        Wind(**kwargs)


# --- mismatch -----------------------------------------------------------------------------------------------

def test_mismatch_scales_only_the_plant(monkeypatch):
    plant_masses, ekf_masses = [], []
    real_step, real_init = agent_module.plant_step, ekf_module.EKF.__init__

    def spy_step(x, u, dt, params, *args, **kwargs):
        plant_masses.append(params.m)
        return real_step(x, u, dt, params, *args, **kwargs)

    def spy_init(self, settings, params=QuadParams(), x0=None):
        ekf_masses.append(params.m)
        real_init(self, settings, params, x0)

    monkeypatch.setattr(agent_module, "plant_step", spy_step)
    monkeypatch.setattr(ekf_module.EKF, "__init__", spy_init)
    mismatch = PlantMismatch(mass_scale=0.8, inertia_scale=1.3)
    sc = pd_formation(mismatch=mismatch)
    assert sc.params == P and sc.plant_params.m == pytest.approx(0.16) and sc.plant_params.Iz == pytest.approx(0.104)
    heavy = run_formation(sc)
    assert np.allclose(plant_masses, 0.16, rtol=1e-12) and ekf_masses == [P.m] * 3
    assert not np.array_equal(heavy.x, run_formation(pd_formation()).x)
    assert heavy.meta["params"]["m"] == P.m and heavy.meta["mismatch"]["mass_scale"] == 0.8


@pytest.mark.parametrize("kwargs, field", [({"mass_scale": 1.6}, "PlantMismatch.mass_scale"),
                                           ({"inertia_scale": 0.0}, "PlantMismatch.inertia_scale"),
                                           ({"mass_scale": "x"}, "PlantMismatch.mass_scale")])
def test_bad_mismatch_is_refused_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        PlantMismatch(**kwargs)


def test_scenario_refuses_wrong_disturbance_types():
    with pytest.raises(ValueError, match="FormationScenario.wind"):
        pd_formation(wind=3.0)
    with pytest.raises(ValueError, match="FormationScenario.mismatch"):
        pd_formation(mismatch=0.9)


# --- sensors ------------------------------------------------------------------------------------------------

def test_sensor_presets_span_rtk_to_metre_class_and_consumer_ahrs():
    assert NoiseModel.preset("rtk") == NoiseModel()
    assert NoiseModel.preset("sbas") == NoiseModel.standard_gps()
    sigmas = {name: NoiseModel.preset(name).measurement_sigmas for name in SENSOR_PRESETS}
    assert sigmas["rtk"][0] == 0.02 and sigmas["metre"][0] == 1.0
    assert sigmas["consumer"][3] == pytest.approx(np.deg2rad(2.0)) and sigmas["consumer"][3] > sigmas["rtk"][3]
    with pytest.raises(ValueError, match="sensor preset must be one of .*'rtk'.*got 'gnss'"):
        NoiseModel.preset("gnss")


# --- link loss ----------------------------------------------------------------------------------------------

def test_link_loss_rate_is_binomial_and_deterministic_per_seed():
    p, n = 0.2, 20000
    schedule = FaultSchedule((LinkLoss(p),))

    def losses(seed):
        inj = schedule.injector(0.05, n, "F1", prediction_follower=True, rng=np.random.default_rng(seed))
        return np.array([inj.receive(k, np.zeros((2, 12))) is None for k in range(n)]), inj

    lost, inj = losses(7)
    assert abs(lost.sum() - p * n) < 5 * np.sqrt(n * p * (1 - p))
    assert inj.counters["fault_link_loss_steps"] == lost.sum()
    assert np.array_equal(lost, losses(7)[0]) and not np.array_equal(lost, losses(8)[0])


def test_link_loss_needs_a_generator_and_a_valid_probability():
    with pytest.raises(ValueError, match="rng must be a numpy.random.Generator for the random faults"):
        FaultSchedule((LinkLoss(0.1),)).injector(0.05, 10, "F1", prediction_follower=True)
    for bad in (-0.1, 1.5, np.nan):
        with pytest.raises(ValueError, match="LinkLoss.probability"):
            LinkLoss(bad)


def test_link_loss_in_a_formation_run_falls_back_and_is_counted():
    kw = dict(controller="nmpc", follower_reference="prediction", t_final=1.0, seed=2, record_horizons=False)
    lossy = run_formation(FormationScenario.thesis(faults=(LinkLoss(0.5),), **kw))
    lost = [lossy.counters[f]["fault_link_loss_steps"] for f in ("F1", "F2")]
    assert all(0 < k < 20 for k in lost) and lost[0] != lossy.counters["L"].get("fault_link_loss_steps", -1)
    total = run_formation(FormationScenario.thesis(faults=(PredictionLoss(0.0, 1.0),), **kw))
    always = run_formation(FormationScenario.thesis(faults=(LinkLoss(1.0),), **kw))
    assert np.array_equal(always.x, total.x)     # p = 1 is a permanent prediction loss


# --- the robustness study's design and analysis ----------------------------------------------------------------

def test_sweeps_vary_one_factor_at_a_time_and_are_validated():
    from quadlib.simulation.studies.catalog import ROBUSTNESS_SWEEPS, get_study
    from quadlib.simulation.studies.design import StudyDefinition

    d = StudyDefinition("s", "formation", {"controller": ("pd",), "estimator": (True,)},
                        sweeps={"wind_speed_mps": (0.0, 5.0), "mass_scale": (0.8,)})
    points = [(r.factors["wind_speed_mps"], r.factors["mass_scale"]) for r in d.runs()]
    assert points == [(0.0, 1.0), (5.0, 1.0), (0.0, 0.8)]          # union of sweeps, the nominal point once
    plain = StudyDefinition("s", "formation", {"controller": ("pd",), "estimator": (True,)})
    assert "sweeps" not in plain.describe() and d.definition_hash != plain.definition_hash
    with pytest.raises(ValueError, match="factor 'controller' is both a grid factor and a sweep"):
        StudyDefinition("s", "formation", {"controller": ("pd",)}, sweeps={"controller": ("nmpc",)})
    with pytest.raises(ValueError, match="factor 'mass_scale': level 2.0 is not allowed"):
        StudyDefinition("s", "formation", {}, sweeps={"mass_scale": (2.0,)})
    with pytest.raises(ValueError, match="sweeps need design='grid'"):
        StudyDefinition("s", "formation", {"wind_speed_mps": (1.0,)}, design="sample", n_samples=2,
                        sweeps={"mass_scale": (0.8,)})
    full = get_study("robustness")
    assert set(full.sweeps) == set(ROBUSTNESS_SWEEPS) and 50 < len(full.runs()) < 200
    # link loss only reaches NMPC followers in 'prediction' mode; sensors only matter with the EKF
    for r in full.runs():
        if r.factors["link_loss_probability"] > 0:
            assert r.factors["controller"] == "nmpc" and r.factors["follower_reference"] == "prediction"
        if not r.factors["estimator"]:
            assert r.factors["sensor"] == "rtk" and r.factors["gps_noise_scale"] == 1.0


def test_robustness_analysis_on_hand_made_rows():
    from quadlib.reproduction import robustness as rb

    defaults = {"wind_speed_mps": 0.0, "mass_scale": 1.0}
    sweeps = {"wind_speed_mps": (0.0, 5.0, 10.0), "mass_scale": (0.8,)}
    factors = ("controller", "follower_reference", "estimator", "wind_speed_mps", "mass_scale")

    def row(c, ref, wind, seed, ok, err, mass=1.0):
        return {"controller": c, "follower_reference": ref, "estimator": False, "wind_speed_mps": wind,
                "mass_scale": mass, "seed": seed, "success": ok, "formation_error_median_m": err}
    rows = [row("nmpc", "prediction", w, s, w < 10, 0.1 + w / 100) for w in (0.0, 5.0, 10.0) for s in (0, 1)]
    rows += [row("nmpc", "naive", w, s, w < 5 or s == 0, 0.2 + w / 100) for w in (0.0, 5.0, 10.0) for s in (0, 1)]
    rows.append(row("nmpc", "naive", 0.0, 0, False, None, mass=0.8))
    table = rb.success_table(rows, "wind_speed_mps", sweeps, defaults)
    assert table["NMPC naive"] == {0.0: (2, 2), 5.0: (1, 2), 10.0: (1, 2)}
    assert rb.break_point(table["NMPC prediction"]) == 10.0 and rb.break_point(table["NMPC naive"]) == 5.0
    assert rb.break_point({0.0: (2, 2)}) is None
    cmp = rb.paired_comparison(rows, factors, ("nmpc", "prediction"), ("nmpc", "naive"), ignore=("follower_reference",))
    assert cmp["pairs"] == 6 and cmp["both_succeeded"] == 3 and cmp["better_wins"] == 3
    assert cmp["better_successes"] == 4 and cmp["worse_successes"] == 4 and rb.claim_holds(cmp)
    assert rb.config_labels(rows) == ["NMPC naive", "NMPC prediction"]
