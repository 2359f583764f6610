"""The two profiles side by side, as Markdown for the report notebook and ``results/profiles.md``.

Reads what :func:`quadlib.reproduction.profile_evidence.write_evidence` computed (``results/profile_evidence.json``:
every chapter-4/5 run under both profiles, the metric candidates, the ablation) and what
``python -m quadlib bench ga`` computed (``results/ga_comparison.json``).  Both take minutes to an hour of
closed-loop runs, so the report renders the committed files instead of recomputing them; the commands above
regenerate them.  Nothing here computes a number.
"""
from __future__ import annotations

from quadlib.reproduction.results import fmt, markdown_table

#: The evidence groups, in the order the report shows them.
GROUP_TITLES = {
    "table_4_5": "Table 4.5 (leader, full state)",
    "table_4_6": "Table 4.6 (leader, EKF)",
    "table_5_3": "Table 5.3 (followers, full state)",
    "table_5_4": "Table 5.4 (followers, EKF)",
    "tables_4_5_and_5_3": "Tables 4.5 + 5.3 (all full-state cells)",
}


def _distance(score: dict) -> str:
    median = score["median_abs_log10"]
    median = f"{median:.3f}" if isinstance(median, (int, float)) else str(median)  # e.g. 'never settles'
    return f"{score['n_within_factor_2']}/{score['n_cells']} within x2, median |log10| {median}"   # escaped by the table


def profiles_markdown(evidence: dict, ga_comparison: dict | None = None) -> str:
    """Markdown: distance to the thesis per profile and table, the switches with their evidence, the
    ablation, the metric candidates, the simulation-length sweep, the inferred w2 and the tuner comparison."""
    groups = evidence["groups"]
    out = ["### Distance to the thesis under both profiles", "",
           markdown_table(["Cells", "as_written", "as_run"],
                          [[title, _distance(groups[key]["scores"]["as_written"]),
                            _distance(groups[key]["scores"]["as_run"])]
                           for key, title in GROUP_TITLES.items() if key in groups])]
    not_wired = evidence.get("chapter_5_not_wired") or []
    if not_wired:
        out += ["", f"Chapter 5 under `as_run` does not yet apply: {', '.join(f'`{s}`' for s in not_wired)} "
                    "(the formation engine runs the thesis's plant and PD as written)."]

    out += ["", "### The `as_run` hypotheses, each with its evidence", "",
            markdown_table(["Switch", "Values", "Evidence from the thesis", "Verdict", "Adopted"],
                           [[s["name"], ", ".join(f"{k} = {v}" for k, v in s["values"].items()), s["evidence"],
                             s["verdict"], "yes" if s["adopted"] else "no (dropped)"]
                            for s in evidence["switches"]])]

    for key, title in GROUP_TITLES.items():
        if key not in groups or "ablation" not in groups[key]:
            continue
        out += ["", f"### Ablation, {title}: each switch turned off alone", "",
                markdown_table(["Profile", "Cells within x2", "Median |log10(ours/thesis)|"],
                               [[name, f"{s['n_within_factor_2']}/{s['n_cells']}", s["median_abs_log10"]]
                                for name, s in groups[key]["ablation"].items()])]

    for key, title in GROUP_TITLES.items():
        candidates = groups.get(key, {}).get("candidates")
        if not candidates:
            continue
        rows = []
        for metric in sorted({m for per in candidates.values() for m in per}):
            for definition in sorted({d for per in candidates.values() for d in per.get(metric, {})}):
                rows.append([metric, definition] + [
                    _distance(candidates[p][metric][definition]) if definition in candidates[p].get(metric, {})
                    else "/" for p in ("as_written", "as_run")])
        out += ["", f"### Metric candidates, {title}", "",
                markdown_table(["Metric", "Definition", "as_written", "as_run"], rows)]

    sweep = evidence.get("length_sweep_table_4_5")
    if sweep:
        out += ["", "### Simulation length (Table 4.5 under `as_run`)", "",
                markdown_table(["Length [s]", "Cells within x2", "Median |log10|"],
                               [[f"{float(k):g}", f"{v['n_within_factor_2']}/{v['n_cells']}", v["median_abs_log10"]]
                                for k, v in sorted(sweep.items(), key=lambda kv: float(kv[0]))])]
    w2 = evidence.get("w2_from_min_JG_1_2821")
    if w2:
        out += ["", "### The GA weight w2 inferred from J_G = 1.2821 of the Table 4.3 gains (the one fitted value)",
                "", markdown_table(["Cost", "w2"],
                                   [[k, v if isinstance(v, str) else fmt(v, 5)] for k, v in w2.items()])]
    if ga_comparison:
        methods = ga_comparison["methods"]
        out += ["", f"### Tuners at the thesis's budget ({ga_comparison['budget_evaluations']} evaluations, "
                    f"{len(ga_comparison['seeds'])} seeds; Table 4.3's gains score "
                    f"J_G = {ga_comparison['thesis_gains_JG']:.4f} under the same cost)", "",
                markdown_table(["Method", "J_G mean", "std", "min", "max", "seeds beating Table 4.3"],
                               [[name + (" (default)" if name == ga_comparison.get("best_method") else ""),
                                 m["mean"], m["std"], m["min"], m["max"],
                                 f"{m['n_beating_thesis_gains']}/{len(ga_comparison['seeds'])}"]
                                for name, m in methods.items()])]
    return "\n".join(out) + "\n"


