"""Side-by-side comparison of the thesis's printed values with ours, and its qualitative claims checked.

Reads the thesis's values (``quadlib/data/thesis_reported.json``) and our ``results/*.json`` (written by
notebooks 01-05), and produces flat comparison rows, PASS/FAIL claims and ``results/reproduction.md``.
Nothing here computes a control result: every number comes from a results file some notebook wrote.

Both profiles (``quadlib.reproduction.profiles``) are reported: ``as_written`` from ``results/``, ``as_run``
from ``results/as_run/`` (:data:`quadlib.reproduction.results.PROFILE_SUBFOLDER`).  A profile whose folder holds
none of the metric tables is NOT EVALUATED (each of its claims too), never FAIL.  Files the profiles do not
change (:data:`SHARED_RESULTS`, the solver timing) are read from ``results/`` when a profile's folder lacks them.
"""
from __future__ import annotations

import math
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from quadlib.reproduction.results import (PROFILE_SUBFOLDER, fmt, markdown_table, profile_results_dir, read_json,
                                          thesis_reported, write_json, write_markdown)

#: Tables compared cell by cell: reported.json key -> kind of table.
GAIN_TABLES = ("table_4_3_leader_pd", "table_5_1_follower_pd")
METRIC_TABLES = ("table_4_5_full_state", "table_4_6_ekf", "table_5_3_follower_full_state", "table_5_4_follower_ekf")
#: reported.json keys and the results file that answers each (the report test checks all of them).
COUNTERPARTS = {
    "table_4_2_model": "table_4_2_model",
    "table_4_3_leader_pd": "table_4_3_leader_pd",
    "table_4_4_leader_nmpc": "table_4_4_leader_nmpc",
    "eq_4_79_ekf": "eq_4_79_ekf",
    "chapter_4_scenario": "chapter_4_scenario",
    "table_4_5_full_state": "table_4_5_full_state",
    "table_4_6_ekf": "table_4_6_ekf",
    "chapter_5_scenario": "chapter_5_scenario",
    "table_5_1_follower_pd": "table_5_1_follower_pd",
    "table_5_2_follower_nmpc": "table_5_2_follower_nmpc",
    "table_5_3_follower_full_state": "table_5_3_follower_full_state",
    "table_5_4_follower_ekf": "table_5_4_follower_ekf",
    "result_figures": "figures_index",
}
#: Results files the profiles do not change (the NMPC solver and its timing): a profile's folder may lack them.
SHARED_RESULTS = ("nmpc_timing",)
#: The follower F2's tables (same axes and definitions as Tables 5.3 / 5.4, which print F1 only).
F2_TABLES = {"table_5_3_follower_full_state": "table_5_3_follower_full_state_f2",
             "table_5_4_follower_ekf": "table_5_4_follower_ekf_f2"}
#: Tables whose cells the distance to the thesis is measured on (Error % and T_r; the overshoot is printed
#: for psi only).
DISTANCE_TABLES = METRIC_TABLES
DISTANCE_METRICS = ("error_pct", "tr5_s")


@dataclass(frozen=True)
class Row:
    table: str
    group: str   # controller (PD/NMPC) or axis for gain tables
    item: str    # axis or gain name
    metric: str
    thesis: Any
    ours: Any

    @property
    def ratio(self) -> float | None:
        if not isinstance(self.thesis, (int, float)) or not isinstance(self.ours, (int, float)):
            return None
        if self.thesis == 0 or math.isinf(self.ours):
            return None
        return self.ours / self.thesis


def read_results_file(results_dir: str | Path, name: str) -> dict[str, Any]:
    """``results_dir/<name>.json`` as a dict; ``ValueError`` naming the file if it is empty, corrupt or not an
    object (a truncated write, a hand edit): rerun the notebook that writes it."""
    path = Path(results_dir) / f"{name}.json"
    try:
        data = read_json(results_dir, name)
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError
        raise ValueError(f"results file {path} is not valid JSON ({exc}); rerun the notebook that writes it") from None
    if not isinstance(data, dict):
        raise ValueError(f"results file {path} holds a JSON {type(data).__name__} ({str(data)[:40]!r}), not an "
                         f"object of tables; rerun the notebook that writes it")
    return data


