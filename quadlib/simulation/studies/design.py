"""A study's design: factors (a full grid of levels, or a seeded random sample of N points) times seeds.

:class:`StudyDefinition` names a run kind (:mod:`quadlib.simulation.studies.kinds`), gives levels
(:class:`Levels`) or ranges (:class:`Range`, random sample only) for some of its factors, and the seeds each
point is run with.  Factors the study does not mention keep the run kind's default.  Everything is checked
against the run kind's factor declarations when the definition is made: an unknown factor, a level outside
what the factor allows, a range in a grid, no levels, no seeds or no samples are ``ValueError`` naming what
is wrong.

:meth:`StudyDefinition.runs` expands the design into :class:`RunPoint` s, each identified by a
``run_id`` that hashes its factor values and seed (so a resumed study recognises stored rows), and
:attr:`StudyDefinition.definition_hash` identifies the whole definition (a store written by another
definition is refused).
"""
from __future__ import annotations

import hashlib
import itertools
import json
import logging
import re
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from quadlib.core.validate import finite_scalar, positive_int
from quadlib.simulation.studies.kinds import RunKind, get_run_kind

log = logging.getLogger(__name__)

#: How the factor levels are combined.
DESIGNS = ("grid", "sample")


@dataclass(frozen=True)
class Levels:
    """Explicit levels of a factor: every one appears in a grid; a random sample draws among them uniformly."""

    values: tuple

    def __post_init__(self) -> None:
        if isinstance(self.values, (str, bytes)) or not hasattr(self.values, "__iter__"):
            raise ValueError(f"Levels.values must be a sequence of levels, got {self.values!r}")
        object.__setattr__(self, "values", tuple(self.values))


@dataclass(frozen=True)
class Range:
    """A closed range ``[low, high]`` of a float or int factor, sampled uniformly (random-sample designs only)."""

    low: float
    high: float

    def __post_init__(self) -> None:
        low, high = finite_scalar("Range.low", self.low), finite_scalar("Range.high", self.high)
        if not low < high:
            raise ValueError(f"Range needs low < high, got [{self.low}, {self.high}]")


@dataclass(frozen=True)
class RunPoint:
    """One run of a study: its id, its seed and the values of every factor of its run kind."""

    run_id: str
    seed: int
    factors: dict


def _digest(obj: Any, n: int) -> str:
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:n]


def _checked_levels(factor, name: str, spec) -> Levels:
    """``spec`` as :class:`Levels` checked against ``factor`` (non-empty, allowed, distinct)."""
    spec = spec if isinstance(spec, Levels) else Levels(spec)
    if not spec.values:
        raise ValueError(f"empty design: factor {name!r} has no levels")
    values = tuple(factor.check(v) for v in spec.values)
    if len(set(values)) != len(values):
        raise ValueError(f"factor {name!r}: levels repeat, got {spec.values!r}")
    return Levels(values)


def run_id_of(kind: RunKind, factors: Mapping[str, Any], seed: int) -> str:
    """Identity of a run: hash of the run kind, its version, every factor value and the seed."""
    return _digest({"kind": kind.name, "version": kind.version, "seed": int(seed),
                    "factors": {f.name: factors[f.name] for f in kind.factors}}, 20)