#: The tables whose ``scores_<table>.json`` notebooks 04 and 05 write (per profile folder).
SCORED_TABLES = {"table_4_5_full_state": "Table 4.5 (leader, full state)", "table_4_6_ekf": "Table 4.6 (leader, EKF)",
                 "table_5_3_follower_full_state": "Table 5.3 (follower F1, full state)",
                 "table_5_4_follower_ekf": "Table 5.4 (follower F1, EKF)"}


def scores_markdown(results_dir) -> str:
    """Markdown of the ``scores_<table>.json`` the notebooks wrote under each profile's folder of
    ``results_dir`` (the top-level ``results/``): per table the metric candidates under both profiles and the
    ``as_run`` ablation.  A profile or table without its file is NOT EVALUATED."""
    from pathlib import Path

    from quadlib.reproduction.results import PROFILE_SUBFOLDER, profile_results_dir, read_json

    def load(profile: str, table: str):
        folder = profile_results_dir(results_dir, profile)
        return read_json(folder, f"scores_{table}") if (Path(folder) / f"scores_{table}.json").exists() else None

    out = ["## Metric candidates and the per-hypothesis ablation, from this run's simulations", "",
           "Each candidate definition of Error (%) and T_r(5%) measured on the runs behind the tables above and "
           "scored against the thesis's cells of that column; under `as_run` (full mode) the full-state tables "
           "with each switch turned off alone (and each dropped switch turned on). Written by notebooks 04 and 05 "
           "(`scores_<table>.json`)."]
    names = list(PROFILE_SUBFOLDER)
    for table, title in SCORED_TABLES.items():
        data = {p: load(p, table) for p in names}
        rows = [["(the profile's own definitions)", "both"] +
                [_distance(d["score"]) if d else "NOT EVALUATED" for d in data.values()]]
        for metric in ("error_pct", "tr5_s"):
            definitions = sorted({k for d in data.values() if d for k in d["candidates"].get(metric, {})})
            rows += [[metric, definition] + [_distance(d["candidates"][metric][definition])
                                             if d and definition in d["candidates"].get(metric, {})
                                             else "NOT EVALUATED" for d in data.values()]
                     for definition in definitions]
        out += ["", f"### Metric candidates, {title}", "",
                markdown_table(["Metric", "Definition"] + names, rows)]
        if table.endswith("_ekf"):
            continue
        ablation = (data.get("as_run") or {}).get("ablation")
        out += ["", f"### Ablation under `as_run`, {title}", ""]
        if not ablation:
            out.append("NOT EVALUATED (no `as_run` full-mode run of this table)")
            continue
        out.append(markdown_table(["Profile", "Cells within x2", "Median |log10(ours/thesis)|"],
                                  [[name, f"{s['n_within_factor_2']}/{s['n_cells']}", s["median_abs_log10"]]
                                   for name, s in ablation.items()]))
    return "\n".join(out) + "\n"