def load_results(results_dir: str | Path) -> dict[str, Any]:
    """All results files answering a reported.json key; missing ones are absent from the dict."""
    out = {}
    for key, name in COUNTERPARTS.items():
        path = Path(results_dir) / f"{name}.json"
        if path.exists():
            out[key] = read_results_file(results_dir, name)
    return out


def missing_counterparts(results_dir: str | Path) -> list[str]:
    """reported.json keys (other than ``_about``) without a results file."""
    have = load_results(results_dir)
    return [k for k in thesis_reported() if not k.startswith("_") and k not in have]


def comparison_rows(results_dir: str | Path) -> list[Row]:
    """Every numeric cell of Tables 4.3, 5.1, 4.5, 4.6, 5.3, 5.4 with the thesis value and ours."""
    thesis, ours = thesis_reported(), load_results(results_dir)
    rows: list[Row] = []
    for key in GAIN_TABLES:
        for axis, cell in thesis[key].items():
            if axis == "ga":
                if "min_cost_JG" in cell:
                    mine = _raw(ours, key, "ga", "min_cost_JG")
                    rows.append(Row(key, "GA", "J_G", "min_cost_JG", cell["min_cost_JG"], mine))
                continue
            for gain in ("kP", "kD"):
                mine = _raw(ours, key, axis, gain)
                rows.append(Row(key, axis, axis, gain, cell[gain], mine))
    for key in METRIC_TABLES:
        for controller, axes in thesis[key].items():
            for axis, metrics in axes.items():
                for metric, value in metrics.items():
                    mine = _raw(ours, key, controller, axis, metric)
                    rows.append(Row(key, controller, axis, metric, value, mine))
    return rows


def rows_markdown(rows: list[Row]) -> str:
    body = [[r.table, r.group, r.item, r.metric, r.thesis, r.ours, r.ratio] for r in rows]
    return markdown_table(["Table", "Controller / axis", "Item", "Metric", "Thesis", "Ours", "Ours / thesis"], body)


@dataclass(frozen=True)
class Claim:
    claim: str
    source: str
    passed: bool | None  # None: could not be evaluated (missing results)
    evidence: str
    analysis: str = ""

    @property
    def verdict(self) -> str:
        return {True: "PASS", False: "FAIL", None: "NOT EVALUATED"}[self.passed]


def _raw(ours: dict, key: str, *path: str):
    node = ours.get(key, {})
    for part in path:
        if not isinstance(node, dict):
            return None
        node = node.get(part)
    return node


def _number(value) -> float | None:
    """A results value as a number ("inf"/"-inf" as stored by the results JSON); None if missing, NaN or not a
    number: such a value makes its claim NOT EVALUATED, never FAIL."""
    if value in ("inf", "-inf"):
        return float(value)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
        return None
    return value


def _metric(ours: dict, key: str, controller: str, axis: str, metric: str):
    return _number(_raw(ours, key, controller, axis, metric))


def _why_not_evaluated(ours: dict, key: str, controller: str, axis: str, metric: str) -> str:
    """Evidence for a NOT EVALUATED claim: which file and field, and what is wrong with it."""
    value = _raw(ours, key, controller, axis, metric)
    where = f"{COUNTERPARTS.get(key, key)}.json {controller}/{axis}/{metric}"
    if value is None:
        return f"{where} missing"
    if isinstance(value, float) and math.isnan(value):
        return f"{where} is NaN"
    return f"{where} is {value!r}, not a number"


def _cmp_claim(ours, claim, source, key, metric, better, worse, axes=("x", "y", "z"), analysis=""):
    """PASS if ours[key][better][axis][metric] < ours[key][worse][axis][metric] on every axis."""
    pairs = [(a, _metric(ours, key, better, a, metric), _metric(ours, key, worse, a, metric)) for a in axes]
    if any(b is None or w is None for _, b, w in pairs):
        why = [_why_not_evaluated(ours, key, who, a, metric) for a, b, w in pairs
               for who, v in ((better, b), (worse, w)) if v is None]
        return Claim(claim, source, None, "; ".join(why), analysis)
    ok = all(b < w for _, b, w in pairs)
    ev = "; ".join(f"{a}: {better} {fmt(b)} vs {worse} {fmt(w)}" for a, b, w in pairs)
    return Claim(claim, source, ok, ev, analysis if not ok else "")


