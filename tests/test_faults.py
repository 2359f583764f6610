"""Fault injection (quadlib.simulation.faults) in the single-agent loop (quadlib.simulation.closed_loop) and the
formation engine (quadlib.simulation.formation).

Every fault scenario is checked with numbers: the exact event counts, and that the closed loop behaves as it
should (the EKF covariance grows during an outage and recovers; a gated spike leaves the flight unchanged; a
thrust loss shows in the faulty follower's altitude only; a lost prediction makes the followers use the naive
reference for exactly those steps and the formation still converges).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import matplotlib.pyplot as plt
import numpy as np
import pytest

from quadlib.control.nmpc import NMPCSettings
from quadlib.control.pd import CascadePD, PDGains
from quadlib.estimation.ekf import EKF, EKFSettings
from quadlib.estimation.noise import NoiseModel
from quadlib.formation.references import follower_reference_horizon, naive_leader_prediction
from quadlib.reproduction.plotting import mark_faults, plot_tracking
from quadlib.simulation.closed_loop import Result, run_closed_loop
from quadlib.simulation.faults import (
    FAULT_COUNTERS,
    Fault,
    FaultSchedule,
    MeasurementDropout,
    PredictionLoss,
    SensorSpike,
    StuckActuator,
    ThrustLoss,
    fault_intervals,
    sample_index,
)
from quadlib.simulation.formation import FormationResult, FormationScenario, run_formation
from quadlib.simulation.scenarios import chapter4_x0
from quadlib.vehicle.model import Input, State, h_mes
from quadlib.vehicle.reference import chapter4_reference

DT = 0.01            # PD control period [s]
T_FINAL = 5.0        # single-agent runs [s]
POS = [State.X, State.Y, State.Z]
GPS, AHRS = [0, 1, 2], [3, 4, 5]


def pd_ekf_run(faults=None, gate: float | None = 10.0, seed: int = 3) -> Result:
    """Chapter-4 helix, cascade PD on the thesis EKF (4.79), default noise, 5 s at dt = 0.01 s."""
    ref = chapter4_reference()
    ekf = EKF(EKFSettings(dt=DT, innovation_gate_sigma=gate), x0=chapter4_x0())
    return run_closed_loop(CascadePD(PDGains.thesis_table_4_3(), ref, DT), ref, chapter4_x0(), T_FINAL, DT,
                           estimator=ekf, noise=NoiseModel(), rng=np.random.default_rng(seed), faults=faults)


@pytest.fixture(scope="module")
def clean():
    return pd_ekf_run()


# --- single agent -------------------------------------------------------------------------------------------

def test_gps_dropout_one_second(clean):
    """GPS missing for 1 s from t = 2 s: 100 dropped samples, 100 partial (AHRS-only) updates; the position
    variances grow monotonically during the outage and return to their pre-outage level after it."""
    r = pd_ekf_run(MeasurementDropout(start=2.0, duration=1.0))
    c = r.counters
    assert c["fault_gps_dropout_samples"] == 100 and c["ekf_partial_updates"] == 100
    assert c["fault_ahrs_dropout_samples"] == 0 and c["ekf_rejected_nan"] == 0 and c["ekf_rejected_gate"] == 0
    assert c["ekf_updates"] == len(r.t)                       # every sample fused (100 of them partially)
    assert np.array_equal(np.flatnonzero(r.fault_flags["gps_dropout"]), np.arange(200, 300))
    assert np.all(np.isnan(r.z[200:300][:, GPS])) and np.all(np.isfinite(r.z[200:300][:, AHRS]))
    assert np.all(np.isfinite(np.delete(r.z, np.s_[200:300], axis=0)))
    # uncertainty grows during the outage (x: ~23x, y and z: ~640x with Q_xi = 5 on ydot, zdot) ...
    P = r.P_diag[:, POS]
    assert np.all(np.diff(P[199:300], axis=0) > 0.0)
    assert np.all(P[299] > 10.0 * P[199])
    # ... and is back to its pre-outage level 1 s after the GPS returns
    np.testing.assert_allclose(P[400], P[199], rtol=0.02)
    # the estimate drifts only a few cm (AHRS + model) and recovers to the fault-free accuracy
    err = np.abs(r.x_hat - r.x)[:, POS]
    err0 = np.abs(clean.x_hat - clean.x)[:, POS]
    assert err[200:300].max() < 0.1
    late = r.t >= 4.0
    assert err[late].max() <= 1.1 * err0[late].max()
    np.testing.assert_allclose(err[late].mean(axis=0), err0[late].mean(axis=0), rtol=0.1)
    # deterministic: the same schedule gives the same run, and the noise stream is untouched by the fault
    again = pd_ekf_run(MeasurementDropout(start=2.0, duration=1.0))
    assert np.array_equal(again.x, r.x) and np.array_equal(again.z, r.z, equal_nan=True)
    v, v0 = r.z - h_mes(r.x), clean.z - h_mes(clean.x)               # the injected measurement noise
    np.testing.assert_allclose(np.delete(v, np.s_[200:300], axis=0), np.delete(v0, np.s_[200:300], axis=0),
                               rtol=0, atol=1e-12)
    assert np.abs(r.x - clean.x)[:, POS].max() > 1e-4                 # ... while the flight did change


def test_ahrs_dropout_counts_and_total_outage_skips_updates():
    r = pd_ekf_run([MeasurementDropout(1.0, 0.25, channels="ahrs"),
                    MeasurementDropout(3.0, 0.1, channels=("gps", "ahrs"))])
    c = r.counters
    assert c["fault_ahrs_dropout_samples"] == 25 + 10 and c["fault_gps_dropout_samples"] == 10
    assert c["ekf_partial_updates"] == 25 and c["ekf_rejected_nan"] == 10      # nothing left to fuse
    assert c["ekf_updates"] == len(r.t) - 10
    assert r.fault_flags["ahrs_dropout"].sum() == 35 and r.fault_flags["gps_dropout"].sum() == 10
    assert np.all(np.isfinite(r.x))


def test_spike_is_gated_and_does_not_disturb_the_flight(clean):
    """+100 m on x at t = 2 s: rejected by the innovation gate (exactly once), which is the same as losing that
    one sample; the flown trajectory stays within 5 mm of the spike-free run.  Without the gate the spike is
    fused and throws the quadrotor off by decimetres."""
    spike = SensorSpike(time=2.0, component="x", magnitude=100.0)
    r = pd_ekf_run(spike)
    assert r.counters["fault_spikes_injected"] == 1 and r.counters["ekf_rejected_gate"] == 1
    assert r.counters["ekf_updates"] == len(r.t) - 1
    assert np.flatnonzero(r.fault_flags["spike"]).tolist() == [200]
    assert r.z[200, 0] - clean.z[200, 0] == pytest.approx(100.0)
    lost = pd_ekf_run(MeasurementDropout(2.0, DT, channels=("gps", "ahrs")))  # the whole sample k = 200 missing
    assert np.array_equal(r.x, lost.x) and np.array_equal(r.x_hat, lost.x_hat)
    dev = np.abs(r.x - clean.x)[:, POS].max()
    assert dev < 5e-3, dev
    ungated = pd_ekf_run(spike, gate=None)
    assert ungated.counters["ekf_rejected_gate"] == 0 and ungated.counters["fault_spikes_injected"] == 1
    assert np.abs(ungated.x - clean.x)[:, State.X].max() > 0.2


def test_stuck_actuator_holds_the_command_at_the_fault_time(clean):
    """Yaw moment stuck for 0.5 s at the value commanded at t = 2 s; an explicit stuck thrust holds its value."""
    r = pd_ekf_run([StuckActuator(2.0, "M_psi", duration=0.5), StuckActuator(4.0, Input.T, value=1.9, duration=0.2)])
    assert r.counters["fault_stuck_actuator_steps"] == 50 + 20
    cmd = r.info["u_command"]
    assert cmd.shape == r.u.shape
    np.testing.assert_array_equal(r.u[200:250, Input.M_PSI], cmd[200, Input.M_PSI])
    np.testing.assert_array_equal(r.u[400:420, Input.T], 1.9)
    faulty = np.zeros(r.u.shape, dtype=bool)
    faulty[200:250, Input.M_PSI] = faulty[400:420, Input.T] = True
    np.testing.assert_array_equal(r.u[~faulty], cmd[~faulty])           # elsewhere the plant gets the command
    assert np.any(r.u[200:250, Input.M_PSI] != cmd[200:250, Input.M_PSI])
    dpsi = np.abs(r.x[:, State.PSI] - clean.x[:, State.PSI])
    assert dpsi[:200].max() == 0.0 and dpsi.max() > 0.1                 # the yaw loop is visibly hit ...
    assert dpsi[-1] < 0.25 * dpsi.max()                                 # ... and recovering at the end


def test_thrust_loss_single_agent_scales_the_thrust():
    r = pd_ekf_run(ThrustLoss(start=1.0, duration=0.5, fraction=0.3))
    assert r.counters["fault_thrust_loss_steps"] == 50
    cmd = r.info["u_command"]
    np.testing.assert_allclose(r.u[100:150, Input.T], 0.7 * cmd[100:150, Input.T], rtol=1e-15)
    np.testing.assert_array_equal(np.delete(r.u, np.s_[100:150], axis=0), np.delete(cmd, np.s_[100:150], axis=0))


def test_result_round_trip_keeps_fault_flags(tmp_path, clean):
    r = pd_ekf_run([MeasurementDropout(2.0, 1.0), ThrustLoss(4.0)])             # permanent loss to the end
    assert r.fault_flags["thrust_loss"].sum() == len(r.t) - 400                 # flagged up to the last sample
    assert r.counters["fault_thrust_loss_steps"] == len(r.u) - 400              # inputs only exist for k < K
    assert r.fault_active.sum() == 100 + len(r.t) - 400
    assert [f["kind"] for f in r.meta["faults"]] == ["MeasurementDropout", "ThrustLoss"]
    back = Result.load(r.save(tmp_path / "faulty.npz"))
    assert back.fault_flags.keys() == r.fault_flags.keys()
    for k in r.fault_flags:
        assert back.fault_flags[k].dtype == bool and np.array_equal(back.fault_flags[k], r.fault_flags[k])
    assert back.counters == r.counters and back.meta == r.meta
    assert np.array_equal(back.info["u_command"], r.info["u_command"])
    assert all(r.counters[k] == 0 for k in FAULT_COUNTERS if "dropout" not in k and "thrust" not in k)
    assert not set(FAULT_COUNTERS) & set(clean.counters)          # fault-free summaries are unchanged
    assert clean.fault_flags == {} and not clean.fault_active.any() and "faults" not in clean.meta


# --- formations ---------------------------------------------------------------------------------------------

def test_thrust_loss_on_one_follower_pd_formation(tmp_path):
    """30 % thrust loss on F1 for 1 s at t = 4 s (PD formation, 12 s): with only 0.14 N of thrust headroom
    F1 sinks several metres and is climbing back at the end; the leader and F2 fly exactly as without it."""
    sc = FormationScenario.thesis("pd", t_final=12.0)
    clean = run_formation(sc)
    r = run_formation(replace(sc, faults=(ThrustLoss(start=4.0, duration=1.0, fraction=0.3, agent="F1"),)))
    assert np.all(np.isfinite(r.x))
    assert [r.counters[a]["fault_thrust_loss_steps"] for a in ("L", "F1", "F2")] == [0, 100, 0]
    assert all(set(FAULT_COUNTERS) <= set(r.counters[a]) for a in ("L", "F1", "F2"))
    assert not any(set(FAULT_COUNTERS) & set(c) for c in clean.counters.values())
    assert r.fault_flags["thrust_loss"].sum(axis=0).tolist() == [0, 100, 0]
    np.testing.assert_allclose(r.u[400:500, 1, Input.T], 0.7 * r.u_command[400:500, 1, Input.T], rtol=1e-15)
    ez = np.abs(r.x_ref[:, 1, State.Z] - r.x[:, 1, State.Z])
    ez0 = np.abs(clean.x_ref[:, 1, State.Z] - clean.x[:, 1, State.Z])
    after = r.t >= 4.0
    assert ez0[after].max() < 1e-3                      # fault-free: on the leader's altitude
    assert ez[after].max() > 3.0                        # the fault: several metres below (5.6 m measured)
    assert ez[-1] < 0.5 * ez[after].max()               # recovering
    for i in (0, 2):                                    # the others are not affected at all
        np.testing.assert_allclose(r.x[:, i], clean.x[:, i], rtol=0, atol=1e-12)
    back = FormationResult.load(r.save(tmp_path / "thrust.npz"))
    assert np.array_equal(back.fault_flags["thrust_loss"], r.fault_flags["thrust_loss"])
    assert np.array_equal(back.u_command, r.u_command) and back.counters == r.counters
    one = back.agent_result("F1")
    assert one.fault_flags["thrust_loss"].sum() == 100 and one.counters["fault_thrust_loss_steps"] == 100
    assert np.array_equal(one.info["u_command"], r.u_command[:, 1])


def test_sensor_faults_in_an_ekf_formation_hit_only_their_agent():
    sc = FormationScenario.thesis("pd", estimator=True, t_final=4.0, seed=3,
                                  faults=(MeasurementDropout(1.0, 1.0, agent="F2"),
                                          SensorSpike(2.5, "z", 50.0, samples=3, agent="L")))
    r = run_formation(sc)
    c = r.counters
    assert c["F2"]["fault_gps_dropout_samples"] == 100 and c["F2"]["ekf_partial_updates"] == 100
    assert c["L"]["fault_spikes_injected"] == 3 and c["L"]["ekf_rejected_gate"] == 3
    assert c["F1"]["fault_gps_dropout_samples"] == 0 and c["F1"]["ekf_rejected_gate"] == 0
    assert c["L"]["fault_gps_dropout_samples"] == 0 and c["F2"]["ekf_rejected_gate"] == 0
    assert r.fault_flags["gps_dropout"].sum(axis=0).tolist() == [0, 0, 100]
    assert r.fault_flags["spike"].sum(axis=0).tolist() == [3, 0, 0]
    P = r.P_diag[:, :, State.Y]
    assert P[199, 2] > 100.0 * P[99, 2] and P[199, 1] == pytest.approx(P[99, 1], rel=0.01)
    assert np.all(r.formation_error_rms(t_start=3.0) < 0.2)
    assert sc.describe()["faults"][1] == {"kind": "SensorSpike", "time": 2.5, "component": "z",
                                          "magnitude": 50.0, "samples": 3, "agent": "L"}


def test_prediction_loss_falls_back_to_the_naive_reference():
    """NMPC formation (N = 15, dt = 0.05 s, 4 s): the leader's prediction is lost for 0.5 s from t = 0.5 s
    (both followers) and F1's link for 0.25 s from t = 2 s.  The followers' reference horizons are the naive
    ones at exactly those steps and prediction-based at all others; the formation converges as without it."""
    n = 15
    sc = FormationScenario.thesis("nmpc", t_final=4.0, nmpc=NMPCSettings(horizon=n))
    clean = run_formation(sc)
    r = run_formation(replace(sc, faults=(PredictionLoss(0.5, 0.5), PredictionLoss(2.0, 0.25, agent="F1"))))
    lost = {1: set(range(10, 20)) | set(range(40, 45)), 2: set(range(10, 20))}
    assert [r.counters[a]["fault_prediction_loss_steps"] for a in ("L", "F1", "F2")] == [0, 15, 10]
    assert all(r.counters[a]["nmpc_failures"] == 0 and r.counters[a]["nmpc_fallbacks"] == 0 for a in ("L", "F1", "F2"))
    geo, dt = sc.geometry, sc.dt
    for i in (1, 2):
        assert set(np.flatnonzero(r.fault_flags["prediction_loss"][:, i])) == lost[i]
        j = i - 1
        used_naive, used_prediction = set(), set()
        for k in range(r.u.shape[0]):
            pred = r.predictions[k, 0, :n + 1].copy()
            pred[0] = r.x[k, 0]                                   # row 0 := the leader's (true = feedback) state
            for source, used in ((pred, used_prediction), (naive_leader_prediction(r.x[k, 0], n), used_naive)):
                h = follower_reference_horizon(source, r.x[k, i], geo.offsets_array[j], dt, geo.K_array[j],
                                               geo.yaw_offsets_array[j])
                if np.allclose(r.reference_horizons[k, i, :n + 1], h.states, rtol=0, atol=1e-12):
                    used.add(k)
        assert used_naive == lost[i]
        assert used_prediction == set(range(r.u.shape[0])) - lost[i]
    # the formation still converges: final planar error < 10 cm, late RMS within 25 % of the fault-free run
    assert np.all(np.linalg.norm(r.formation_error[-1, :, :2], axis=-1) < 0.1)
    assert np.all(r.formation_error_rms(t_start=3.0) <= 1.25 * clean.formation_error_rms(t_start=3.0))
    assert np.abs(r.x[:, 1:] - clean.x[:, 1:]).max() > 1e-3          # the fault did change the followers' flight


# --- validation ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("make, match", [
    (lambda: MeasurementDropout(-1.0), r"MeasurementDropout.start must be >= 0, got -1.0"),
    (lambda: MeasurementDropout(float("nan")), r"MeasurementDropout.start must be finite"),
    (lambda: MeasurementDropout(1.0, 0.0), r"MeasurementDropout.duration must be > 0, got 0.0"),
    (lambda: MeasurementDropout(1.0, float("inf")), r"MeasurementDropout.duration must be finite"),
    (lambda: MeasurementDropout(1.0, channels=("lidar",)),
     r"channels must be drawn from \('gps', 'ahrs'\), got 'lidar'"),
    (lambda: MeasurementDropout(1.0, channels=()), r"at least one of"),
    (lambda: MeasurementDropout(1.0, channels=("gps", "gps")), r"duplicates"),
    (lambda: MeasurementDropout(1.0, agent=""), r"agent must be None or a non-empty agent name"),
    (lambda: SensorSpike(1.0, "xdot"),
     r"component must be one of \('x', 'y', 'z', 'phi', 'theta', 'psi'\), got 'xdot'"),
    (lambda: SensorSpike(1.0, magnitude=0.0), r"magnitude must be nonzero"),
    (lambda: SensorSpike(1.0, magnitude=float("nan")), r"magnitude must be finite"),
    (lambda: SensorSpike(1.0, samples=0), r"samples must be an integer >= 1, got 0"),
    (lambda: ThrustLoss(1.0, fraction=1.5), r"ThrustLoss.fraction must be in \[0, 1\], got 1.5"),
    (lambda: ThrustLoss(1.0, fraction=-0.1), r"ThrustLoss.fraction must be in \[0, 1\], got -0.1"),
    (lambda: ThrustLoss(1.0, duration=-2.0), r"ThrustLoss.duration must be > 0, got -2.0"),
    (lambda: StuckActuator(1.0, "M_z"),
     r"input_index must be one of \('T', 'M_phi', 'M_theta', 'M_psi'\) or 0..3, got 'M_z'"),
    (lambda: StuckActuator(1.0, 4), r"input_index must be one of .* got 4"),
    (lambda: StuckActuator(1.0, 0, value=float("inf")), r"StuckActuator.value must be finite"),
    (lambda: PredictionLoss(1.0, 0.0), r"PredictionLoss.duration must be > 0"),
    (lambda: FaultSchedule(("gps",)), r"FaultSchedule.faults must hold faults of types .* got str"),
    (lambda: FaultSchedule.coerce("gps"), r"faults must be None, a fault, an iterable"),
])
def test_bad_fault_specs_raise(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_faults_incompatible_with_the_run_raise():
    pd_sc = FormationScenario.thesis("pd", t_final=1.0)
    with pytest.raises(ValueError, match=r"ThrustLoss.agent must be one of \['L', 'F1', 'F2'\], got 'F3'"):
        replace(pd_sc, faults=(ThrustLoss(0.5, agent="F3"),))
    with pytest.raises(ValueError, match=r"ThrustLoss.agent must be one of \['L', 'F1', 'F2'\], got None"):
        replace(pd_sc, faults=(ThrustLoss(0.5),))
    with pytest.raises(ValueError, match="PredictionLoss has no effect: no follower uses the leader's prediction"):
        replace(pd_sc, faults=(PredictionLoss(0.5, 0.2),))
    with pytest.raises(ValueError, match="no estimator fusing them"):
        replace(pd_sc, faults=(MeasurementDropout(0.5, agent="F1"),))
    with pytest.raises(ValueError, match=r"starts at t=2.0 s, after the end of the run \(t_final=1.0 s\)"):
        replace(pd_sc, faults=(ThrustLoss(2.0, agent="F1"),))
    nmpc_sc = FormationScenario.thesis("nmpc", t_final=1.0, nmpc=NMPCSettings(horizon=10))
    with pytest.raises(ValueError, match=r"PredictionLoss.agent must be one of \[None, 'F1', 'F2'\], got 'L' "
                                         r"\(it is not a follower\)"):
        replace(nmpc_sc, faults=(PredictionLoss(0.5, 0.2, agent="L"),))
    mixed = replace(nmpc_sc, followers=(nmpc_sc.followers[0], replace(nmpc_sc.followers[1], controller="pd")))
    with pytest.raises(ValueError, match=r"must be one of \[None, 'F1'\], got 'F2' \(it does not use the leader's"):
        replace(mixed, faults=(PredictionLoss(0.5, 0.2, agent="F2"),))
    assert replace(mixed, faults=PredictionLoss(0.5, 0.2)).faults.injector(0.05, 20, "F2").flags == {}
    with pytest.raises(ValueError, match="ThrustLoss.agent must be None in a single-agent run, got 'F1'"):
        pd_ekf_run(ThrustLoss(1.0, agent="F1"))
    with pytest.raises(ValueError, match="PredictionLoss needs a formation run"):
        pd_ekf_run(PredictionLoss(1.0, 0.5))
    ref = chapter4_reference()
    with pytest.raises(ValueError, match="SensorSpike corrupts measurements, but the run has no estimator"):
        run_closed_loop(CascadePD(PDGains.thesis_table_4_3(), ref, DT), ref, chapter4_x0(), 1.0, DT,
                        faults=[SensorSpike(0.5)])


# --- timing and plots ---------------------------------------------------------------------------------------

def test_sample_grid_and_intervals():
    assert [sample_index(s, 0.01) for s in (0.0, 2.0, 3.0, 0.105, 0.1000000001)] == [0, 200, 300, 11, 10]
    assert MeasurementDropout(2.0, 1.0).mask(0.01, 501).sum() == 100
    assert MeasurementDropout(0.3, 0.7).mask(0.1, 11).nonzero()[0].tolist() == [3, 4, 5, 6, 7, 8, 9]
    assert ThrustLoss(0.8).mask(0.1, 11).nonzero()[0].tolist() == [8, 9, 10]
    assert SensorSpike(0.2, samples=2).mask(0.1, 11).nonzero()[0].tolist() == [2, 3]
    t = 0.1 * np.arange(11)
    flags = np.zeros(11, dtype=bool)
    flags[[2, 3, 4, 9, 10]] = True
    assert fault_intervals(t, flags) == [(pytest.approx(0.2), pytest.approx(0.5)), (pytest.approx(0.9), 1.0)]
    assert fault_intervals(t, np.zeros(11, bool)) == []
    with pytest.raises(ValueError, match="length of t"):
        fault_intervals(t, flags[:5])


def test_mark_faults_shades_every_axes(clean):
    r = pd_ekf_run([MeasurementDropout(1.0, 0.5), MeasurementDropout(3.0, 0.25)])
    fig = plot_tracking(r, "GPS dropouts")
    patches = mark_faults(fig, r.t, r.fault_flags["gps_dropout"], label="GPS lost")
    assert len(patches) == 2 * len(fig.axes) == 8
    spans = sorted({(round(p.get_x(), 9), round(p.get_x() + p.get_width(), 9)) for p in patches})
    assert spans == [(1.0, 1.5), (3.0, 3.25)]
    for ax in fig.axes:                                                 # one legend entry per axes
        ax.legend()
        assert [t.get_text() for t in ax.get_legend().get_texts()].count("GPS lost") == 1
    assert mark_faults(fig.axes[1], clean.t, clean.fault_active) == []
    with pytest.raises(ValueError, match="target must be an Axes"):
        mark_faults([1, 2], r.t, r.fault_active)
    plt.close(fig)


# --- extending ----------------------------------------------------------------------------------------------

@pytest.fixture
def yaw_bias_fault():
    """A fault written as ONE class, outside quadlib: a constant bias on the yaw moment."""
    @dataclass(frozen=True)
    class YawMomentBias(Fault):
        acts_on = "input"
        kinds = ("yaw_bias",)
        counters = ("fault_yaw_bias_steps",)

        start: float
        bias: float = 0.05
        duration: float | None = None
        agent: str | None = None

        @classmethod
        def inject(cls, faults, dt, n_samples):
            masks = [(f.mask(dt, n_samples), f.bias) for f in faults]

            def effect(k, u, counters):
                for mask, bias in masks:
                    if mask[k]:
                        u[..., Input.M_PSI] += bias
                        counters["fault_yaw_bias_steps"] += 1
                return u
            return effect

    yield YawMomentBias
    Fault._registry.remove(YawMomentBias)


def test_a_new_fault_is_one_class(yaw_bias_fault):
    assert yaw_bias_fault in Fault.registered()
    r = pd_ekf_run(yaw_bias_fault(start=1.0, duration=0.5))
    assert r.counters["fault_yaw_bias_steps"] == 50 and r.fault_flags["yaw_bias"].sum() == 50
    assert all(r.counters[k] == 0 for k in FAULT_COUNTERS)          # every counter reported, zeros included
    cmd = r.info["u_command"]
    np.testing.assert_array_equal(r.u[100:150, Input.M_PSI], cmd[100:150, Input.M_PSI] + 0.05)
    sc = FormationScenario.thesis("pd", t_final=1.0, faults=(yaw_bias_fault(0.5, agent="F2"),))
    f = run_formation(sc)
    assert [f.counters[a]["fault_yaw_bias_steps"] for a in ("L", "F1", "F2")] == [0, 0, 50]
    with pytest.raises(TypeError, match="acts_on must be one of"):
        type("Nowhere", (Fault,), {"acts_on": "radio"})
