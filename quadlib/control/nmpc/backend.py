"""The solver-backend interface of the NMPC and the registry of backends by name.

A backend solves the one multiple-shooting NLP of :mod:`quadlib.control.nmpc.ocp`.  It is built once per
:class:`~quadlib.control.nmpc.core.NMPC` from the OCP and the settings, and per control period receives the
parameter vector p = [X(k), R_X(k)] and the warm start (the previous iterate shifted by one stage, or
``None``), and returns a :class:`BackendResult`: the iterate, its multipliers, status and iterations.  It
never builds an ``NMPCSolution`` and never applies a fallback: that is the core's job.

Adding a backend = one module in :mod:`quadlib.control.nmpc.backends` with a :class:`Backend` subclass
decorated by :func:`register` (and imported by that package's ``__init__``).  The registry is the only
place where backend names are looked up.
"""
from __future__ import annotations

import copy
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

if TYPE_CHECKING:
    from quadlib.control.nmpc.ocp import OCP
    from quadlib.control.nmpc.settings import NMPCSettings


@dataclass
class Iterate:
    """A primal-dual point of the NLP: what the warm start carries from one control period to the next.

    Attributes
    ----------
    w : decision vector (stage-wise, see :class:`~quadlib.control.nmpc.ocp.NLPLayout`)
    lam_x : multipliers of the simple bounds on w (CasADi sign: < 0 on a lower, > 0 on an upper bound)
    lam_g : multipliers of the constraints g (CasADi sign); the dynamics rows hold minus the costates
    active : (N, 4) active input bounds (-1 lower, +1 upper, 0 free), for backends that track an active
        set (``None`` otherwise)
    """

    w: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    active: np.ndarray | None = None


class _ShiftedWhenRead:
    """Attribute of :class:`ShiftedIterate`: the source iterate's attribute of the same name shifted by the index
    map ``index`` (an attribute name) when first read, then kept; assignable."""

    def __init__(self, index: str) -> None:
        self.index = index

    def __set_name__(self, owner, name: str) -> None:
        self.name, self.slot = name, "_" + name

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        value = obj.__dict__.get(self.slot)
        if value is None:
            value = obj.__dict__[self.slot] = take_values(getattr(obj._source, self.name), getattr(obj, self.index))
        return value

    def __set__(self, obj, value) -> None:
        obj.__dict__[self.slot] = value


class ShiftedIterate(Iterate):
    """An iterate shifted by one stage, the warm start of the next control period
    (:meth:`~quadlib.control.nmpc.ocp.OCP.shift`, (4.57)-(4.59)): ``w`` and ``active`` are shifted now, the
    multipliers ``lam_x`` and ``lam_g`` when they are first read -- a Gauss-Newton real-time iteration whose QP
    the Riccati kernel solves never reads them (shifting them was a third of the warm start's cost).  The same
    numbers either way.  ``*_index``: the shifts' index maps of w, g and the stages."""

    lam_x = _ShiftedWhenRead("_w_index")
    lam_g = _ShiftedWhenRead("_g_index")

    def __init__(self, source: Iterate, w_index: np.ndarray, g_index: np.ndarray, stage_index: np.ndarray) -> None:
        if isinstance(source, ShiftedIterate):
            source.resolve()                       # a chain of at most one link, however many shifts in a row
        self.w = take_values(source.w, w_index)
        self.active = None if source.active is None else source.active.take(stage_index, axis=0)
        self._source, self._w_index, self._g_index = source, w_index, g_index

    def resolve(self) -> None:
        """Shift the multipliers now and let go of the source iterate."""
        self.lam_x, self.lam_g, self._source = self.lam_x, self.lam_g, None