def _growth_claim(ours, claim, source, full_key, ekf_key, axes, analysis=""):
    """PASS if the NMPC's mean increase of Error (%) from ``full_key`` to ``ekf_key`` over ``axes`` (percentage
    points) exceeds the PD's (the thesis's own cells satisfy it, as the ratio reading does; a difference stays
    defined where a full-state error is 0)."""
    values = {c: [(a, _metric(ours, full_key, c, a, "error_pct"), _metric(ours, ekf_key, c, a, "error_pct"))
                  for a in axes] for c in ("PD", "NMPC")}
    missing = [_why_not_evaluated(ours, k, c, a, "error_pct") for c, vals in values.items() for a, f, e in vals
               for k, v in ((full_key, f), (ekf_key, e)) if v is None]
    if missing:
        return Claim(claim, source, None, "; ".join(missing), analysis)
    growth = {c: sum(e - f for _, f, e in vals) / len(vals) for c, vals in values.items()}
    ok = growth["NMPC"] > growth["PD"]
    ev = (f"mean increase over {', '.join(axes)}: NMPC {fmt(growth['NMPC'])} vs PD {fmt(growth['PD'])} "
          "percentage points")
    return Claim(claim, source, ok, ev, "" if ok else analysis)


def _transient_claims(data: dict | None, a: dict) -> list[Claim]:
    """Section 4.6.1's claims on the start of the full-state runs (``transient_metrics.json``, notebook 04;
    criteria: :mod:`quadlib.reproduction.transients`)."""
    text_osc = "PD oscillates at the start on x and y while the NMPC does not (full state)"
    text_peak = "PD's initial control peak is higher than the NMPC's (full state)"
    out = []
    try:
        osc = {c: {ax: int(data[c]["oscillations"][ax]) for ax in ("x", "y")} for c in ("PD", "NMPC")}
    except (TypeError, KeyError, ValueError):
        out.append(Claim(text_osc, "4.6.1", None, _why_no_numbers("transient_metrics", data, "PD", "NMPC"),
                         a.get(text_osc, "")))
    else:
        ok = all(osc["PD"][ax] >= 1 for ax in osc["PD"]) and not any(osc["NMPC"].values())
        ev = "; ".join(f"{c}: {osc[c]['x']} swing(s) on x, {osc[c]['y']} on y" for c in osc)
        out.append(Claim(text_osc, "4.6.1", ok, ev + " past the reference by > 5 % of the peak error, first 10 s",
                         "" if ok else a.get(text_osc, "")))
    peaks = {c: _number(_raw({"transient_metrics": data or {}}, "transient_metrics", c, "control_peaks", "max"))
             for c in ("PD", "NMPC")}
    if any(v is None for v in peaks.values()):
        out.append(Claim(text_peak, "4.6.1", None, _why_no_numbers("transient_metrics", data, "PD", "NMPC"),
                         a.get(text_peak, "")))
    else:
        ok = peaks["PD"] > peaks["NMPC"]
        out.append(Claim(text_peak, "4.6.1", ok, f"largest |u - u_hover| / |u_max| in the first 2 s: PD "
                                                 f"{fmt(peaks['PD'])} vs NMPC {fmt(peaks['NMPC'])}",
                         "" if ok else a.get(text_peak, "")))
    return out


def _read_extra(results_dir: Path, name: str, shared_dir: Path | None) -> dict | None:
    for folder in (results_dir, shared_dir):
        if folder is not None and (Path(folder) / f"{name}.json").exists():
            return read_results_file(folder, name)
    return None


