"""Run kinds: what ONE run of a study is, registered by name.

A run kind declares its factors (name, type, allowed levels or range, default, unit), the metrics its rows
carry, and a PURE run function ``run(factors, seed, keep_series) -> RunOutput``: the same factor values and
seed always give the same metrics (wall time aside), nothing is read from or written to global state, and
all randomness comes from ``seed``.  A study definition names its run kind; the engine ships the
:class:`RunKind` object to the Dask workers, so a kind registered in any importable module (or pickled by
value) runs on a cluster.

The registry is :data:`RUN_KINDS` (name -> :class:`RunKind`); add to it with :func:`register_run_kind`,
read it with :func:`get_run_kind`.  :func:`execute_run` is the task a worker executes: it times the run and
turns any exception into a failed row (``success=False`` and the error message) instead of an aborted study.
"""
from __future__ import annotations

import math
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from quadlib.core.validate import finite_scalar
from quadlib.vehicle.model import SingularityError

#: Types a factor can have, and the Arrow type of its column.
FACTOR_TYPES = {"choice": "string", "bool": "bool", "float": "float64", "int": "int64"}
#: Types a metric column can have (Arrow type names).
METRIC_TYPES = ("float64", "int64", "bool", "string")
#: ``outcome`` of a run: completed within bounds, completed but diverged, stopped at the Euler singularity
#: (3.20), or raised another exception.  ``success`` is ``outcome == 'ok'``.
OUTCOMES = ("ok", "diverged", "singularity", "error")
#: Columns every row has, before the factor columns (run identity) and after them (how the run went).
IDENTITY_COLUMNS = (("run_id", "string"), ("seed", "int64"))
STATUS_COLUMNS = (("success", "bool"), ("outcome", "string"), ("error", "string"), ("wall_time_s", "float64"))


@dataclass(frozen=True)
class FactorSpec:
    """One factor a run kind accepts.

    Attributes
    ----------
    name : column name (a Python identifier)
    type : ``'choice'`` (one of ``levels``), ``'bool'``, ``'float'`` or ``'int'`` (within ``[low, high]``)
    default : value used when a study does not vary the factor
    levels : allowed values of a ``'choice'`` factor
    low, high : allowed closed range of a ``'float'``/``'int'`` factor
    unit, doc : for the reader (and the error messages)
    """

    name: str
    type: str
    default: Any
    levels: tuple = ()
    low: float | None = None
    high: float | None = None
    unit: str = ""
    doc: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.isidentifier():
            raise ValueError(f"FactorSpec.name must be an identifier, got {self.name!r}")
        if self.type not in FACTOR_TYPES:
            raise ValueError(f"FactorSpec({self.name}).type must be one of {tuple(FACTOR_TYPES)}, got {self.type!r}")
        if self.type == "choice" and not self.levels:
            raise ValueError(f"FactorSpec({self.name}) of type 'choice' needs its allowed levels")
        if self.type in ("float", "int") and (self.low is None or self.high is None or not self.low <= self.high):
            raise ValueError(f"FactorSpec({self.name}) of type {self.type!r} needs low <= high, "
                             f"got [{self.low}, {self.high}]")
        object.__setattr__(self, "levels", tuple(self.levels))
        object.__setattr__(self, "default", self.check(self.default))

    @property
    def allowed(self) -> str:
        """The allowed values, as the error messages state them."""
        if self.type == "choice":
            return f"one of {self.levels}"
        if self.type == "bool":
            return "True or False"
        unit = f" {self.unit}" if self.unit else ""
        return f"a{'n integer' if self.type == 'int' else ' number'} in [{self.low:g}, {self.high:g}]{unit}"

    def check(self, value: Any) -> Any:
        """``value`` as this factor's Python type, or ``ValueError`` naming the factor, the value and what is
        allowed."""
        bad = ValueError(f"factor {self.name!r}: level {value!r} is not allowed; allowed: {self.allowed}")
        if self.type == "choice":
            if isinstance(value, str) and value in self.levels:
                return value
            raise bad
        if self.type == "bool":
            if isinstance(value, (bool, np.bool_)):
                return bool(value)
            raise bad
        if self.type == "int" and (isinstance(value, bool) or not isinstance(value, (int, np.integer))):
            raise bad
        try:
            v = finite_scalar(f"factor {self.name!r}", value)
        except ValueError:
            raise bad from None
        if not self.low <= v <= self.high:
            raise bad
        return int(v) if self.type == "int" else v


