"""One agent of a closed loop and its control period, sense -> act -> plant -> predict, shared by both engines.

:func:`quadlib.simulation.closed_loop.run_closed_loop` steps a :class:`Fleet` of one :class:`Agent` (one
quadrotor, or a batch of independent ones); :func:`quadlib.simulation.formation.run_formation` a fleet of n.

The one controller call signature (:class:`Controller`): ``u = controller(t, x_feedback)`` and ``reset()``;
optional attributes ``last_info`` (per-step values, recorded into ``info``), ``signals`` (recorded on request)
and ``counters`` (event counts, reported at the end).  The cascade PD, :class:`quadlib.control.nmpc.NMPCController`
and the formation's followers (:mod:`quadlib.simulation.formation.followers`) all implement it.  A controller
whose reference depends on other agents (a follower) reads it from a *guidance* object, which its agent
refreshes (``guidance.update(k, t, x_feedback)``) just before the controller acts.

Per control period ``k`` (time ``t_k = k dt``), :meth:`Fleet.step`:

1. sense (every agent): with a noise model, measure ``z_k = h_mes(x_k) + v_k``, apply the measurement faults
   and let the estimator fuse it (``estimator.update``); the feedback state is the estimate (with an estimator)
   or the true state;
2. act: first the agents without guidance (a formation's leader), then the guided ones (its followers) in
   order: refresh the guidance, ``u_k = controller(t_k, feedback)``, apply the input faults between the command
   and the plant.  With batching on, the followers' guidances are refreshed together in one call
   (``update_all`` of their guidance class) before they act;
3. plant: every agent's plant moves to ``x_{k+1}`` (RK4 sub-steps, zero-order hold; the agents are identical,
   so one batched call), under its wind force of the period if the run has wind
   (:mod:`quadlib.simulation.disturbance`; the force enters (3.10) as F / m of the PLANT's mass);
4. predict (every agent): process noise, then the estimator predicts with the COMMAND ``u_k`` (it does not
   know about actuator faults).

With one EKF per agent of one tuning (a formation with estimators) the fleet batches the filters: one call fuses
all measurements (step 1), and one call predicts for all (step 4).  An agent's measurement depends on its own
state and generator only, and a guidance on the feedback states of the period, so batching gives the numbers of
stepping every agent and every guidance on its own (tested; :func:`unbatched` turns batching off).

Random numbers: each agent draws its measurement and process noise from its own generator only; its wind gusts
(and random faults) from child streams spawned from it, so the noise draws do not depend on them.
"""
from __future__ import annotations

import contextlib
import contextvars
import os
from dataclasses import dataclass, field
from typing import Callable, Iterator, Protocol, Sequence

import numpy as np

from quadlib.simulation.faults import FaultInjector
from quadlib.vehicle.model import MEASURED_STATES, N_INPUTS, N_STATES, plant_step
from quadlib.vehicle.params import QuadParams

#: Largest share of the machine's memory (physical, or the container's limit if lower) that the arrays a run
#: records may take; a longer run is refused before anything is allocated.
MEMORY_FRACTION = 0.5
_BYTES_PER_VALUE = 8   # float64


class Controller(Protocol):
    """The one controller call signature of both engines (module docstring)."""

    def reset(self) -> None: ...
    def __call__(self, t: float, x: np.ndarray) -> np.ndarray: ...


class Guidance(Protocol):
    """A reference that depends on the run's state, refreshed by its agent before the controller acts."""

    def update(self, k: int, t: float, x_feedback: np.ndarray) -> None: ...


# --- memory -----------------------------------------------------------------------------------------------

def memory_limit_bytes() -> int | None:
    """:data:`MEMORY_FRACTION` of the physical memory (or of the cgroup limit if lower); ``None`` if unknown."""
    total = None
    try:
        total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        pass
    try:
        with open("/sys/fs/cgroup/memory.max") as fh:
            text = fh.read().strip()
        if text.isdigit():
            total = int(text) if total is None else min(total, int(text))
    except OSError:
        pass
    return None if not total else int(MEMORY_FRACTION * total)