def evaluate_claims(results_dir: str | Path, analyses: dict[str, str] | None = None,
                    shared_dir: str | Path | None = None) -> list[Claim]:
    """The thesis's qualitative claims, each judged from our numbers in ``results_dir``.

    ``analyses`` maps a claim's text to a short analysis shown when it fails (written in the report
    notebook after looking at the numbers; never used to change a verdict).  ``shared_dir``: where the
    :data:`SHARED_RESULTS` are read from when ``results_dir`` lacks them.  The follower claims are judged for
    F1 (the thesis's tables) and for F2 (``*_f2.json``).
    """
    results_dir = Path(results_dir)
    ours = load_results(results_dir)
    for name in F2_TABLES.values():
        if (results_dir / f"{name}.json").exists():
            ours[name] = read_results_file(results_dir, name)
    extra = {name: _read_extra(results_dir, name, shared_dir if name in SHARED_RESULTS else None)
             for name in ("nmpc_timing", "ekf_estimation", "formation_summary", "transient_metrics")}
    a = analyses or {}
    comparisons = [
        ("NMPC's tracking error beats PD's on x, y, z (full state)", "Table 4.5, 4.6.1",
         "table_4_5_full_state", "error_pct"),
        ("NMPC's T_r(5%) beats PD's on x, y, z (full state)", "Table 4.5, 4.6.1", "table_4_5_full_state", "tr5_s"),
        ("NMPC still beats PD with the EKF (error on x, y, z)", "Table 4.6, 4.6.2", "table_4_6_ekf", "error_pct"),
        ("EKF-based NMPC's T_r(5%) beats EKF-based PD's on x, y, z", "Table 4.6", "table_4_6_ekf", "tr5_s"),
    ]
    for follower, suffix in (("F1", ""), ("F2", "_f2")):
        tag = "" if follower == "F1" else " (F2)"
        comparisons += [
            (f"Follower NMPC's tracking error beats follower PD's on x, y, z{tag}", "Table 5.3, 5.4.1",
             "table_5_3_follower_full_state" + suffix, "error_pct"),
            (f"Follower NMPC's T_r(5%) beats follower PD's on x, y, z{tag}", "Table 5.3, 5.4.1",
             "table_5_3_follower_full_state" + suffix, "tr5_s"),
            (f"Follower NMPC still beats follower PD with the EKF (error on x, y, z){tag}", "Table 5.4, 5.4.2",
             "table_5_4_follower_ekf" + suffix, "error_pct"),
            (f"EKF-based follower NMPC's T_r(5%) beats follower PD's on x, y, z{tag}",
             "Table 5.4, 5.4.2 (its own y cells: PD 2.43 s, NMPC 2.90 s)",
             "table_5_4_follower_ekf" + suffix, "tr5_s"),
        ]
    claims = [_cmp_claim(ours, text, source, key, metric, "NMPC", "PD", analysis=a.get(text, ""))
              for text, source, key, metric in comparisons]
    # EKF-based errors exceed full-state errors, for both controllers (4.6.2, 5.4.2)
    for full_key, ekf_key, source, who in (("table_4_5_full_state", "table_4_6_ekf", "4.6.2", "leader, ch. 4"),
                                           ("table_5_3_follower_full_state", "table_5_4_follower_ekf", "5.4.2",
                                            "follower, ch. 5"),
                                           ("table_5_3_follower_full_state_f2", "table_5_4_follower_ekf_f2", "5.4.2",
                                            "follower F2, ch. 5")):
        for controller in ("PD", "NMPC"):
            text = f"EKF-based errors exceed full-state errors ({controller}, {who})"
            vals = [(ax, _metric(ours, full_key, controller, ax, "error_pct"),
                     _metric(ours, ekf_key, controller, ax, "error_pct")) for ax in ("x", "y", "z")]
            if any(f is None or e is None for _, f, e in vals):
                why = [_why_not_evaluated(ours, k, controller, ax, "error_pct") for ax, f, e in vals
                       for k, v in ((full_key, f), (ekf_key, e)) if v is None]
                claims.append(Claim(text, source, None, "; ".join(why), a.get(text, "")))
                continue
            ok = all(e > f for _, f, e in vals)
            ev = "; ".join(f"{ax}: full {fmt(f)} vs EKF {fmt(e)}" for ax, f, e in vals)
            claims.append(Claim(text, source, ok, ev, "" if ok else a.get(text, "")))
    for suffix, tag in (("", ""), ("_f2", " (F2)")):
        text = f"The follower NMPC's errors grow more than the follower PD's with the EKF{tag}"
        claims.append(_growth_claim(ours, text, "5.4.2", "table_5_3_follower_full_state" + suffix,
                                    "table_5_4_follower_ekf" + suffix, ("x", "y", "z", "xdot", "ydot"),
                                    a.get(text, "")))
    claims += _transient_claims(extra["transient_metrics"], a)
    # yaw overshoot: PD none, NMPC a few per cent
    text = "PD has no yaw overshoot while NMPC's is a few per cent"
    pd_os = _metric(ours, "table_4_5_full_state", "PD", "psi", "overshoot_pct")
    nmpc_os = _metric(ours, "table_4_5_full_state", "NMPC", "psi", "overshoot_pct")
    if pd_os is None or nmpc_os is None:
        why = [_why_not_evaluated(ours, "table_4_5_full_state", c, "psi", "overshoot_pct")
               for c, v in (("PD", pd_os), ("NMPC", nmpc_os)) if v is None]
        claims.append(Claim(text, "Table 4.5", None, "; ".join(why), a.get(text, "")))
    else:
        ok = pd_os < 0.5 and 0.5 <= nmpc_os <= 10.0
        claims.append(Claim(text, "Table 4.5", ok, f"PD {fmt(pd_os)} %, NMPC {fmt(nmpc_os)} %",
                            "" if ok else a.get(text, "")))
    # formation converges to the V shape
    text = "The followers converge to the V shape (distance 2 sqrt 2 m)"
    fs = extra["formation_summary"]
    finals = _numbers(fs, "final_distance_m")
    if finals is None:
        claims.append(Claim(text, "5.3, 5.4", None, _why_no_numbers("formation_summary", fs, "final_distance_m"),
                            a.get(text, "")))
    else:
        target = 2 * math.sqrt(2)
        finals = fs["final_distance_m"]
        ok = all(abs(d - target) / target < 0.05 for d in _flatten(finals))
        claims.append(Claim(text, "5.3, 5.4", ok, f"final leader-follower distances {finals} m vs {target:.4f} m",
                            "" if ok else a.get(text, "")))
    # computation: PD far cheaper than NMPC (the thesis's NMPC: IPOPT)
    text = "PD costs far less computation than NMPC (IPOPT, the thesis's solver)"
    tm = extra["nmpc_timing"]
    if _numbers(tm, "ipopt_median_ms") is None or _numbers(tm, "pd_step_median_ms") is None:
        why = _why_no_numbers("nmpc_timing", tm, "ipopt_median_ms", "pd_step_median_ms")
        claims.append(Claim(text, "4.6.1", None, f"{why} (the IPOPT benchmark)", a.get(text, "")))
    else:
        ratio = _numbers(tm, "ipopt_median_ms")[0] / _numbers(tm, "pd_step_median_ms")[0]
        # wall times differ between runs: the evidence names the threshold only, so that the report stays
        # byte-identical across reruns; the measured values are in results/nmpc_timing.json
        claims.append(Claim(text, "4.6.1", ratio > 10,
                            "IPOPT median solve > 10 x one PD step" if ratio > 10 else
                            "IPOPT median solve <= 10 x one PD step",
                            a.get(text, "")))
    # EKF accuracy
    text = "The EKF estimates are accurate (position RMS below the GPS noise)"
    ee = extra["ekf_estimation"]
    if _numbers(ee, "position_rms_m") is None or _numbers(ee, "gps_sigma_m") is None:
        claims.append(Claim(text, "4.6.2", None, _why_no_numbers("ekf_estimation", ee, "position_rms_m", "gps_sigma_m"),
                            a.get(text, "")))
    else:
        rms, gps = ee["position_rms_m"], max(_numbers(ee, "gps_sigma_m"))
        ok = all(v < gps for v in _numbers(ee, "position_rms_m"))
        claims.append(Claim(text, "4.6.2", ok, f"position estimation RMS {rms} m vs GPS sigma {gps} m",
                            "" if ok else a.get(text, "")))
    return claims


