"""The closed-loop wrapper of the NMPC (the :mod:`quadlib.simulation.closed_loop` controller protocol)."""
from __future__ import annotations

from typing import Any

import numpy as np

from quadlib.control.nmpc.core import NMPC, NMPCSolution
from quadlib.vehicle.model import N_STATES


class NMPCController:
    """Closed-loop wrapper of :class:`NMPC` implementing the :mod:`quadlib.simulation.closed_loop` controller protocol.

    At time ``t`` [s] the reference horizon is ``reference.states(t + T * arange(N+1))`` (R_X(k) of
    (4.38), T = ``nmpc.settings.dt``), the NLP is solved and the first control is returned.  A reference with
    a ``neighbour_positions`` attribute (a formation follower's guidance) also hands the neighbours' predicted
    positions to an NMPC with neighbour avoidance.

    After each call, :attr:`last_info` holds ``solve_time`` [s], ``iterations``, ``success``, ``fallback``,
    ``cost`` and ``prediction`` (the (N+1, 12) matrix P_X(k) of (4.36)), so that ``Result.info`` stacks
    them over the run (``Result.info["prediction"]`` has shape (K, N+1, 12)).  :attr:`predictions` keeps
    the same matrices, :attr:`solutions` the full :class:`NMPCSolution` objects, and :attr:`counters` the
    failure / fallback counts of the run.

    A run that knows its sample times and whose reference is a function of time alone may call
    :meth:`tabulate`: the horizons are then evaluated a block of periods at a time (:class:`HorizonTable`,
    the same numbers); assigning a new ``reference`` drops the table.
    """

    def __init__(self, nmpc: NMPC, reference) -> None:
        if not isinstance(nmpc, NMPC):
            raise ValueError(f"nmpc must be an NMPC, got {type(nmpc).__name__}")
        self.nmpc = nmpc
        self.reference = reference
        self._offsets = nmpc.settings.dt * np.arange(nmpc.settings.horizon + 1)
        self.reset()

    @property
    def reference(self):
        """The reference the horizons R_X(k) are sampled from (``states(t) -> (..., 12)``)."""
        return self._reference

    @reference.setter
    def reference(self, reference) -> None:
        if not callable(getattr(reference, "states", None)):
            raise ValueError("reference must provide states(t) -> (..., 12)")
        self._reference = reference
        self._table: HorizonTable | None = None

    def tabulate(self, sample_times: np.ndarray, record: np.ndarray | None = None) -> None:
        """Evaluate the reference ahead for calls at ``sample_times`` [s] (K+1,); only for a reference that is a
        function of time alone (not a formation follower's guidance, which changes with the states).
        ``record`` (K', N+1, 12): receives the horizon R_X(k) of every call at sample k < K'."""
        self._table = HorizonTable(self._reference, sample_times, self._offsets, record=record)

    @property
    def counters(self) -> dict[str, int]:
        return dict(self.nmpc.counters)

    def reset(self) -> None:
        self.nmpc.reset()
        self.predictions: list[np.ndarray] = []
        self.solutions: list[NMPCSolution] = []
        self.last_info: dict[str, Any] = {}

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray:
        times = float(t) + self._offsets
        x_ref = self._reference.states(times) if self._table is None else self._table.states(times)
        sol = self.nmpc.solve(x, x_ref, getattr(self.reference, "neighbour_positions", None))
        self.predictions.append(sol.X)
        self.solutions.append(sol)
        self.last_info = {"solve_time": sol.solve_time, "iterations": sol.iterations, "success": sol.success,
                          "fallback": sol.fallback, "cost": sol.cost, "prediction": sol.X}
        return sol.u


class HorizonTable:
    """The horizons R_X(k) of a reference that is a function of time alone, evaluated ``block`` periods at a time.

    For the known sample times t_k (K+1,) and horizon offsets jT (N+1,), ``states(t_k + jT)`` returns rows
    evaluated by ONE call ``reference.states(t_{k..k+block-1}[:, None] + jT)`` per block -- the same sums
    t_k + jT, so the same times and the same numbers (tested), at a fraction of the per-call overhead.  Times
    off the grid are passed to the reference as they are.  Memory: one block, (block, N+1, 12) floats.
    ``record`` (K', N+1, 12), optional: row k receives the horizon returned for a call at sample k (k < K').
    """

    def __init__(self, reference, sample_times, offsets: np.ndarray, block: int = 64,
                 record: np.ndarray | None = None) -> None:
        self.reference, self.offsets, self.block = reference, np.asarray(offsets, float), int(block)
        self.sample_times = np.asarray(sample_times, float).ravel()
        self.record = record
        if record is not None and (record.ndim != 3 or record.shape[1:] != self.offsets.shape + (N_STATES,)):
            raise ValueError(f"record must have shape (K', {self.offsets.size}, {N_STATES}), got {record.shape}")
        self._first = 0                                   # sample index of the block's first row
        self._times = self._states = np.empty((0,) + self.offsets.shape)   # no block evaluated yet

    def states(self, times: np.ndarray) -> np.ndarray:
        k = int(np.searchsorted(self.sample_times, times[0] - self.offsets[0]))
        x_ref = self._lookup(k, times)
        if self.record is not None and times.shape == self.offsets.shape and k < len(self.record):
            self.record[k] = x_ref
        return x_ref

    def _lookup(self, k: int, times: np.ndarray) -> np.ndarray:
        if times.shape != self.offsets.shape or k >= self.sample_times.size:
            return self.reference.states(times)
        if not self._first <= k < self._first + len(self._times):
            self._first = k
            self._times = self.sample_times[k:k + self.block, None] + self.offsets
            self._states = np.asarray(self.reference.states(self._times), dtype=float)
        row = k - self._first
        if not np.array_equal(self._times[row], times):
            return self.reference.states(times)
        return self._states[row].copy()
