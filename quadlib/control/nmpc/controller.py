"""The closed-loop wrapper of the NMPC (the :mod:`quadlib.simulation.closed_loop` controller protocol)."""
from __future__ import annotations

from typing import Any

import numpy as np

from quadlib.control.nmpc.core import NMPC, NMPCSolution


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
    """

    def __init__(self, nmpc: NMPC, reference) -> None:
        if not isinstance(nmpc, NMPC):
            raise ValueError(f"nmpc must be an NMPC, got {type(nmpc).__name__}")
        if not callable(getattr(reference, "states", None)):
            raise ValueError("reference must provide states(t) -> (..., 12)")
        self.nmpc = nmpc
        self.reference = reference
        self._offsets = nmpc.settings.dt * np.arange(nmpc.settings.horizon + 1)
        self.reset()

    @property
    def counters(self) -> dict[str, int]:
        return dict(self.nmpc.counters)

    def reset(self) -> None:
        self.nmpc.reset()
        self.predictions: list[np.ndarray] = []
        self.solutions: list[NMPCSolution] = []
        self.last_info: dict[str, Any] = {}

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray:
        x_ref = self.reference.states(float(t) + self._offsets)
        sol = self.nmpc.solve(x, x_ref, getattr(self.reference, "neighbour_positions", None))
        self.predictions.append(sol.X)
        self.solutions.append(sol)
        self.last_info = {"solve_time": sol.solve_time, "iterations": sol.iterations, "success": sol.success,
                          "fallback": sol.fallback, "cost": sol.cost, "prediction": sol.X}
        return sol.u