def _numbers(data: dict | None, field: str) -> list[float] | None:
    """Every number under ``data[field]`` (nested lists/dicts), or None if missing, NaN or not numeric."""
    if not isinstance(data, dict) or field not in data:
        return None
    try:
        values = _flatten(data[field])
    except (TypeError, ValueError):
        return None
    return values if values and not any(math.isnan(v) for v in values) else None


def _why_no_numbers(name: str, data: dict | None, *fields: str) -> str:
    if data is None:
        return f"{name}.json missing"
    bad = [f for f in fields if _numbers(data, f) is None]
    return "; ".join(f"{name}.json {f} " + ("missing" if f not in data else f"is {data[f]!r}, not numbers")
                     for f in bad)


def _flatten(obj) -> list[float]:
    if isinstance(obj, dict):
        return [v for x in obj.values() for v in _flatten(x)]
    if isinstance(obj, (list, tuple)):
        return [v for x in obj for v in _flatten(x)]
    return [float(obj)]


def claims_markdown(claims: list[Claim]) -> str:
    rows = [[c.claim, c.source, c.verdict, c.evidence, c.analysis] for c in claims]
    return markdown_table(["Claim", "Thesis", "Verdict", "Our numbers", "Analysis"], rows)


def _log_distance(row: Row) -> float | None:
    """|log10(ours / thesis)| of a metric cell; inf where ours is 0, inf or 'never'; None where the cell
    cannot be scored (the thesis prints 0 or '/', or ours is missing)."""
    if not isinstance(row.thesis, (int, float)) or row.thesis == 0:
        return None
    mine = _number(row.ours)
    if mine is None:
        return None
    return abs(math.log10(mine / row.thesis)) if math.isfinite(mine) and mine > 0 else math.inf