@dataclass(frozen=True)
class MetricSpec:
    """One metric column of a run kind's rows: ``name``, Arrow ``dtype`` (:data:`METRIC_TYPES`), ``unit``,
    ``doc``.  A failed run stores null in every metric column."""

    name: str
    dtype: str = "float64"
    unit: str = ""
    doc: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.isidentifier():
            raise ValueError(f"MetricSpec.name must be an identifier, got {self.name!r}")
        if self.dtype not in METRIC_TYPES:
            raise ValueError(f"MetricSpec({self.name}).dtype must be one of {METRIC_TYPES}, got {self.dtype!r}")


@dataclass
class RunOutput:
    """What a run function returns: its metrics (one value per :class:`MetricSpec`), whether it stayed within
    bounds (``diverged`` -> ``outcome='diverged'``, ``success=False``), and optionally its time series
    (equal-length 1-D arrays, one per column; stored only when the study keeps series)."""

    metrics: dict
    diverged: bool = False
    series: dict | None = None


@dataclass(frozen=True)
class RunKind:
    """A named kind of run: its factors, its metric columns and its pure run function.

    ``run(factors: dict, seed: int, keep_series: bool) -> RunOutput``; ``factors`` holds every factor of
    ``factors`` (the study's levels, defaults for the rest).  ``canonical(factors) -> dict`` (optional) maps a
    point onto the one that runs the same simulation (a factor that has no effect at the other factors' levels
    is set to the value that describes the run truthfully), so the design runs it once.  ``series`` names the
    float columns of the optional time series (stored beside ``run_id``).  Bump ``version`` when
    a change of the code changes the rows: stores written by the old version are then refused, not mixed.
    """

    name: str
    version: str
    run: Callable[[Mapping[str, Any], int, bool], RunOutput]
    factors: tuple
    metrics: tuple
    canonical: Callable[[dict], dict] | None = None
    series: tuple = ()
    doc: str = ""
    _by_name: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"RunKind.name must be a non-empty string, got {self.name!r}")
        object.__setattr__(self, "factors", tuple(self.factors))
        object.__setattr__(self, "metrics", tuple(self.metrics))
        object.__setattr__(self, "series", tuple(self.series))
        names = [f.name for f in self.factors] + [m.name for m in self.metrics]
        reserved = {c for c, _ in IDENTITY_COLUMNS + STATUS_COLUMNS}
        clash = sorted({n for n in names if names.count(n) > 1} | (set(names) & reserved))
        if clash:
            raise ValueError(f"RunKind({self.name}): column names used twice or reserved: {clash}")
        self._by_name.update({f.name: f for f in self.factors})

    def factor(self, name: str) -> FactorSpec:
        """The factor called ``name``, or ``ValueError`` listing this kind's factors."""
        try:
            return self._by_name[name]
        except KeyError:
            raise ValueError(f"unknown factor {name!r} for run kind {self.name!r}; its factors are "
                             f"{[f.name for f in self.factors]}") from None

    def columns(self) -> list[tuple[str, str]]:
        """(name, Arrow type) of every row column, in order: identity, factors, status, metrics."""
        return (list(IDENTITY_COLUMNS) + [(f.name, FACTOR_TYPES[f.type]) for f in self.factors]
                + list(STATUS_COLUMNS) + [(m.name, m.dtype) for m in self.metrics])

    def describe(self) -> dict:
        """JSON-able description (part of a study definition's hash)."""
        return {"name": self.name, "version": self.version,
                "factors": [{"name": f.name, "type": f.type, "default": f.default, "levels": list(f.levels),
                             "low": f.low, "high": f.high, "unit": f.unit} for f in self.factors],
                "metrics": [{"name": m.name, "dtype": m.dtype, "unit": m.unit} for m in self.metrics],
                "series": list(self.series)}


