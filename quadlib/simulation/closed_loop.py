"""Closed-loop simulation of one quadrotor (or a batch of independent ones).

The plant is integrated with RK4, at most ``PLANT_MAX_STEP`` = 10 ms per sub-step (zero-order hold on the
input over the control period).  The thesis integrates with one explicit Euler step per sample (4.47)/(4.65); we keep Euler for the
controller's and the filter's *prediction models*, where the thesis uses it, and integrate the *plant*
accurately so that the simulated truth is not itself a discretisation artefact.

Per control period ``k`` (time ``t_k = k dt``):

1. with an estimator: measure ``z_k = h_mes(x_k) + v_k`` and fuse it (``estimator.update``);
2. the controller sees the estimate (or the true state) and returns ``u_k``;
3. the plant moves to ``x_{k+1}`` (plus process noise when a noise model is given);
4. the estimator predicts with ``u_k`` (``estimator.predict``).

Faults (:mod:`quadlib.simulation.faults`, ``faults=``) act inside this loop: measurement faults on ``z_k`` before the
update, actuator faults between the command ``u_k`` and the plant (the estimator still predicts with the
command: it does not know about the fault).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from quadlib.core.validate import finite_array, positive, positive_int
from quadlib.simulation.faults import FaultSchedule
from quadlib.vehicle.model import N_INPUTS, N_STATES, plant_step, plant_substeps
from quadlib.vehicle.params import QuadParams


class Controller(Protocol):
    def reset(self) -> None: ...
    def __call__(self, t: float, x: np.ndarray) -> np.ndarray: ...


@dataclass
class Result:
    """Everything a closed-loop run produced; saved and reloaded without re-simulating.

    Shapes (``K`` control periods, optional batch ``B``): ``t`` (K+1,), ``x`` (K+1, [B,] 12) true state,
    ``u`` (K, [B,] 4) inputs applied to the plant (with actuator faults the controller's commands are in
    ``info["u_command"]``), ``x_ref`` (K+1, 12) reference, ``x_hat``/``P_diag`` (K+1, 12)
    estimate and its variances (EKF runs), ``z`` (K+1, 6) measurements, ``info`` per-step controller data
    (e.g. NMPC solve times), ``signals`` per-step controller internals (e.g. PD errors), ``counters``
    event counts (controller, estimator and the ``fault_*`` counters of :mod:`quadlib.simulation.faults`), ``meta`` a
    JSON-able description of the run, ``fault_flags`` per fault kind of the run's schedule a boolean (K+1,)
    array, True at the samples where that fault is active.
    """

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
        active = np.zeros(self.t.shape, dtype=bool)
        for flags in self.fault_flags.values():
            active |= flags
        return active

    @property
    def x_feedback(self) -> np.ndarray:
        """The state the controller saw: the estimate if there was one, else the truth."""
        return self.x if self.x_hat is None else self.x_hat

    def save(self, path: str | Path) -> Path:
        """Write the result to one ``.npz`` file (atomically: temporary file, then rename)."""
        path = Path(path)
        arrays: dict[str, np.ndarray] = {"t": self.t, "x": self.x, "u": self.u, "x_ref": self.x_ref}
        for name in ("x_hat", "P_diag", "z"):
            if getattr(self, name) is not None:
                arrays[name] = getattr(self, name)
        arrays.update({f"info__{k}": v for k, v in self.info.items()})
        arrays.update({f"signals__{k}": v for k, v in self.signals.items()})
        arrays.update({f"fault__{k}": v for k, v in self.fault_flags.items()})
        arrays["_json"] = np.array(json.dumps({"counters": self.counters, "meta": self.meta}, sort_keys=True))
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(tmp, **arrays)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "Result":
        with np.load(Path(path), allow_pickle=False) as data:
            extra = json.loads(str(data["_json"]))
            kw = {k: data[k] for k in ("t", "x", "u", "x_ref")}
            for name in ("x_hat", "P_diag", "z"):
                kw[name] = data[name] if name in data else None
            info = {k[6:]: data[k] for k in data.files if k.startswith("info__")}
            signals = {k[9:]: data[k] for k in data.files if k.startswith("signals__")}
            fault_flags = {k[7:]: data[k] for k in data.files if k.startswith("fault__")}
        return cls(**kw, info=info, signals=signals, counters=extra["counters"], meta=extra["meta"],
                   fault_flags=fault_flags)


def run_closed_loop(controller: Controller, reference, x0, t_final: float, dt: float,
                    params: QuadParams = QuadParams(), substeps: int | None = None, estimator=None, noise=None,
                    rng: np.random.Generator | None = None, record_signals: bool = False,
                    meta: dict | None = None, faults=None, integrator: str = "rk4") -> Result:
    """Simulate ``controller`` on the plant from ``x0`` for ``t_final`` seconds with control period ``dt``.

    Parameters
    ----------
    controller : callable ``(t, x_feedback) -> u``; may expose ``last_info`` (dict of per-step scalars or
        arrays, recorded into ``Result.info``) and ``signals`` (recorded when ``record_signals``)
    reference : object with ``states(t)``; recorded on the sample grid
    x0 : initial true state (12,) or batch (B, 12)
    estimator : optional filter with ``x``, ``P``, ``predict(u)``, ``update(z)`` (needs ``noise``)
    noise : optional noise model with ``measure(x, rng) -> z`` and ``disturb(x, dt, rng) -> x``
    rng : the run's seeded generator (required when ``noise`` is given)
    faults : optional :class:`quadlib.simulation.faults.FaultSchedule` (or iterable of faults, all with ``agent=None``);
        measurement faults need ``estimator`` and ``noise``.  The flags go to ``Result.fault_flags``, the
        counts to ``Result.counters`` (all ``fault_*`` counters, zeros included, whenever ``faults`` is non-empty)
    integrator : plant integrator, ``'rk4'`` or ``'euler'`` (the thesis's (4.49)), see
        :func:`quadlib.vehicle.model.plant_step`
    """
    t_final = positive("t_final", t_final)
    dt = positive("dt", dt)
    substeps = plant_substeps(dt, integrator) if substeps is None else positive_int("substeps", substeps)
    x = finite_array("x0", x0).copy()
    if x.shape[-1:] != (N_STATES,) or x.ndim > 2:
        raise ValueError(f"x0 must have shape (12,) or (B, 12), got {x.shape}")
    if noise is not None and rng is None:
        raise ValueError("rng must be a numpy.random.Generator when a noise model is given")
    if estimator is not None and x.ndim != 1:
        raise ValueError("an estimator can only be used with a single (unbatched) quadrotor")
    n_steps = int(round(t_final / dt))
    if n_steps < 1:
        raise ValueError(f"t_final={t_final} must be at least one control period dt={dt}")
    schedule = FaultSchedule.coerce(faults)
    schedule.check(t_final, dt, estimator=estimator is not None and noise is not None)
    injector = schedule.injector(dt, n_steps)

    t = dt * np.arange(n_steps + 1)
    xs = np.empty((n_steps + 1,) + x.shape)
    us = np.empty((n_steps,) + x.shape[:-1] + (N_INPUTS,))
    xs[0] = x
    x_hat = P_diag = zs = None
    if estimator is not None:
        x_hat = np.empty((n_steps + 1, N_STATES))
        P_diag = np.empty((n_steps + 1, N_STATES))
    if noise is not None:
        zs = np.full((n_steps + 1, 6), np.nan)
    info: dict[str, list] = {}
    signals: dict[str, list] = {}
    controller.reset()
    wall0 = time.perf_counter()

    for k in range(n_steps):
        x_fb = x
        if noise is not None:
            z = injector.measure(k, noise.measure(x, rng))
            zs[k] = z
            if estimator is not None:
                estimator.update(z)
        if estimator is not None:
            x_hat[k], P_diag[k] = estimator.x, np.diag(estimator.P)
            x_fb = estimator.x.copy()
        u = controller(t[k], x_fb)
        us[k] = injector.actuate(k, u)
        if schedule.has_actuator_faults:
            info.setdefault("u_command", []).append(np.array(u, dtype=float))
        for key, val in getattr(controller, "last_info", {}).items():
            info.setdefault(key, []).append(val)
        if record_signals:
            for key, val in controller.signals.items():
                signals.setdefault(key, []).append(val)
        x = plant_step(x, us[k], dt, params, substeps, integrator)
        if noise is not None:
            x = noise.disturb(x, dt, rng)
        xs[k + 1] = x
        if estimator is not None:
            estimator.predict(u)

    if noise is not None:
        zs[n_steps] = injector.measure(n_steps, noise.measure(x, rng))
        if estimator is not None:
            estimator.update(zs[n_steps])
    if estimator is not None:
        x_hat[n_steps], P_diag[n_steps] = estimator.x, np.diag(estimator.P)

    counters = dict(getattr(controller, "counters", {}))
    counters.update(getattr(estimator, "counters", {}) if estimator is not None else {})
    if len(schedule):
        counters.update(injector.counters)
    run_meta = {"dt": dt, "t_final": t_final, "substeps": substeps, "n_steps": n_steps}
    if integrator != "rk4":
        run_meta["integrator"] = integrator
    if len(schedule):
        run_meta["faults"] = schedule.describe()
    run_meta.update(meta or {})
    result = Result(t=t, x=xs, u=us, x_ref=reference.states(t), x_hat=x_hat, P_diag=P_diag, z=zs,
                    info={k: np.asarray(v) for k, v in info.items()},
                    signals={k: np.asarray(v) for k, v in signals.items()},
                    counters=counters, meta=run_meta, fault_flags=dict(injector.flags))
    # wall time is kept out of ``meta`` (which must be deterministic) and attached as an attribute
    result.wall_time_s = time.perf_counter() - wall0
    return result