def distance(rows: list[Row], tables=DISTANCE_TABLES, metrics=DISTANCE_METRICS) -> dict:
    """Distance of our cells to the thesis's over ``tables`` x ``metrics``: ``n_cells`` scored,
    ``n_within_factor_2``, ``median_factor`` (10 ** median |log10(ours / thesis)|; inf if most cells are
    unscorable far) and ``n_not_evaluated`` (cells whose value is missing)."""
    dists, missing = [], 0
    for r in rows:
        if r.table not in tables or r.metric not in metrics:
            continue
        d = _log_distance(r)
        if d is None:
            missing += isinstance(r.thesis, (int, float)) and r.thesis != 0
            continue
        dists.append(d)
    median = statistics.median(dists) if dists else math.nan
    return {"n_cells": len(dists), "n_within_factor_2": sum(d <= math.log10(2) for d in dists),
            "median_factor": 10 ** median if math.isfinite(median) else median, "n_not_evaluated": missing}


def profile_evaluated(results_dir: str | Path) -> bool:
    """A profile's results folder holds at least one of the metric tables (else: NOT EVALUATED)."""
    return any((Path(results_dir) / f"{COUNTERPARTS[k]}.json").exists() for k in METRIC_TABLES)


def profile_report(results_dir: str | Path, analyses: dict[str, dict[str, str]] | None = None) -> dict:
    """Per profile (``as_written``, ``as_run``): ``evaluated``, ``folder``, comparison ``rows``, ``claims`` and
    the ``distance`` over Tables 4.5, 4.6, 5.3, 5.4 (:func:`distance`); ``results_dir`` is the top-level
    ``results/``, ``analyses`` maps a profile name to that profile's analyses (:func:`evaluate_claims`)."""
    unknown = set(analyses or {}) - set(PROFILE_SUBFOLDER)
    if unknown:
        raise ValueError(f"analyses must map profile names {sorted(PROFILE_SUBFOLDER)} to analyses, got "
                         f"{sorted(unknown)}")
    out = {}
    for name in PROFILE_SUBFOLDER:
        folder = profile_results_dir(results_dir, name)
        rows = comparison_rows(folder)
        out[name] = {"evaluated": profile_evaluated(folder), "folder": str(folder), "rows": rows,
                     "claims": evaluate_claims(folder, (analyses or {}).get(name), shared_dir=results_dir),
                     "distance": distance(rows)}
    return out


def verdict_counts(claims: list[Claim]) -> str:
    n_pass = sum(c.passed is True for c in claims)
    n_fail = sum(c.passed is False for c in claims)
    return f"{n_pass} pass, {n_fail} fail, {len(claims) - n_pass - n_fail} not evaluated"


def distance_text(d: dict, evaluated: bool) -> str:
    if not evaluated:
        return "NOT EVALUATED"
    return (f"{d['n_within_factor_2']} of {d['n_cells']} cells within a factor 2, median factor "
            f"{factor_text(d['median_factor'])}")


def factor_text(factor: float) -> str:
    """A median factor for people: two decimals, 'inf' when most cells are infinitely far (0 or 'never')."""
    return f"{factor:.2f}" if math.isfinite(factor) else str(factor)