@dataclass(frozen=True)
class StudyDefinition:
    """A named study: a run kind, a design over some of its factors, and seeds.

    Attributes
    ----------
    name : label (stored with the rows)
    run_kind : name of a registered run kind (:data:`quadlib.simulation.studies.kinds.RUN_KINDS`)
    factors : factor name -> :class:`Levels`, :class:`Range` or a plain sequence of levels; the order is the
        grid's iteration order and the random sample's draw order
    seeds : seeds each design point is run with (non-negative, distinct)
    design : ``'grid'`` (every combination of levels) or ``'sample'`` (``n_samples`` points drawn with
        ``numpy.random.default_rng(sample_seed)``: uniform within a range, uniform among levels)
    n_samples, sample_seed : size and seed of a random sample
    keep_series : store each run's time series too
    description : for the reader
    sweeps : optional one-factor-at-a-time sweeps (grid designs only): factor name -> levels.  Every grid point
        is run at each level of each sweep factor with the other sweep factors at their defaults (a union of
        sweeps, not their product); a sweep factor may not also be a grid factor
    """

    name: str
    run_kind: str
    factors: Mapping[str, Any]
    seeds: tuple = (0,)
    design: str = "grid"
    n_samples: int | None = None
    sample_seed: int = 0
    keep_series: bool = False
    description: str = ""
    sweeps: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", self.name):
            raise ValueError(f"StudyDefinition.name must be a non-empty name of letters, digits, '_', '.', '-' "
                             f"(it names the store's folder), got {self.name!r}")
        kind = get_run_kind(self.run_kind)
        if self.design not in DESIGNS:
            raise ValueError(f"StudyDefinition.design must be one of {DESIGNS}, got {self.design!r}")
        if not isinstance(self.factors, Mapping):
            raise ValueError(f"StudyDefinition.factors must map factor names to levels, got {self.factors!r}")
        factors = {}
        for name, spec in self.factors.items():
            factor = kind.factor(name)
            if isinstance(spec, Range):
                if self.design == "grid":
                    raise ValueError(f"factor {name!r}: a Range needs design='sample' (a grid needs Levels)")
                if factor.type not in ("float", "int"):
                    raise ValueError(f"factor {name!r} is of type {factor.type!r}: a Range needs a float or int "
                                     f"factor; give Levels")
                spec = Range(factor.check(spec.low), factor.check(spec.high))
            else:
                if isinstance(spec, (str, bytes)) or not (isinstance(spec, Levels) or hasattr(spec, "__iter__")):
                    raise ValueError(f"factor {name!r}: give its levels as a sequence (e.g. ({spec!r},)) or a Range, "
                                     f"got {spec!r}")
                spec = _checked_levels(factor, name, spec)
            factors[name] = spec
        object.__setattr__(self, "factors", factors)
        if self.sweeps is not None:
            if self.design != "grid":
                raise ValueError("StudyDefinition.sweeps need design='grid'")
            if not isinstance(self.sweeps, Mapping) or not self.sweeps:
                raise ValueError(f"StudyDefinition.sweeps must map factor names to levels, got {self.sweeps!r}")
            sweeps = {}
            for name, spec in self.sweeps.items():
                factor = kind.factor(name)
                if name in factors:
                    raise ValueError(f"factor {name!r} is both a grid factor and a sweep")
                if isinstance(spec, (str, bytes, Range)) or not (isinstance(spec, Levels) or hasattr(spec, "__iter__")):
                    raise ValueError(f"sweep {name!r}: give its levels as a sequence, got {spec!r}")
                sweeps[name] = _checked_levels(factor, name, spec)
            object.__setattr__(self, "sweeps", sweeps)
        if isinstance(self.seeds, (str, bytes)) or not hasattr(self.seeds, "__iter__"):
            raise ValueError(f"StudyDefinition.seeds must be a sequence of seeds, got {self.seeds!r}")
        seeds = tuple(positive_int("StudyDefinition.seeds[]", s, minimum=0) for s in self.seeds)
        if not seeds:
            raise ValueError("empty design: StudyDefinition.seeds holds no seed")
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"StudyDefinition.seeds repeat, got {self.seeds!r}")
        object.__setattr__(self, "seeds", seeds)
        if self.design == "sample":
            if self.n_samples is None:
                raise ValueError("StudyDefinition.n_samples is required for design='sample'")
            positive_int("StudyDefinition.n_samples (empty design)", self.n_samples)
            positive_int("StudyDefinition.sample_seed", self.sample_seed, minimum=0)
        elif self.n_samples is not None:
            raise ValueError(f"StudyDefinition.n_samples={self.n_samples!r} is only for design='sample'")
        if not isinstance(self.keep_series, (bool, np.bool_)):
            raise ValueError(f"StudyDefinition.keep_series must be a bool, got {self.keep_series!r}")
        if self.keep_series and not kind.series:
            raise ValueError(f"StudyDefinition.keep_series=True but run kind {kind.name!r} declares no time series")

    @property
    def kind(self) -> RunKind:
        return get_run_kind(self.run_kind)

    def describe(self) -> dict:
        """JSON-able description: everything that decides the rows (the run kind's factors and defaults
        included)."""
        def spec(s):
            return {"range": [s.low, s.high]} if isinstance(s, Range) else {"levels": list(s.values)}
        out = {"name": self.name, "run_kind": self.kind.describe(), "design": self.design,
               "factors": [[name, spec(s)] for name, s in self.factors.items()], "seeds": list(self.seeds),
               "n_samples": self.n_samples, "sample_seed": self.sample_seed if self.design == "sample" else None,
               "keep_series": bool(self.keep_series)}
        if self.sweeps is not None:                     # definitions without sweeps keep their hash
            out["sweeps"] = [[name, spec(s)] for name, s in self.sweeps.items()]
        return out

    @property
    def definition_hash(self) -> str:
        """Hash of :meth:`describe` (a store holds the rows of exactly one definition)."""
        return _digest(self.describe(), 16)

    def _points(self) -> list[dict]:
        """The design points (values of the varied factors), before seeds and canonicalisation."""
        names = list(self.factors)
        if self.design == "grid":
            grid = [dict(zip(names, combo)) for combo in itertools.product(*(self.factors[n].values for n in names))]
            if self.sweeps is None:
                return grid
            return [{**point, name: value} for point in grid for name, levels in self.sweeps.items()
                    for value in levels.values]
        kind, rng = self.kind, np.random.default_rng(self.sample_seed)
        points = []
        for _ in range(self.n_samples):
            point = {}
            for n in names:
                s, factor = self.factors[n], kind.factor(n)
                if isinstance(s, Levels):
                    point[n] = s.values[int(rng.integers(len(s.values)))]
                elif factor.type == "int":
                    point[n] = int(rng.integers(int(s.low), int(s.high) + 1))
                else:
                    point[n] = float(rng.uniform(s.low, s.high))
            points.append(point)
        return points

    def runs(self) -> list[RunPoint]:
        """Every run of the study (design points x seeds), each point completed with the run kind's defaults
        and mapped to its canonical form; points that run the same simulation appear once."""
        kind = self.kind
        defaults = {f.name: f.default for f in kind.factors}
        points = self._points()
        out, seen = [], set()
        for point in points:
            factors = {**defaults, **point}
            if kind.canonical is not None:
                canonical = kind.canonical(dict(factors))
                factors = {f.name: f.check(canonical[f.name]) for f in kind.factors}
            for seed in self.seeds:
                run_id = run_id_of(kind, factors, seed)
                if run_id not in seen:
                    seen.add(run_id)
                    out.append(RunPoint(run_id, seed, dict(factors)))
        if len(out) < len(points) * len(self.seeds):
            log.info("study %s: %d of the %d design runs are distinct simulations (the others repeat a point "
                     "or differ only in a factor without effect there)", self.name, len(out),
                     len(points) * len(self.seeds))
        return out
