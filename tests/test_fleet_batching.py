"""The batched fleet step gives exactly what stepping every agent on its own gives.

The baseline runs inside ``unbatched()`` (each EKF steps alone) and ``unshared()`` (each NMPC builds its own); the
batched run joins the EKFs into one :class:`~quadlib.estimation.ekf.EKFBatch`, shares the NMPC builds and builds every
follower's reference horizon in one batched call per period (``FollowerGuidance.update_all``).
Measurement faults (a GPS outage on one follower, a spike on another) make the batch fuse filters with different
finite components and gate one of them, in the same period.
"""
import numpy as np
import pytest

from quadlib.control.nmpc.core import unshared
from quadlib.estimation.ekf import EKF, EKFBatch, EKFSettings
from quadlib.estimation.noise import NoiseModel
from quadlib.simulation.agent import unbatched
from quadlib.formation.geometry import FormationGeometry
from quadlib.formation.references import follower_reference_horizon, follower_reference_horizons
from quadlib.formation.schedule import ShapeSchedule
from quadlib.formation.shapes import diamond, v_shape
from quadlib.simulation.faults import MeasurementDropout, PredictionLoss, SensorSpike
from quadlib.simulation.formation import AgentSpec, FormationScenario, run_formation
from quadlib.simulation.formation.followers import FollowerGuidance
from quadlib.vehicle.model import hover_input
from quadlib.vehicle.params import QuadParams

FIELDS = ("x", "u", "x_hat", "P_diag", "z", "x_ref", "formation_error_est", "solve_cost")


def _pair(sc: FormationScenario):
    batched = run_formation(sc)
    with unbatched(), unshared():
        baseline = run_formation(sc)
    return batched, baseline


def _assert_same(a, b) -> None:
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.counters == b.counters


@pytest.mark.parametrize("controller", ["nmpc", "pd"])
def test_batched_formation_equals_the_agent_by_agent_run(controller):
    faults = (MeasurementDropout(start=0.2, duration=0.3, channels=("gps",), agent="F1"),
              SensorSpike(time=0.3, component="x", agent="F2"))
    sc = FormationScenario.thesis(controller=controller, estimator=True, t_final=1.0, seed=3, faults=faults)
    batched, baseline = _pair(sc)
    _assert_same(batched, baseline)
    counters = batched.counters
    assert counters["F1"]["ekf_partial_updates"] > 0 and counters["F2"]["ekf_rejected_gate"] == 1
    assert counters["L"]["ekf_partial_updates"] == 0


def test_batched_guidance_equals_the_follower_by_follower_run():
    """A 3D shape schedule, NMPC followers with the prediction (one of them losing it for a while) and a PD
    follower (a horizon of another length: its own batch): the batched guidance gives exactly the numbers of
    every follower building its own horizon."""
    schedule = ShapeSchedule(((0.0, v_shape(3, 2.0)), (0.3, diamond(3, 2.0), 0.4)))
    x0 = [np.r_[o, np.zeros(9)] + 0.1 for o in v_shape(3, 2.0).offsets_array]
    followers = (AgentSpec("F1", tuple(x0[0]), "nmpc"), AgentSpec("F2", tuple(x0[1]), "nmpc"),
                 AgentSpec("F3", tuple(x0[2]), "pd"))
    sc = FormationScenario(leader=AgentSpec("L", (0.0,) * 12, "nmpc"), followers=followers, t_final=1.0, dt=0.05,
                           geometry=FormationGeometry(schedule=schedule), estimator=True, noise=NoiseModel(), seed=5,
                           faults=(PredictionLoss(start=0.2, duration=0.3, agent="F2"),))
    batched, baseline = _pair(sc)
    _assert_same(batched, baseline)
    np.testing.assert_array_equal(batched.reference_horizons, baseline.reference_horizons)
    assert batched.counters["F2"]["fault_prediction_loss_steps"] == 6


def test_batched_guidance_after_elections_equals_the_follower_by_follower_run():
    """After a leader loss the elected leader acts first and the others' horizons are built from it, in the
    batched and in the follower-by-follower run alike (link loss, then the elected F1 fails in turn)."""
    from quadlib.simulation.formation.swarm import leader_loss_scenario
    sc = leader_loss_scenario("link", t_final=5.0, t_loss=1.0, then_fails=("F1", 2.5))
    batched, baseline = _pair(sc)
    assert [e["elected"] for e in batched.elections] == ["F1", "F2"]
    _assert_same(batched, baseline)
    assert batched.elections == baseline.elections