def side_by_side_markdown(report: dict) -> str:
    """Every cell of Tables 4.3, 4.5, 4.6, 5.1, 5.3, 5.4: the thesis, then ours and the ratio per profile."""
    names = list(report)
    base = report[names[0]]["rows"]
    header = ["Table", "Controller / axis", "Item", "Metric", "Thesis"]
    for n in names:
        header += [n, f"{n} / thesis"]
    body = []
    for i, r in enumerate(base):
        row = [r.table, r.group, r.item, r.metric, r.thesis]
        for n in names:
            other = report[n]["rows"][i]
            row += [other.ours, other.ratio] if report[n]["evaluated"] else ["NOT EVALUATED", None]
        body.append(row)
    return markdown_table(header, body)


def claims_side_by_side_markdown(report: dict) -> str:
    """Every claim's verdict under each profile."""
    names = list(report)
    claims = [c.claim for c in report[names[0]]["claims"]]
    by_profile = {n: {c.claim: c for c in report[n]["claims"]} for n in names}
    rows = [[text, by_profile[names[0]][text].source] + [by_profile[n][text].verdict if text in by_profile[n]
                                                          else "NOT EVALUATED" for n in names] for text in claims]
    return markdown_table(["Claim", "Thesis"] + names, rows)


def write_reproduction(results_dir: str | Path, choices_md: str, analyses: dict[str, dict[str, str]] | None = None,
                       notes_md: str = "", profiles_md: str = "") -> Path:
    """Write ``results/reproduction.md`` and ``results/reproduction.json``: both profiles side by side
    (distance, claims, every cell), then each profile's claims with their evidence; ``profiles_md`` (the
    hypotheses, metric candidates and ablation, :mod:`quadlib.reproduction.profile_report`) after them."""
    report = profile_report(results_dir, analyses)
    written = report["as_written"]
    missing = missing_counterparts(results_dir)
    write_json(results_dir, "reproduction", {
        "rows": [_row_json(r) for r in written["rows"]],
        "claims": [_claim_json(c) for c in written["claims"]],
        "missing_counterparts": missing,
        "profiles": {name: {"evaluated": p["evaluated"], "distance": p["distance"],
                            "claims": [_claim_json(c) for c in p["claims"]],
                            "rows": [_row_json(r) for r in p["rows"]]} for name, p in report.items()},
    })
    summary = markdown_table(
        ["Profile", "Folder", "Cells of Tables 4.5, 4.6, 5.3, 5.4 (Error %, T_r)", "Claims"],
        [[name, "results/" + PROFILE_SUBFOLDER[name], distance_text(p["distance"], p["evaluated"]),
          verdict_counts(p["claims"]) if p["evaluated"] else "NOT EVALUATED"] for name, p in report.items()])
    parts = [
        "# Reproduction report: the thesis beside quadlib",
        "Generated by `notebooks/06_reproduction_report.ipynb` from `results/*.json` (profile `as_written`) and "
        "`results/as_run/*.json` (profile `as_run`); every 'Ours' number comes from running the code "
        "(`make reproduce`). A profile whose tables are missing is NOT EVALUATED, never FAIL.",
        "## Both profiles at a glance", summary,
        "## Claims under both profiles", claims_side_by_side_markdown(report),
    ]
    for name, p in report.items():
        title = f"## Claims, profile `{name}`: " + (verdict_counts(p["claims"]) if p["evaluated"] else
                                                     "NOT EVALUATED (its results folder holds no tables; run "
                                                     f"notebooks 02-05 with PROFILE = '{name}')")
        parts += [title, claims_markdown(p["claims"])]
    parts += ["## Every table cell under both profiles", side_by_side_markdown(report),
              "## What the thesis leaves unspecified, and our choices", choices_md, profiles_md, notes_md,
              ("## Missing counterparts\n\n" + ", ".join(missing)) if missing else ""]
    return write_markdown(results_dir, "reproduction", "\n\n".join(part for part in parts if part))


def _row_json(r: Row) -> dict:
    return {"table": r.table, "group": r.group, "item": r.item, "metric": r.metric, "thesis": r.thesis,
            "ours": r.ours, "ratio": r.ratio}


def _claim_json(c: Claim) -> dict:
    return {"claim": c.claim, "source": c.source, "verdict": c.verdict, "evidence": c.evidence,
            "analysis": c.analysis}
