"""The report under both profiles, the claims added for issue 11 and their criteria."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from quadlib.reproduction import report, transients
from quadlib.reproduction.results import thesis_reported, write_json


def _write_thesis_tables(folder, scale=1.0):
    """Every metric table of reported.json as our results, each value times ``scale``."""
    thesis = thesis_reported()
    for key in report.METRIC_TABLES:
        table = {c: {a: {m: (v * scale if isinstance(v, (int, float)) else v) for m, v in cells.items()}
                     for a, cells in axes.items()} for c, axes in thesis[key].items()}
        write_json(folder, key, table)


def test_report_without_as_run_results_says_not_evaluated_and_never_fail(tmp_path):
    _write_thesis_tables(tmp_path)
    path = report.write_reproduction(tmp_path, "choices")
    text = path.read_text()
    data = json.loads((tmp_path / "reproduction.json").read_text())
    as_run = data["profiles"]["as_run"]
    assert as_run["evaluated"] is False
    assert {c["verdict"] for c in as_run["claims"]} == {"NOT EVALUATED"}
    assert "| as_run | results/as_run | NOT EVALUATED | NOT EVALUATED |" in text
    assert "## Claims, profile `as_run`: NOT EVALUATED" in text
    written = data["profiles"]["as_written"]
    assert written["evaluated"] is True
    assert written["distance"]["n_within_factor_2"] == written["distance"]["n_cells"] > 0   # our cells = thesis's
    assert written["distance"]["median_factor"] == pytest.approx(1.0)


def test_report_scores_each_profile_from_its_own_folder(tmp_path):
    _write_thesis_tables(tmp_path)
    _write_thesis_tables(tmp_path / "as_run", scale=3.0)                          # every cell 3x off
    by_profile = report.profile_report(tmp_path)
    assert by_profile["as_run"]["evaluated"]
    d = by_profile["as_run"]["distance"]
    assert d["n_within_factor_2"] == 0 and d["median_factor"] == pytest.approx(3.0)
    md = report.side_by_side_markdown(by_profile)
    assert "| table_4_5_full_state | PD | x | error_pct | 2.9846 | 2.9846 | 1.0000 | 8.9538 | 3.0000 |" in md
    with pytest.raises(ValueError, match="analyses must map profile names"):
        report.profile_report(tmp_path, {"NMPC's tracking error beats PD's on x, y, z (full state)": "why"})


def test_the_thesis_own_numbers_pass_the_ekf_growth_and_ekf_tr_claims(tmp_path):
    _write_thesis_tables(tmp_path)
    for key, name in report.F2_TABLES.items():                                   # F2 as F1
        write_json(tmp_path, name, json.loads((tmp_path / f"{key}.json").read_text()))
    claims = {c.claim: c for c in report.evaluate_claims(tmp_path)}
    for text in ("The follower NMPC's errors grow more than the follower PD's with the EKF",
                 "The follower NMPC's errors grow more than the follower PD's with the EKF (F2)",
                 "EKF-based NMPC's T_r(5%) beats EKF-based PD's on x, y, z"):
        assert claims[text].verdict == "PASS", (text, claims[text].evidence)
    # the thesis's own Table 5.4 has the PD faster on y (2.43 s against 2.90 s): its claim fails on its numbers
    follower = claims["EKF-based follower NMPC's T_r(5%) beats follower PD's on x, y, z"]
    assert follower.verdict == "FAIL" and "y: NMPC 2.9000 vs PD 2.4300" in follower.evidence
    (tmp_path / "table_5_4_follower_ekf_f2.json").unlink()
    claims = {c.claim: c for c in report.evaluate_claims(tmp_path)}
    f2 = claims["The follower NMPC's errors grow more than the follower PD's with the EKF (F2)"]
    assert f2.verdict == "NOT EVALUATED" and "table_5_4_follower_ekf_f2.json" in f2.evidence


def test_growth_claim_fails_when_the_pd_grows_more(tmp_path):
    _write_thesis_tables(tmp_path)
    ekf = json.loads((tmp_path / "table_5_4_follower_ekf.json").read_text())
    for axis in ekf["PD"]:
        ekf["PD"][axis]["error_pct"] += 10.0
    write_json(tmp_path, "table_5_4_follower_ekf", ekf)
    claim = next(c for c in report.evaluate_claims(tmp_path)
                 if c.claim == "The follower NMPC's errors grow more than the follower PD's with the EKF")
    assert claim.verdict == "FAIL"


def test_transient_claims_from_the_transient_metrics(tmp_path):
    def write(pd_swings, nmpc_swings, pd_peak, nmpc_peak):
        write_json(tmp_path, "transient_metrics", {
            "PD": {"oscillations": dict(zip("xy", pd_swings)), "control_peaks": {"max": pd_peak}},
            "NMPC": {"oscillations": dict(zip("xy", nmpc_swings)), "control_peaks": {"max": nmpc_peak}}})
        return {c.claim: c.verdict for c in report.evaluate_claims(tmp_path)}

    osc = "PD oscillates at the start on x and y while the NMPC does not (full state)"
    peak = "PD's initial control peak is higher than the NMPC's (full state)"
    assert write((2, 1), (0, 0), 1.0, 0.2)[osc] == "PASS"
    verdicts = write((2, 0), (0, 0), 0.1, 0.2)                                   # y does not oscillate
    assert verdicts[osc] == "FAIL" and verdicts[peak] == "FAIL"
    assert write((2, 1), (1, 0), 1.0, 0.2)[osc] == "FAIL"                        # the NMPC swings once
    (tmp_path / "transient_metrics.json").unlink()
    verdicts = {c.claim: c for c in report.evaluate_claims(tmp_path)}
    assert verdicts[osc].verdict == verdicts[peak].verdict == "NOT EVALUATED"
    assert "transient_metrics.json missing" in verdicts[osc].evidence


# --- the criteria ---------------------------------------------------------------------------------------

def test_oscillation_count_of_known_responses():
    t = np.linspace(0.0, 10.0, 2001)
    assert transients.oscillation_count(t, -0.3 * np.exp(-t)) == 0                # overdamped approach
    zeta, wn = 0.2, 3.0                                                          # damped: swings of 52 %, 27 %, ...
    wd = wn * math.sqrt(1 - zeta ** 2)
    e = -0.3 * np.exp(-zeta * wn * t) * np.cos(wd * t)
    expected = sum(math.exp(-zeta * wn * k * math.pi / wd) > transients.SWING_FRACTION for k in range(1, 50))
    assert transients.oscillation_count(t, e) == expected
    assert transients.oscillation_count(t, e, window=0.5) == 0                    # before the first zero crossing
    assert transients.oscillation_count(t, np.zeros_like(t)) == 0
    with pytest.raises(ValueError, match="fraction must be in"):
        transients.oscillation_count(t, e, fraction=1.5)


def test_control_peaks_are_deviations_from_hover_over_the_saturation():
    from quadlib.vehicle.params import InputLimits, QuadParams
    t = np.arange(0.0, 3.0 + 1e-9, 0.01)
    u = np.tile([QuadParams().hover_thrust, 0.0, 0.0, 0.0], (t.size - 1, 1))
    u[10] = [2.1, 1.0, -2.0, 0.5]
    u[250] = [2.1, 2.0, 2.0, 2.0]                                                # after the 2 s window
    peaks = transients.control_peaks(t, u)
    bound = InputLimits().u_max
    assert peaks["T"] == pytest.approx((2.1 - QuadParams().hover_thrust) / bound[0])
    assert peaks["M_theta"] == pytest.approx(1.0) and peaks["max"] == pytest.approx(1.0)
    assert peaks["M_phi"] == pytest.approx(0.5)
    with pytest.raises(ValueError, match=r"u must have shape"):
        transients.control_peaks(t, u[:-1])