def take_values(values: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``values[index]`` of a float vector (the one-stage shifts of :class:`ShiftedIterate` and
    :class:`~quadlib.control.nmpc.ocp.OCP`)."""
    return np.asarray(values, dtype=float).take(index)


@dataclass
class BackendResult:
    """What a backend returns for one control period.

    ``success`` is the backend's own verdict (converged / QP solved); the core also rejects non-finite
    numbers.  ``iterate`` may be ``None`` when the solver produced nothing usable.  ``iterations`` are NLP
    iterations (RTI/SQP: SQP steps, plus those of a backup solver), ``qp_iterations`` QP solves (RTI/SQP
    only), ``detail`` an exception message or what went wrong (empty for a normal solve).  ``cost`` (J_N of
    (4.42)) and ``max_tilt`` (largest |phi|, |theta| of X_1..X_N [rad]) of the iterate's ``w``, when the backend
    computed them already (the Riccati kernel of the RTI/SQP backends); ``None``: the core computes them.
    ``finite``: the backend has checked that every number of the iterate is finite (``False``: the core checks).
    """

    success: bool
    status: str
    iterations: int
    iterate: Iterate | None
    qp_iterations: int | None = None
    detail: str = ""
    cost: float | None = None
    max_tilt: float | None = None
    finite: bool = False


class Backend(ABC):
    """A solver of the NMPC's NLP (see the module docstring).

    Subclasses set :attr:`name` (the ``NMPCSettings.backend`` value) and implement :meth:`solve`; they
    may override :meth:`available` (a CasADi plugin may be missing) and :meth:`check_settings` (settings
    only this backend uses, checked when the settings are made).  :attr:`stats` is a dict of counts of the
    run (reset by :meth:`reset`), :meth:`describe` what ran (for the benchmark).
    """

    name: ClassVar[str]

    def __init__(self, ocp: OCP, settings: NMPCSettings) -> None:
        self.ocp, self.settings = ocp, settings
        self.stats: dict[str, int] = {}

    @classmethod
    def available(cls) -> bool:
        """Whether the installed CasADi provides what this backend needs."""
        return True

    @classmethod
    def check_settings(cls, settings: NMPCSettings) -> None:
        """Raise ``ValueError`` (naming the field) for settings this backend cannot honour."""

    @abstractmethod
    def solve(self, p: np.ndarray, x0: np.ndarray, warm: Iterate | None) -> BackendResult:
        """Solve the NLP for parameters ``p`` from ``warm`` (shifted previous iterate) or the cold guess."""

    def fork(self) -> Backend:
        """A backend for one more NMPC of the same build (``NMPC(..., share=True)``): it shares this one's
        built solvers and functions and has its own statistics, zeroed.  Backends that keep statistics in
        a part of their own override it (see :class:`~quadlib.control.nmpc.sqp_solver.SQPBackend`)."""
        twin = copy.copy(self)
        twin.stats = dict.fromkeys(self.stats, 0)
        return twin

    def reset(self) -> None:
        """Zero the statistics (the core forgets the warm start itself)."""
        for key in self.stats:
            self.stats[key] = 0

    def describe(self) -> dict:
        """What ran (solver, compiled kernels) and the run's statistics, plain JSON-able."""
        return {"stats": dict(self.stats)}


def status_string(stats: dict) -> str:
    """The solver's own return status from its statistics."""
    status = stats.get("return_status", stats.get("unified_return_status", "unknown"))
    if not isinstance(status, str):
        status = f"{status} ({stats.get('unified_return_status', '?')})"
    return status


_REGISTRY: dict[str, type[Backend]] = {}


def register(cls: type[Backend]) -> type[Backend]:
    """Class decorator: make ``cls`` available as ``NMPCSettings(backend=cls.name)``."""
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not name:
        raise ValueError(f"backend class {cls.__name__} must define a non-empty str `name`")
    if name in _REGISTRY and _REGISTRY[name] is not cls:
        raise ValueError(f"a backend named {name!r} is already registered ({_REGISTRY[name].__name__})")
    _REGISTRY[name] = cls
    return cls


def _load_builtin() -> None:
    import quadlib.control.nmpc.backends  # noqa: F401  (registers the built-in backends)


def names() -> tuple[str, ...]:
    """Names of every registered backend, in registration order."""
    _load_builtin()
    return tuple(_REGISTRY)


def available_backends() -> tuple[str, ...]:
    """Registered backends usable with the installed CasADi."""
    return tuple(n for n in names() if _REGISTRY[n].available())


def backend_class(name: str) -> type[Backend]:
    """The backend class registered as ``name``; ``ValueError`` listing the registered ones otherwise."""
    known = names()
    if not isinstance(name, str) or name not in _REGISTRY:
        raise ValueError(f"unknown NMPC backend {name!r}; registered backends: {list(known)}")
    return _REGISTRY[name]
