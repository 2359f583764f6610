"""Closed-loop simulation of one quadrotor (or a batch of independent ones).

The plant is integrated with RK4, at most ``PLANT_MAX_STEP`` = 10 ms per sub-step (zero-order hold on the
input over the control period).  The thesis integrates with one explicit Euler step per sample (4.47)/(4.65); we keep Euler for the
controller's and the filter's *prediction models*, where the thesis uses it, and integrate the *plant*
accurately so that the simulated truth is not itself a discretisation artefact.

The run is a fleet of one :class:`quadlib.simulation.agent.Agent`; per control period ``k`` (time ``t_k = k dt``),
the agent's step (:mod:`quadlib.simulation.agent`):

1. with an estimator: measure ``z_k = h_mes(x_k) + v_k`` and fuse it (``estimator.update``);
2. the controller sees the estimate (or the true state) and returns ``u_k``;
3. the plant moves to ``x_{k+1}`` (plus process noise when a noise model is given);
4. the estimator predicts with ``u_k`` (``estimator.predict``).

Faults (:mod:`quadlib.simulation.faults`, ``faults=``) act inside this loop: measurement faults on ``z_k`` before the
update, actuator faults between the command ``u_k`` and the plant (the estimator still predicts with the
command: it does not know about the fault).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from quadlib.core.validate import finite_array, positive, positive_int
from quadlib.simulation.agent import Agent, Controller, Fleet, Trace, check_memory
from quadlib.simulation.faults import FaultSchedule, any_fault_active
from quadlib.simulation.persistence import SavedArrays
from quadlib.vehicle.model import N_STATES, plant_substeps
from quadlib.vehicle.params import InputLimits, QuadParams

__all__ = ["Controller", "Result", "run_closed_loop"]


@dataclass
class Result(SavedArrays):
    """Everything a closed-loop run produced; saved and reloaded without re-simulating.

    Shapes (``K`` control periods, optional batch ``B``): ``t`` (K+1,), ``x`` (K+1, [B,] 12) true state,
    ``u`` (K, [B,] 4) inputs applied to the plant (with actuator faults the controller's commands are in
    ``info["u_command"]``), ``x_ref`` (K+1, 12) reference, ``x_hat``/``P_diag`` (K+1, 12)
    estimate and its variances (EKF runs), ``z`` (K+1, 6) measurements, ``info`` per-step controller data
    (e.g. NMPC solve times), ``signals`` per-step controller internals (e.g. PD errors), ``counters``
    event counts (controller, estimator and the ``fault_*`` counters of :mod:`quadlib.simulation.faults`), ``meta`` a
    JSON-able description of the run, ``fault_flags`` per fault kind of the run's schedule a boolean (K+1,)
    array, True at the samples where that fault is active.  ``save``/``load``: one ``.npz``
    (:mod:`quadlib.simulation.persistence`).
    """

    ARRAY_DICTS = {"info": "info__", "signals": "signals__", "fault_flags": "fault__"}

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    x_ref: np.ndarray
    x_hat: np.ndarray | None = None
    P_diag: np.ndarray | None = None
    z: np.ndarray | None = None
    info: dict[str, np.ndarray] = field(default_factory=dict)
    signals: dict[str, np.ndarray] = field(default_factory=dict)
    counters: dict[str, int] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    fault_flags: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def fault_active(self) -> np.ndarray:
        """Boolean (K+1,): some fault is active at t_k (all False for a fault-free run)."""
        return any_fault_active(self.fault_flags, self.t.shape)

    @property
    def x_feedback(self) -> np.ndarray:
        """The state the controller saw: the estimate if there was one, else the truth."""
        return self.x if self.x_hat is None else self.x_hat


def run_closed_loop(controller: Controller, reference, x0, t_final: float, dt: float,
                    params: QuadParams = QuadParams(), substeps: int | None = None, estimator=None, noise=None,
                    rng: np.random.Generator | None = None, record_signals: bool = False,
                    meta: dict | None = None, faults=None, limits: InputLimits = InputLimits(),
                    integrator: str = "rk4") -> Result:
    """Simulate ``controller`` on the plant from ``x0`` for ``t_final`` seconds with control period ``dt``.

    Parameters
    ----------
    controller : :class:`quadlib.simulation.agent.Controller`, ``(t, x_feedback) -> u``; may expose
        ``last_info`` (dict of per-step scalars or arrays, recorded into ``Result.info``) and ``signals``
        (recorded when ``record_signals``)
    reference : object with ``states(t)``; recorded on the sample grid
    x0 : initial true state (12,) or batch (B, 12)
    estimator : optional filter with ``x``, ``P``, ``predict(u)``, ``update(z)`` (needs ``noise``)
    noise : optional noise model with ``measure(x, rng) -> z`` and ``disturb(x, dt, rng) -> x``
    rng : the run's seeded generator (required when ``noise`` is given)
    faults : optional :class:`quadlib.simulation.faults.FaultSchedule` (or iterable of faults, all with ``agent=None``);
        measurement faults need ``estimator`` and ``noise``.  The flags go to ``Result.fault_flags``, the
        counts to ``Result.counters`` (all ``fault_*`` counters, zeros included, whenever ``faults`` is non-empty)
    limits : the actuators' range; fault values outside it (a stuck thrust of 1e6 N) are rejected
    integrator : plant integrator, ``'rk4'`` or ``'euler'`` (the thesis's (4.49)), see
        :func:`quadlib.vehicle.model.plant_step`

    A run whose recorded arrays would not fit in memory (:data:`quadlib.simulation.agent.MEMORY_FRACTION`) raises
    ``ValueError`` before anything is allocated.
    """
    t_final = positive("t_final", t_final)
    dt = positive("dt", dt)
    substeps = plant_substeps(dt, integrator) if substeps is None else positive_int("substeps", substeps)
    x = finite_array("x0", x0)
    if x.shape[-1:] != (N_STATES,) or x.ndim > 2:
        raise ValueError(f"x0 must have shape (12,) or (B, 12), got {x.shape}")
    if estimator is not None and x.ndim != 1:
        raise ValueError("an estimator can only be used with a single (unbatched) quadrotor")
    if not isinstance(limits, InputLimits):
        raise ValueError(f"limits must be an InputLimits, got {type(limits).__name__}")
    n_steps = int(round(t_final / dt))
    if n_steps < 1:
        raise ValueError(f"t_final={t_final} must be at least one control period dt={dt}")
    schedule = FaultSchedule.coerce(faults)
    schedule.check(t_final, dt, estimator=estimator is not None and noise is not None, limits=limits)
    layout = Trace.layout(n_steps, x.shape[:-1], estimator is not None, noise is not None,
                          schedule.has_actuator_faults)
    check_memory(Trace.nbytes(layout) + (n_steps + 1) * N_STATES * 8,              # + the reference
                 f"a closed loop of t_final={t_final} s at dt={dt} s ({n_steps} control periods"
                 f"{'' if x.ndim == 1 else f', {x.shape[0]} vehicles'})")
    agent = Agent(None, controller, x, Trace.allocate(layout), dt, estimator, noise, rng,
                  schedule.injector(dt, n_steps), record_signals=record_signals)

    t = dt * np.arange(n_steps + 1)
    if getattr(controller, "reference", None) is reference and hasattr(controller, "tabulate"):
        controller.tabulate(t)                            # the run's reference is a function of time
    wall0 = time.perf_counter()
    Fleet((agent,), params, dt, substeps, integrator).run(t)

    trace = agent.trace
    info = {k: np.asarray(v) for k, v in trace.info.items()}
    if trace.u_command is not None:
        info["u_command"] = trace.u_command
    run_meta = {"dt": dt, "t_final": t_final, "substeps": substeps, "n_steps": n_steps}
    if integrator != "rk4":
        run_meta["integrator"] = integrator
    if len(schedule):
        run_meta["faults"] = schedule.describe()
    run_meta.update(meta or {})
    result = Result(t=t, x=trace.x, u=trace.u, x_ref=reference.states(t), x_hat=trace.x_hat, P_diag=trace.P_diag,
                    z=trace.z, info=info, signals={k: np.asarray(v) for k, v in trace.signals.items()},
                    counters=agent.counters(faults=len(schedule) > 0), meta=run_meta,
                    fault_flags=dict(agent.injector.flags))
    # wall time is kept out of ``meta`` (which must be deterministic) and attached as an attribute
    result.wall_time_s = time.perf_counter() - wall0
    return result