def backend_markdown(results_dir) -> str:
    """Markdown of ``results/as_run/backend_difference.json`` (notebook 04 under ``as_run``): Table 4.5's NMPC
    column with the notebooks' backend and with IPOPT, and their ratio; NOT EVALUATED without the file."""
    from pathlib import Path

    from quadlib.reproduction.results import profile_results_dir, read_json

    folder = profile_results_dir(results_dir, "as_run")
    out = ["## The NMPC solver: the notebooks' backend against the thesis's IPOPT", ""]
    if not (Path(folder) / "backend_difference.json").exists():
        return "\n".join(out + ["NOT EVALUATED (notebook 04 has not run under `as_run`)"]) + "\n"
    data = read_json(folder, "backend_difference")
    ours, ipopt = data["compared"]
    rows = []
    for axis in ("x", "y", "z", "psi"):
        for metric in ("error_pct", "tr5_s"):
            a, b = data["columns"][ours][axis][metric], data["columns"][ipopt][axis][metric]
            ratio = a / b if isinstance(a, (int, float)) and isinstance(b, (int, float)) and b else None
            rows.append([axis, metric, a, b, ratio])
    out += [f"Table 4.5, NMPC column, profile `as_run`; the two closed loops differ by at most "
            f"{data['max_abs_position_difference_m']:.3g} m in position (IPOPT failures: "
            f"{data['ipopt_failures']}).", "",
            markdown_table(["Axis", "Metric", ours, ipopt, f"{ours} / {ipopt}"], rows)]
    return "\n".join(out) + "\n"


def glance_markdown(results_dir) -> str:
    """The README's "results at a glance" table: per profile the cells of Tables 4.5, 4.6, 5.3, 5.4 within a
    factor 2 of the thesis, the median factor and the claims passed (from the tables in ``results_dir`` and
    ``results_dir/as_run``, :func:`quadlib.reproduction.report.profile_report`), and the distance of the
    full-state Tables 4.5 + 5.3 with the thesis's own gains under both profiles (``profile_evidence.json``)."""
    from pathlib import Path

    from quadlib.reproduction import report
    from quadlib.reproduction.results import PROFILE_SUBFOLDER, read_json

    rows = []
    for name, p in report.profile_report(results_dir).items():
        d, claims = p["distance"], p["claims"]
        if not p["evaluated"]:
            rows.append([name, "NOT EVALUATED", "NOT EVALUATED", "NOT EVALUATED"])
            continue
        rows.append([name, f"{d['n_within_factor_2']} of {d['n_cells']}", report.factor_text(d["median_factor"]),
                     f"{sum(c.passed is True for c in claims)} of {len(claims)} "
                     f"({sum(c.passed is False for c in claims)} fail)"])
    out = [markdown_table(["Profile", "Cells within a factor 2 (Tables 4.5, 4.6, 5.3, 5.4)", "Median factor",
                           "Claims passed"], rows)]
    if (Path(results_dir) / "profile_evidence.json").exists():
        scores = read_json(results_dir, "profile_evidence")["groups"]["tables_4_5_and_5_3"]["scores"]
        out += ["", "With the thesis's own gains (Tables 4.3, 5.1) under both profiles, the 44 full-state cells of "
                    "Tables 4.5 + 5.3 (`results/profile_evidence.json`): " +
                    "; ".join(f"`{name}` {scores[name]['n_within_factor_2']} within a factor 2, median factor "
                              f"{fmt(10 ** scores[name]['median_abs_log10'], 2)}" for name in PROFILE_SUBFOLDER
                              if name in scores) + "."]
    return "\n".join(out)
