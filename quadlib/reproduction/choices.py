"""The one place that lists what the thesis leaves unspecified or prints inconsistently, and our choice.

Each entry reads the value from the code that uses it (so the list cannot drift from the implementation);
the report notebook and the README render :func:`choices_markdown`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadlib.control.nmpc import Q_TABLE_4_4, NMPCSettings
from quadlib.control.pd import PD_DT
from quadlib.estimation.ekf import EKFSettings
from quadlib.estimation.noise import NoiseModel
from quadlib.reproduction.metrics import ANGLE_SCALE, DEFAULT_WINDOW_S, SETTLING_THRESHOLD
from quadlib.simulation.scenarios import T_FINAL_DEFAULT
from quadlib.tuning.ga import GAConfig
from quadlib.vehicle.model import PLANT_MAX_STEP
from quadlib.vehicle.params import InputLimits, QuadParams
from quadlib.vehicle.reference import YawSquareWave


@dataclass(frozen=True)
class Choice:
    quantity: str
    thesis: str
    ours: str
    why: str


def all_choices() -> list[Choice]:
    yaw, ga, lim, par, noise = YawSquareWave(), GAConfig(), InputLimits(), QuadParams(), NoiseModel()
    nmpc, gate = NMPCSettings(), EKFSettings(dt=PD_DT).innovation_gate_sigma
    out = [
        Choice("Simulation length", "not stated",
               f"{T_FINAL_DEFAULT:g} s", "about one turn of the helix (2 pi / 0.1 = 62.8 s); a notebook parameter"),
        Choice("Yaw square signal", "'a square signal', no amplitude or period",
               f"{yaw.high:g} rad for the first half of each {yaw.period:g} s period, {yaw.low:g} rad for the second",
               "a step at t = 0 gives T_r(5%) and overshoot a clear meaning; `YawSquareWave` parameters"),
        Choice("GA weights w1, w2", "w1 + w2 = 1, values not given",
               f"w1 = {ga.w1:g}, w2 = {ga.w2:g}", "tracking accuracy first, control energy second"),
        Choice("Thrust ISC term of (4.17)", "integral of u1^2",
               "integral of (u1 - m g)^2", "m g is a constant no gain can change; it would dominate J_G"),
        Choice("GA search box", "not stated",
               "kP_xy, kD_xy in [0.01, 2]; kP in [0.1, 20], kD in [0.1, 5] for z, attitude, yaw",
               "contains Table 4.3 and keeps every candidate's discrete loop stable"),
        Choice("Thrust bound", "|u1| <= 2.1 N (Table 4.3)",
               f"{lim.thrust_min:g} <= u1 <= {lim.thrust_max:g} N", "a rotor cannot push downwards"),
        Choice("Roll-reference sign of (4.4)", "phi_ref = kPy e_y + kDy de_y",
               "phi_ref = -(kPy e_y + kDy de_y)",
               "with (3.10) a positive roll accelerates towards -y; as printed the loop is unstable"),
        Choice("Inverse mixer (3.22)", "yaw column printed as +-1/(4 k_T)",
               "+-1/(4 k_tau)", "the exact inverse of (3.21); tested"),
        Choice("Mixer constants", "l, k_T, k_tau not given",
               f"l = {par.arm_length:g} m, k_T = {par.k_thrust:g} N s^2, k_tau = {par.k_torque:g} N m s^2",
               "only used to show rotor speeds; the model's inputs are thrust and moments"),
        Choice("PD control period", "not stated", f"{PD_DT:g} s",
               "fast against the attitude loop (poles near -9 rad/s)"),
        Choice("Plant integration", "one explicit Euler step per sample (4.47)/(4.65)",
               f"RK4, sub-steps of at most {PLANT_MAX_STEP * 1e3:g} ms",
               "the simulated truth should not be a discretisation artefact; Euler stays in the predictors"),
        Choice("Initial state X0", "printed with 10 entries", "x = y = 0.3 m, all else 0 (12 entries)",
               "the reading stated in section 4.5"),
        Choice("Injected measurement noise", "'additive white Gaussian noise', levels not given (only the "
               "filter's R_v of (4.79))",
               f"GPS sigma {noise.gps_sigma_xy:g} m (x, y), {noise.gps_sigma_z:g} m (z); AHRS "
               f"{np.rad2deg(noise.ahrs_sigma_roll_pitch):g} deg (roll, pitch), "
               f"{np.rad2deg(noise.ahrs_sigma_yaw):g} deg (yaw)",
               "RTK-grade GPS: with metre-class GPS the thesis's filter (4.79) + PD loses the vehicle "
               "(the thrust has 0.14 N of headroom); `quadlib.estimation.noise`"),
        Choice("Injected process noise", "not given (wind neglected)",
               f"random accelerations {noise.accel_sigma:g} m s^-1.5, angular accelerations "
               f"{noise.ang_accel_sigma:g} rad s^-1.5",
               "small unmodelled effects only, as the thesis neglects wind"),
        Choice("EKF transition matrix", "A = dF/dX (continuous) in (4.70)", "Phi = I + T dF/dX (AD of (4.65))",
               "the discrete covariance propagation needs the discrete Jacobian"),
        Choice("EKF Jacobian (4.77)", "hand-written, omits the translational terms and mixes rows",
               "CasADi automatic differentiation", "notebook 04 shows the differences numerically"),
        Choice("Error (%)", "not defined",
               f"100 RMS(e) over the last {DEFAULT_WINDOW_S:g} s / max |reference|",
               "steady-state relative tracking accuracy; the transient is measured by T_r; "
               "`quadlib.reproduction.metrics`"),
        Choice("T_r(5%)", "not defined",
               f"time after which |e| stays below {SETTLING_THRESHOLD:.0%} of its peak (yaw: first step)",
               "the classical 5 % settling time applied to the tracking error"),
        Choice("Overshoot (%)", "not defined", "step overshoot of psi on the first yaw step (python-control)",
               "only the yaw reference has steps; '/' for x, y, z as in the thesis"),
        Choice("Yaw metrics with preview", "not discussed",
               "the NMPC's first yaw step is evaluated up to one horizon (5 s) before the next switch",
               "from then on the NMPC sees the next step and turns early (preview), which is not the step response"),
        Choice("Followers' yaw Error (%)", "not defined", f"normalised by {ANGLE_SCALE:.4g} rad (pi)",
               "the followers' yaw reference is the leader's heading, ~0: a relative error would be meaningless"),
        Choice("NMPC Q of Table 4.4", "diag(1,1,1,1,1,1,1,1,1,1,0): 11 entries for 12 states",
               "diag(" + ",".join(f"{q:g}" for q in Q_TABLE_4_4) + ")", "ones on x..q, 0 on the yaw rate r"),
        Choice("Follower NMPC Q of Table 5.2", "11 ones for 12 states", "Q = I (12 ones)",
               "the missing entry read as 1, so the formation controller's yaw-rate reference is tracked"),
        Choice("NMPC input penalty (4.40)", "||U||_R^2", "||U||_R^2 as printed (not U - U_hover)",
               "kept faithful; it pulls the thrust below m g and causes a small steady altitude lag"),
        Choice("NMPC tilt bounds (4.62)", "on X_U(k+j), j in [0, N]", "on X_1 .. X_N",
               "X_0 is pinned to the (noisy) feedback; bounding it too makes the NLP infeasible"),
        Choice("Follower velocity over the horizon in (5.62)", "v_i(k+j), unknown in advance",
               "v_i^ref itself, so e(k+j+1) = (I - T K) e(k+j)", "the follower is assumed to track its reference"),
        Choice("Follower PD attitude-reference rate", "d e_phi/dt of (5.34), not specified",
               "exact derivative of (5.32)-(5.33) through the model (3.10), 0.1 s low-pass on v_ref",
               "a finite difference of the noisy EKF velocity makes the moments chatter and the followers fall"),
        Choice("Chapter-5 gains", "Tables 4.3 and 5.1", "as_written: our own GA results (notebooks 02 and 05); "
               "as_run: the thesis's Tables 4.3 and 5.1, not re-tuned",
               "as_written re-runs the tuning (the thesis's gains are scored under the same cost); as_run "
               "reconstructs the thesis's runs, which flew its printed gains, and re-tuning is the slowest part of "
               "the reproduction (notebook 02 scores both gain sets under the as_run cost)"),
        Choice("Attitude part of the NMPC references", "R_X(k) of (4.38) and (5.64) give positions, velocities "
               "and yaw; roll, pitch and body rates not discussed",
               "leader: the helix's flat-output roll, pitch and p, q (the attitude that flies it); followers: "
               "phi = theta = p = q = 0",
               "the leader's reference is a known trajectory, the followers' is built online from velocities "
               "(5.63)-(5.64) only; kept as is (not made consistent): the text decides neither, and either "
               "choice changes every chapter-5 NMPC run"),
        Choice("Followers' altitude reference", "not defined (the V of (5.6)-(5.7) is planar)",
               "the leader's altitude and climb rate (its NMPC prediction for NMPC followers)",
               "the followers fly at the leader's altitude; `quadlib.formation.references`"),
        Choice("Yaw D term of (4.12)", "k_D de_psi/dt", "k_D (-psi'), psi' the Euler yaw rate (3.19), in both "
               "profiles", "psi_ref is piecewise constant: equal to de_psi/dt between steps, without the "
               "impulse of a step (derivative kick); `quadlib.control.pd`"),
        Choice("NMPC solver", "IPOPT through CasADi", f"'{nmpc.backend}' in the notebooks (one Gauss-Newton SQP "
               "iteration per period, warm-started); IPOPT in the benchmarks",
               "the same NLP, far faster; the difference it makes to Table 4.5's NMPC column is measured "
               "(notebook 04 under as_run: results/as_run/backend_difference.json, shown in the report)"),
        Choice("EKF innovation gate", "none", f"a measurement whose innovation exceeds {gate:g} sigma on any "
               "component is rejected", "guards the filter against sensor spikes (the fault study of notebook "
               "04); it rejects nothing in the thesis's runs (ekf_rejected_gate = 0 in results/ekf_estimation.json)"),
    ]
    return out


def choices_markdown() -> str:
    rows = ["| Quantity | Thesis | Ours | Why |", "|---|---|---|---|"]
    def cell(text: str) -> str:
        return text.replace("|", "\\|")

    rows += [f"| {cell(c.quantity)} | {cell(c.thesis)} | {cell(c.ours)} | {cell(c.why)} |" for c in all_choices()]
    return "\n".join(rows)