def check_memory(nbytes: int, run: str) -> None:
    """Raise ``ValueError`` if a run described by ``run`` would record ``nbytes`` bytes, above the limit."""
    limit = memory_limit_bytes()
    if limit is not None and nbytes > limit:
        raise ValueError(f"{run} would record {nbytes / 2**30:.3g} GiB of arrays, more than "
                         f"{MEMORY_FRACTION:.0%} of this machine's memory ({limit / 2**30:.3g} GiB allowed): "
                         f"shorten t_final, lengthen dt or record less")


# --- what an agent records --------------------------------------------------------------------------------

@dataclass
class Trace:
    """What one agent records over ``K`` control periods (preallocated; may be views into a fleet's arrays).

    ``x`` (K+1, [B,] 12) true states, ``u`` (K, [B,] 4) inputs the plant received, ``x_hat`` / ``P_diag``
    (K+1, 12) estimate and variances (with an estimator), ``z`` (K+1, 6) measurements (with a noise model;
    NaN = missing), ``u_command`` (K, [B,] 4) the controller's commands (runs with actuator faults);
    ``info`` / ``signals``: per key, the list of the controller's per-step ``last_info`` / ``signals`` values.
    """

    x: np.ndarray
    u: np.ndarray
    x_hat: np.ndarray | None = None
    P_diag: np.ndarray | None = None
    z: np.ndarray | None = None
    u_command: np.ndarray | None = None
    info: dict[str, list] = field(default_factory=dict)
    signals: dict[str, list] = field(default_factory=dict)

    @staticmethod
    def layout(n_steps: int, batch: tuple = (), estimator: bool = False, noise: bool = False,
               commands: bool = False) -> dict[str, tuple[tuple, float | None]]:
        """Per recorded array: (shape, fill value or ``None`` for uninitialised), ``batch`` = () or (B,)."""
        out = {"x": ((n_steps + 1,) + batch + (N_STATES,), None), "u": ((n_steps,) + batch + (N_INPUTS,), None)}
        if estimator:
            out["x_hat"] = ((n_steps + 1, N_STATES), None)
            out["P_diag"] = ((n_steps + 1, N_STATES), None)
        if noise:
            out["z"] = ((n_steps + 1, len(MEASURED_STATES)), np.nan)
        if commands:
            out["u_command"] = ((n_steps,) + batch + (N_INPUTS,), None)
        return out

    @staticmethod
    def nbytes(layout: dict) -> int:
        """Bytes of the arrays of a :meth:`layout`."""
        return sum(int(np.prod(shape)) * _BYTES_PER_VALUE for shape, _ in layout.values())

    @staticmethod
    def arrays(layout: dict, n_agents: int | None = None) -> dict[str, np.ndarray]:
        """The arrays of a :meth:`layout`; with ``n_agents``, one more axis after time (one slice per agent)."""
        out = {}
        for name, (shape, fill) in layout.items():
            if n_agents is not None:
                shape = shape[:1] + (n_agents,) + shape[1:]
            out[name] = np.empty(shape) if fill is None else np.full(shape, fill)
        return out

    @classmethod
    def allocate(cls, layout: dict) -> "Trace":
        return cls(**cls.arrays(layout))


# --- the agent and its step -------------------------------------------------------------------------------

