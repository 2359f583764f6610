"""The batched fleet step gives exactly what stepping every agent on its own gives.

The baseline runs inside ``unbatched()`` (each EKF steps alone) and ``unshared()`` (each NMPC builds its own); the
batched run joins the EKFs into one :class:`~quadlib.estimation.ekf.EKFBatch` and shares the NMPC builds.
Measurement faults (a GPS outage on one follower, a spike on another) make the batch fuse filters with different
finite components and gate one of them, in the same period.
"""
import numpy as np
import pytest

from quadlib.control.nmpc.core import unshared
from quadlib.estimation.ekf import EKF, EKFBatch, EKFSettings
from quadlib.estimation.noise import NoiseModel
from quadlib.simulation.agent import unbatched
from quadlib.simulation.faults import MeasurementDropout, SensorSpike
from quadlib.simulation.formation import FormationScenario, run_formation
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


def test_the_formation_engine_batches_and_shares(monkeypatch):
    """The batched run really is batched: one EKFBatch of all agents, and one NMPC build per settings."""
    import quadlib.simulation.agent as agent
    joined = []
    original = EKFBatch.join

    def spy(filters):
        batch = original(filters)
        joined.append(len(batch))
        return batch
    monkeypatch.setattr(EKFBatch, "join", staticmethod(spy))
    sc = FormationScenario.thesis(controller="nmpc", estimator=True, t_final=0.2)
    run_formation(sc)
    assert joined == [3]
    with unbatched():
        run_formation(sc)
    assert joined == [3] and agent._BATCHING.get()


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