def test_a_batch_of_horizons_equals_the_horizons_alone():
    """follower_reference_horizons row i is exactly follower_reference_horizon of follower i (planar and 3D,
    constant and time-varying offsets, with and without rates)."""
    rng = np.random.default_rng(1)
    n_f, n1 = 4, 21
    pred, xf = 0.3 * rng.normal(size=(n_f, n1, 12)), 0.3 * rng.normal(size=(n_f, 12))
    for dim in (2, 3):
        for shape in ((n_f, dim), (n_f, n1, dim)):
            off, rate = rng.normal(size=shape), rng.normal(size=shape)
            K, yaw = rng.uniform(0.5, 2.0, size=(n_f, dim + 1)), rng.normal(size=n_f)
            for rates in (rate, None):
                batch = follower_reference_horizons(pred, xf, off, 0.05, K, yaw, rates)
                for i in range(n_f):
                    one = follower_reference_horizon(pred[i], xf[i], off[i], 0.05, K[i], yaw[i],
                                                     None if rates is None else rates[i])
                    for field in ("states", "v_body", "errors"):
                        np.testing.assert_array_equal(getattr(batch, field)[i], getattr(one, field))


@pytest.mark.parametrize("field, value, match", [
    ("offsets", np.zeros((2, 4)), r"offsets must have shape \(F, 2\|3\) or \(F, N\+1, 2\|3\)"),
    ("K", -np.ones((2, 3)), "K must have positive entries"),
    ("yaw_offsets", np.zeros(3), r"yaw_offsets must have shape \(2,\)"),
    ("x_followers", np.full((2, 12), np.nan), "x_followers must be finite"),
])
def test_a_batch_of_horizons_rejects_bad_input(field, value, match):
    args = {"leader_predictions": np.zeros((2, 11, 12)), "x_followers": np.zeros((2, 12)),
            "offsets": np.zeros((2, 2)), "dt": 0.05, "K": np.ones((2, 3)), "yaw_offsets": np.zeros(2)}
    args[field] = value
    with pytest.raises(ValueError, match=match):
        follower_reference_horizons(**args)


def test_the_formation_engine_batches_and_shares(monkeypatch):
    """The batched run really is batched: one EKFBatch of all agents, one NMPC build per settings, and one
    guidance update of both followers per period (each follower on its own in the baseline)."""
    import quadlib.simulation.agent as agent
    joined, guided = [], []
    original, update_all = EKFBatch.join, FollowerGuidance.update_all

    def spy(filters):
        batch = original(filters)
        joined.append(len(batch))
        return batch

    def spy_guidance(k, t, guidances, feedbacks):
        guided.append(len(guidances))
        update_all(k, t, guidances, feedbacks)
    monkeypatch.setattr(EKFBatch, "join", staticmethod(spy))
    monkeypatch.setattr(FollowerGuidance, "update_all", staticmethod(spy_guidance))
    sc = FormationScenario.thesis(controller="nmpc", estimator=True, t_final=0.2)
    run_formation(sc)
    assert joined == [3] and guided == [2] * sc.n_steps
    guided.clear()
    with unbatched():
        run_formation(sc)
    assert joined == [3] and agent._BATCHING.get()
    assert guided == [1] * (2 * sc.n_steps)


def test_a_batch_of_filters_equals_the_filters_alone():
    rng = np.random.default_rng(5)
    settings, params, noise = EKFSettings(dt=0.05), QuadParams(), NoiseModel()
    x0 = rng.normal(0.0, 0.3, (4, 12))
    alone = [EKF(settings, params, x) for x in x0]
    together = [EKF(settings, params, x) for x in x0]
    batch = EKFBatch.join(together)
    u = hover_input(params) + rng.normal(0.0, 0.01, (4, 4))
    for k in range(20):
        z = np.stack([noise.measure(x, rng) for x in x0])
        z[1, :3] = np.nan                                  # one filter without GPS
        if k == 7:
            z[2, 0] += 100.0                               # one measurement gated
        statuses = batch.update(z)
        assert statuses == [f.update(zi) for f, zi in zip(alone, z)]
        batch.predict(u)
        for f, ui in zip(alone, u):
            f.predict(ui)
    for f, g in zip(alone, together):
        np.testing.assert_array_equal(f.x, g.x)
        np.testing.assert_array_equal(f.P, g.P)
        assert f.counters == g.counters and f.last_status == g.last_status
        np.testing.assert_array_equal(f.last_innovation, g.last_innovation)
    assert together[2].counters["ekf_rejected_gate"] == 1 and together[1].counters["ekf_partial_updates"] == 20
    together[3].predict(u[3])                               # a joined filter still steps alone (its row only)
    alone[3].predict(u[3])
    np.testing.assert_array_equal(together[3].x, alone[3].x)
    np.testing.assert_array_equal(together[0].x, alone[0].x)


def test_join_refuses_filters_of_different_tunings():
    a = EKF(EKFSettings(dt=0.05), QuadParams(), np.zeros(12))
    b = EKF(EKFSettings(dt=0.05), QuadParams(), np.zeros(12))
    with pytest.raises(ValueError, match="one EKFSettings object"):
        EKFBatch.join([a, b])