class Agent:
    """One vehicle (or a batch of identical, independent ones) inside a closed loop.

    Parameters
    ----------
    name : label (``None`` for a single-vehicle run);  controller : :class:`Controller`
    x0 : initial true state (12,) or batch (B, 12);  trace : where the run is recorded (:class:`Trace`)
    dt : control period [s] (the process noise's interval)
    estimator : optional filter with ``x``, ``P``, ``update(z)``, ``predict(u)``, ``counters`` (needs ``noise``)
    noise : optional noise model with ``measure(x, rng) -> z`` and ``disturb(x, dt, rng) -> x``
    rng : this agent's seeded ``numpy.random.Generator`` (required with ``noise``)
    injector : this agent's :class:`quadlib.simulation.faults.FaultInjector` (default: no faults)
    guidance : optional :class:`Guidance` refreshed before the controller acts
    record_signals : record ``controller.signals`` every step
    wind : optional :class:`quadlib.simulation.disturbance.WindProcess` (its force [N] acts on the plant)

    After :meth:`sense`, :attr:`feedback` is the state the controller sees at this sample.
    """

    def __init__(self, name: str | None, controller: Controller, x0: np.ndarray, trace: Trace, dt: float,
                 estimator=None, noise=None, rng: np.random.Generator | None = None,
                 injector: FaultInjector | None = None, guidance: Guidance | None = None,
                 record_signals: bool = False, wind=None) -> None:
        if noise is not None and rng is None:
            raise ValueError("rng must be a numpy.random.Generator when a noise model is given")
        self.name, self.controller, self.trace, self.dt = name, controller, trace, dt
        self.estimator, self.noise, self.rng, self.guidance = estimator, noise, rng, guidance
        self.injector = injector if injector is not None else FaultInjector((), dt, trace.u.shape[0])
        self.record_signals = record_signals
        self.wind = wind
        self.state = np.array(x0, dtype=float)
        self.trace.x[0] = self.state
        self.feedback = self.state
        self.command = None

    def measure(self, k: int) -> np.ndarray | None:
        """The measurement of step 1 at sample ``k`` (with faults), recorded; ``None`` without a noise model."""
        if self.noise is None:
            return None
        z = self.injector.measure(k, self.noise.measure(self.state, self.rng))
        self.trace.z[k] = z
        return z

    def sense(self, k: int, fused: bool = False) -> np.ndarray:
        """Step 1 at sample ``k``: measure (with faults), fuse, record; returns the feedback state.

        ``fused``: the fleet has already measured and fused (its batched filters, :class:`Fleet`)."""
        tr, est = self.trace, self.estimator
        if not fused:
            z = self.measure(k)
            if z is not None and est is not None:
                est.update(z)
        if est is not None:
            tr.x_hat[k], tr.P_diag[k] = est.x, np.diag(est.P)
            self.feedback = est.x.copy()
        else:
            self.feedback = self.state
        return self.feedback

    def act(self, k: int, t: float, guided: bool = False) -> np.ndarray:
        """Step 2 at control step ``k``, time ``t`` [s], after :meth:`sense`: guidance, control, input faults,
        record.  Returns the input the plant receives.  ``guided``: the fleet has refreshed the guidance already
        (its batched guidance update)."""
        tr, controller = self.trace, self.controller
        x_fb = self.feedback
        if self.guidance is not None and not guided:
            self.guidance.update(k, t, x_fb)
        u = controller(t, x_fb)
        self.command = u
        tr.u[k] = self.injector.actuate(k, u)
        if tr.u_command is not None:
            tr.u_command[k] = u
        for key, val in getattr(controller, "last_info", {}).items():
            tr.info.setdefault(key, []).append(val)
        if self.record_signals:
            for key, val in controller.signals.items():
                tr.signals.setdefault(key, []).append(val)
        return tr.u[k]

    def settle(self, k: int, x_next: np.ndarray, predict: bool = True) -> None:
        """Step 4 after the plant moved to ``x_next``: process noise, record, the estimator predicts (unless
        ``predict`` is false: the fleet's batched filters predict)."""
        if self.noise is not None:
            x_next = self.noise.disturb(x_next, self.dt, self.rng)
        self.state = x_next
        self.trace.x[k + 1] = x_next
        if self.estimator is not None and predict:
            self.estimator.predict(self.command)

    def counters(self, faults: bool) -> dict[str, int]:
        """The controller's and the estimator's event counts, and the fault counters if ``faults``."""
        out = dict(getattr(self.controller, "counters", {}))
        if self.estimator is not None:
            out.update(self.estimator.counters)
        if faults:
            out.update(self.injector.counters)
        return out


_BATCHING = contextvars.ContextVar("quadlib_fleet_batching", default=True)


@contextlib.contextmanager
def unbatched() -> Iterator[None]:
    """Within this block a new :class:`Fleet` steps every agent's filter and guidance on its own (the baseline
    of the benchmark and of the tests that compare the batched step with it)."""
    token = _BATCHING.set(False)
    try:
        yield
    finally:
        _BATCHING.reset(token)


def _joinable(agents: Sequence[Agent]) -> bool:
    """Every agent has a measurement model and a plain EKF of one settings object and model (one batch)."""
    from quadlib.estimation.ekf import EKF
    filters = [a.estimator for a in agents]
    return (len(agents) > 1 and all(a.noise is not None and type(f) is EKF for a, f in zip(agents, filters))
            and all(f.settings is filters[0].settings and f.params == filters[0].params for f in filters))


