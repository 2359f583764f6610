"""Side-by-side comparison of the thesis's printed values with ours, and its qualitative claims checked.

Reads the thesis's values (``quadlib/data/thesis_reported.json``) and our ``results/*.json`` (written by
notebooks 01-05), and produces flat comparison rows, PASS/FAIL claims and ``results/reproduction.md``.
Nothing here computes a control result: every number comes from a results file some notebook wrote.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from quadlib.reproduction.results import fmt, markdown_table, read_json, thesis_reported, write_json, write_markdown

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


def evaluate_claims(results_dir: str | Path, analyses: dict[str, str] | None = None) -> list[Claim]:
    """The thesis's qualitative claims, each judged from our numbers.

    ``analyses`` maps a claim's text to a short analysis shown when it fails (written in the report
    notebook after looking at the numbers; never used to change a verdict).
    """
    ours = load_results(results_dir)
    extra = {}
    for name in ("nmpc_timing", "ekf_estimation", "formation_summary"):
        path = Path(results_dir) / f"{name}.json"
        extra[name] = read_results_file(results_dir, name) if path.exists() else None
    a = analyses or {}
    comparisons = (
        ("NMPC's tracking error beats PD's on x, y, z (full state)", "Table 4.5, 4.6.1",
         "table_4_5_full_state", "error_pct"),
        ("NMPC's T_r(5%) beats PD's on x, y, z (full state)", "Table 4.5, 4.6.1", "table_4_5_full_state", "tr5_s"),
        ("NMPC still beats PD with the EKF (error on x, y, z)", "Table 4.6, 4.6.2", "table_4_6_ekf", "error_pct"),
        ("Follower NMPC's tracking error beats follower PD's on x, y, z", "Table 5.3, 5.4.1",
         "table_5_3_follower_full_state", "error_pct"),
        ("Follower NMPC's T_r(5%) beats follower PD's on x, y, z", "Table 5.3, 5.4.1",
         "table_5_3_follower_full_state", "tr5_s"),
        ("Follower NMPC still beats follower PD with the EKF (error on x, y, z)", "Table 5.4, 5.4.2",
         "table_5_4_follower_ekf", "error_pct"),
    )
    claims = [_cmp_claim(ours, text, source, key, metric, "NMPC", "PD", analysis=a.get(text, ""))
              for text, source, key, metric in comparisons]
    # EKF-based errors exceed full-state errors, for both controllers (4.6.2, 5.4.2)
    for full_key, ekf_key, source, who in (("table_4_5_full_state", "table_4_6_ekf", "4.6.2", "leader, ch. 4"),
                                           ("table_5_3_follower_full_state", "table_5_4_follower_ekf", "5.4.2",
                                            "follower, ch. 5")):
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


def write_reproduction(results_dir: str | Path, choices_md: str, analyses: dict[str, str] | None = None,
                       notes_md: str = "") -> Path:
    """Write ``results/reproduction.md`` and ``results/reproduction.json``."""
    rows = comparison_rows(results_dir)
    claims = evaluate_claims(results_dir, analyses)
    missing = missing_counterparts(results_dir)
    write_json(results_dir, "reproduction", {
        "rows": [{"table": r.table, "group": r.group, "item": r.item, "metric": r.metric,
                  "thesis": r.thesis, "ours": r.ours, "ratio": r.ratio} for r in rows],
        "claims": [{"claim": c.claim, "source": c.source, "verdict": c.verdict, "evidence": c.evidence,
                    "analysis": c.analysis} for c in claims],
        "missing_counterparts": missing,
    })
    n_pass = sum(c.passed is True for c in claims)
    n_fail = sum(c.passed is False for c in claims)
    text = "\n\n".join([
        "# Reproduction report: the thesis beside quadlib",
        "Generated by `notebooks/06_reproduction_report.ipynb` from `results/*.json`; every 'Ours' number "
        "comes from running the code (`make reproduce`).",
        f"## Claims: {n_pass} pass, {n_fail} fail, {len(claims) - n_pass - n_fail} not evaluated",
        claims_markdown(claims),
        "## Every table cell",
        rows_markdown(rows),
        "## What the thesis leaves unspecified, and our choices",
        choices_md,
        notes_md,
        ("## Missing counterparts\n\n" + ", ".join(missing)) if missing else "",
    ])
    return write_markdown(results_dir, "reproduction", text)
