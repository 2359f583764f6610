"""Analysis of the ``robustness`` study (notebook 07): success rates per sweep level, break points and the thesis's
two claims re-judged on paired runs.

The study (:func:`quadlib.simulation.studies.catalog.get_study`) crosses the controller configurations (PD, NMPC
with the naive or the prediction-based follower reference, each with and without the EKF) with one-factor-at-a-
time sweeps.  Rows are the dicts of :func:`quadlib.simulation.studies.store.read_rows` (``.to_pylist()``).
"""
from __future__ import annotations

from collections import defaultdict
from typing import Iterable, Mapping, Sequence

import numpy as np

#: Success rate below which a configuration counts as broken at a sweep level.
SUCCESS_THRESHOLD = 0.95
#: Controller configurations in display order: (label, controller, follower reference).
CONTROLLERS = (("PD", "pd", "naive"), ("NMPC naive", "nmpc", "naive"), ("NMPC prediction", "nmpc", "prediction"))


def config_label(row: Mapping) -> str:
    """``'PD'``, ``'NMPC naive'`` or ``'NMPC prediction'``, plus ``' + EKF'`` when the EKF is on."""
    name = next(label for label, c, r in CONTROLLERS if c == row["controller"] and r == row["follower_reference"])
    return name + (" + EKF" if row["estimator"] else "")


def config_labels(rows: Iterable[Mapping]) -> list[str]:
    """The configurations present in ``rows``, in display order."""
    present = {config_label(r) for r in rows}
    order = [label + ekf for label, _, _ in CONTROLLERS for ekf in ("", " + EKF")]
    return [c for c in order if c in present]


def sweep_rows(rows: Sequence[Mapping], factor: str, sweeps: Mapping, defaults: Mapping) -> list[Mapping]:
    """The rows of ``factor``'s sweep: every OTHER sweep factor at its default."""
    others = [f for f in sweeps if f != factor]
    return [r for r in rows if all(r[f] == defaults[f] for f in others)]


def success_table(rows: Sequence[Mapping], factor: str, sweeps: Mapping, defaults: Mapping) -> dict:
    """``{configuration: {level: (successes, runs)}}`` over ``factor``'s sweep, levels sorted."""
    out: dict = defaultdict(dict)
    for r in sweep_rows(rows, factor, sweeps, defaults):
        cell = out[config_label(r)].get(r[factor], (0, 0))
        out[config_label(r)][r[factor]] = (cell[0] + bool(r["success"]), cell[1] + 1)
    return {c: dict(sorted(out[c].items())) for c in config_labels(rows) if c in out}


def break_point(levels: Mapping, threshold: float = SUCCESS_THRESHOLD):
    """The first (smallest) level whose success rate is below ``threshold``, or ``None`` (never broke)."""
    for level, (ok, n) in sorted(levels.items()):
        if n and ok / n < threshold:
            return level
    return None


def metric_by_level(rows: Sequence[Mapping], factor: str, sweeps: Mapping, defaults: Mapping,
                    metric: str = "formation_error_p95_m") -> dict:
    """``{configuration: {level: [metric of each successful run]}}`` over ``factor``'s sweep."""
    out: dict = defaultdict(lambda: defaultdict(list))
    for r in sweep_rows(rows, factor, sweeps, defaults):
        if r["success"] and r[metric] is not None:
            out[config_label(r)][r[factor]].append(float(r[metric]))
    return {c: dict(sorted(out[c].items())) for c in config_labels(rows) if c in out}


def paired_comparison(rows: Sequence[Mapping], factors: Sequence[str], better: tuple, worse: tuple,
                      ignore: Sequence[str], metric: str = "formation_error_median_m") -> dict:
    """Compare configuration ``better`` = (controller, follower reference) with ``worse`` on paired runs.

    Two runs pair when they share the seed and every factor of ``factors`` (the run kind's) except ``ignore`` (the factors that define the
    configurations, and those without effect on one of them).  Returns the number of pairs, each side's
    successes, and over the pairs where both succeeded: how often ``better`` has the smaller ``metric``, and
    the median ratio metric(better) / metric(worse).
    """
    def key(r):
        return tuple(sorted((k, v) for k, v in r.items() if k in factors and k not in ignore)) + (r["seed"],)
    side = {better: {}, worse: {}}
    for r in rows:
        c = (r["controller"], r["follower_reference"])
        if c in side:
            side[c][key(r)] = r
    pairs = [(side[better][k], side[worse][k]) for k in side[better] if k in side[worse]]
    both = [(a, b) for a, b in pairs if a["success"] and b["success"]]
    ratios = np.array([a[metric] / b[metric] for a, b in both if b[metric] > 0])
    wins = sum(a[metric] < b[metric] for a, b in both)
    return {"pairs": len(pairs), "better_successes": sum(bool(a["success"]) for a, _ in pairs),
            "worse_successes": sum(bool(b["success"]) for _, b in pairs), "both_succeeded": len(both),
            "better_wins": int(wins), "win_fraction": wins / len(both) if both else None,
            "median_ratio": float(np.median(ratios)) if ratios.size else None}


def claim_holds(comparison: Mapping) -> bool:
    """The claim 'better beats worse' holds: it wins most paired runs and succeeds at least as often."""
    return (comparison["win_fraction"] is not None and comparison["win_fraction"] > 0.5
            and comparison["better_successes"] >= comparison["worse_successes"])