class Fleet:
    """Identical agents (same ``params``, same control period ``dt``) stepped together (module docstring).

    ``params`` are the PLANT's parameters (with a model mismatch they differ from the controllers' nominal ones).
    When every agent has an EKF of the same tuning (a formation with estimators), the filters are joined into one
    :class:`quadlib.estimation.ekf.EKFBatch`: every agent measures, the batch fuses all measurements in one call,
    then the agents act in order; after the plants move, the batch predicts for all.  Each agent's measurement
    depends on its own state and generator only, so this gives exactly what sensing agent by agent gives
    (tested); :func:`unbatched` turns it off.
    """

    def __init__(self, agents: Sequence[Agent], params: QuadParams, dt: float, substeps: int,
                 integrator: str = "rk4") -> None:
        self.agents = tuple(agents)
        self.params, self.dt, self.substeps, self.integrator = params, dt, substeps, integrator
        self.filters = None
        self.batch_guidance = _BATCHING.get()
        if self.batch_guidance and _joinable(self.agents):
            from quadlib.estimation.ekf import EKFBatch
            self.filters = EKFBatch.join([a.estimator for a in self.agents])

    def _sense(self, k: int) -> bool:
        """With batched filters: every agent measures, the batch fuses; ``True`` if it did."""
        if self.filters is None:
            return False
        self.filters.update(np.stack([a.measure(k) for a in self.agents]))
        return True

    def _act(self, k: int, t: float) -> list[np.ndarray]:
        """Step 2: the agents without guidance (the leader) act first, then the guided ones (the followers) in
        order, after one batched update of all their guidances (batching on and one guidance type providing
        ``update_all``) or each refreshing its own; returns the inputs in the agents' order."""
        agents = self.agents
        guided = [i for i, a in enumerate(agents) if a.guidance is not None]
        if not guided:
            return [a.act(k, t) for a in agents]
        u: list[np.ndarray | None] = [None] * len(agents)
        for i, a in enumerate(agents):
            if a.guidance is None:
                u[i] = a.act(k, t)
        kinds = {type(agents[i].guidance) for i in guided}
        batch = self.batch_guidance and len(kinds) == 1 and hasattr(next(iter(kinds)), "update_all")
        if batch:
            next(iter(kinds)).update_all(k, t, [agents[i].guidance for i in guided],
                                         [agents[i].feedback for i in guided])
        for i in guided:
            u[i] = agents[i].act(k, t, guided=batch)
        return u

    def step(self, k: int, t: float) -> None:
        """Control period ``k`` at time ``t`` [s]: every agent senses, the agents act (:meth:`_act`), the
        plants move, each agent settles."""
        agents = self.agents
        fused = self._sense(k)
        for a in agents:
            a.sense(k, fused)
        u = self._act(k, t)
        accel = None
        if any(a.wind is not None for a in agents):            # F_wind / m, earth frame [m/s^2]
            accel = np.stack([np.zeros(3) if a.wind is None else a.wind.force() / self.params.m for a in agents])
        if len(agents) == 1:
            x_next = (plant_step(agents[0].state, u[0], self.dt, self.params, self.substeps, self.integrator,
                                 external_accel=None if accel is None
                                 else np.broadcast_to(accel[0], np.shape(agents[0].state)[:-1] + (3,))),)
        else:
            x_next = plant_step(np.stack([a.state for a in agents]), np.stack(u), self.dt, self.params,
                                self.substeps, self.integrator, external_accel=accel)
        for a, x in zip(agents, x_next):
            a.settle(k, x, predict=self.filters is None)
        if self.filters is not None:
            self.filters.predict(np.stack([a.command for a in agents]))

    def run(self, t: np.ndarray, after_step: Callable[[int], None] | None = None) -> None:
        """Reset the controllers, step through the sample times ``t`` (K+1,), then sense the last sample."""
        for a in self.agents:
            a.controller.reset()
        n_steps = t.shape[0] - 1
        for k in range(n_steps):
            self.step(k, t[k])
            if after_step is not None:
                after_step(k)
        fused = self._sense(n_steps)
        for a in self.agents:
            a.sense(n_steps, fused)