#: The registry of run kinds, by name.  The built-in kinds register themselves when
#: :mod:`quadlib.simulation.studies` is imported.
RUN_KINDS: dict[str, RunKind] = {}


def register_run_kind(kind: RunKind, replace: bool = False) -> RunKind:
    """Add ``kind`` to :data:`RUN_KINDS`; a second kind of the same name is refused unless ``replace``."""
    if not isinstance(kind, RunKind):
        raise ValueError(f"register_run_kind needs a RunKind, got {type(kind).__name__}")
    if kind.name in RUN_KINDS and not replace and RUN_KINDS[kind.name] is not kind:
        raise ValueError(f"a run kind named {kind.name!r} is already registered")
    RUN_KINDS[kind.name] = kind
    return kind


def get_run_kind(name: str) -> RunKind:
    """The registered run kind ``name``, or ``ValueError`` listing the registered ones."""
    try:
        return RUN_KINDS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown run kind {name!r}; registered run kinds: {sorted(RUN_KINDS)}") from None


@dataclass
class RunRecord:
    """One executed run: its row (column -> value, :meth:`RunKind.columns`) and its time series or ``None``."""

    row: dict
    series: dict | None = None


def execute_run(kind: RunKind, run_id: str, factors: dict, seed: int, keep_series: bool) -> RunRecord:
    """Run one point of a study and return its row; never raises for a failing run.

    The row holds the identity (run id, seed), the factor values, ``success``/``outcome``/``error``, the wall
    time of the whole run function [s] (set-up included) and the metrics (null when the run raised).
    """
    row: dict = {"run_id": run_id, "seed": int(seed), **factors}
    row.update({m.name: None for m in kind.metrics})
    series = None
    start = time.perf_counter()
    try:
        out = kind.run(dict(factors), int(seed), bool(keep_series))
        missing = [m.name for m in kind.metrics if m.name not in out.metrics]
        extra = sorted(set(out.metrics) - {m.name for m in kind.metrics})
        if missing or extra:
            raise ValueError(f"run kind {kind.name!r} returned metrics missing {missing}, undeclared {extra}")
        if keep_series:
            if out.series is None or set(out.series) != set(kind.series):
                got = None if out.series is None else sorted(out.series)
                raise ValueError(f"run kind {kind.name!r} returned series {got}, declared {list(kind.series)}")
            shapes = {np.shape(v) for v in out.series.values()}
            if len(shapes) != 1 or len(next(iter(shapes))) != 1:
                raise ValueError(f"run kind {kind.name!r} returned series of shapes {sorted(shapes)}: they must be "
                                 f"1-D arrays of one length")
        row.update({m.name: _metric_value(m, out.metrics[m.name]) for m in kind.metrics})
        row.update(success=not out.diverged, outcome="diverged" if out.diverged else "ok", error=None)
        series = out.series if keep_series else None
    except SingularityError as exc:
        row.update(success=False, outcome="singularity", error=f"SingularityError: {exc}")
    except Exception as exc:  # noqa: BLE001 - a failing run is a row of the study, never its end
        last = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
        where = f" ({last.filename.rsplit('/', 1)[-1]}:{last.lineno})" if last else ""
        row.update(success=False, outcome="error", error=f"{type(exc).__name__}: {exc}{where}")
    row["wall_time_s"] = time.perf_counter() - start
    return RunRecord(row=row, series=series)


def _metric_value(spec: MetricSpec, value: Any) -> Any:
    """A metric as its column's Python type (NaN floats become null)."""
    if value is None:
        return None
    if spec.dtype == "float64":
        v = float(value)
        return None if math.isnan(v) else v
    if spec.dtype == "int64":
        return int(value)
    if spec.dtype == "bool":
        return bool(value)
    return str(value)
