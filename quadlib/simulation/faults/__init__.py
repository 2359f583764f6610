"""Deterministic fault injection for the closed loops of :mod:`quadlib.simulation.closed_loop` and
:mod:`quadlib.simulation.formation`.

A fault is a frozen, validated dataclass deriving from :class:`Fault`, with a start time and a duration in
seconds, and (in a formation run) the name of the agent it hits.  Its class owns everything about it: where it
acts (``acts_on``), the per-sample flags it raises (``kinds``), the counters it reports (``counters``) and its
effect (:meth:`Fault.inject`).  Adding a fault is writing one such class; it registers itself.  The rooms:
:mod:`.base` (the :class:`Fault` base class), one module per stage -- :mod:`.measurement`, :mod:`.actuator`,
:mod:`.prediction` -- and :mod:`.schedule` (:class:`FaultSchedule`, :class:`FaultInjector`).

A :class:`FaultSchedule` is a tuple of faults; the simulation engines turn it into one :class:`FaultInjector` per
agent, which applies the faults inside the loop, raises per-sample boolean flags (for plots) and counts what
actually happened (for the run summary).  Apart from :class:`LinkLoss` (seeded per agent), no randomness is
involved: the same schedule on the same run gives
the same faults, and the injected noise streams are not touched (a faulty run and its fault-free twin draw
identical noise).

Faults (``start``/``time``/``duration`` in [s], on the sample grid ``t_k = k dt``)

* :class:`MeasurementDropout` -- the GPS (x, y, z) and/or AHRS (phi, theta, psi) components of the measurement
  are missing (NaN) over the interval; the EKF fuses the remaining finite components (partial update) or,
  if nothing is left, skips the update.  Counted per sample and channel: ``fault_gps_dropout_samples``,
  ``fault_ahrs_dropout_samples``.
* :class:`SensorSpike` -- ``magnitude`` [m or rad] is added to one measurement component for ``samples``
  consecutive samples (``fault_spikes_injected``, one per corrupted value); the EKF's innovation gate is
  expected to reject the measurement (``ekf_rejected_gate``).
* :class:`StuckActuator` -- one input channel is frozen at ``value`` (default: the value the controller
  commanded at the fault's first step) (``fault_stuck_actuator_steps``).  Applied before any thrust loss.
* :class:`ThrustLoss` -- the plant receives ``(1 - fraction)`` of the commanded collective thrust
  (``fault_thrust_loss_steps``); overlapping losses multiply.
* :class:`PredictionLoss` -- the leader's NMPC prediction P_{L,X}(k) does not reach the follower(s); an NMPC
  follower in ``'prediction'`` mode falls back to the naive reference (the leader's current state held
  constant, :func:`quadlib.formation.references.naive_leader_prediction`) for those steps
  (``fault_prediction_loss_steps``, counted per follower).  Formation runs only.
* :class:`LinkLoss` -- each control step's broadcast P_{L,X}(k) is lost with a given ``probability``, drawn from
  a child stream of the follower's generator (the one random fault: deterministic per seed); effect as
  :class:`PredictionLoss` (``fault_link_loss_steps``).

Timing convention: a fault with start ``s`` and duration ``d`` is active at every sample ``t_k`` with
``s <= t_k < s + d`` (``duration=None``: until the end of the run), evaluated in whole samples with a
tolerance of 1e-6 dt, so a 1 s dropout at dt = 0.01 s covers exactly 100 samples.  Measurement faults act on
the measurement samples k = 0..K (K+1 of them), actuator and prediction faults on the control steps
k = 0..K-1.  The controllers and the EKF are NOT told about a fault: the EKF predicts with the commanded
input, as an unaware on-board filter would.
"""
from quadlib.simulation.faults.base import (
    MEASUREMENT_CHANNELS,
    MEASUREMENT_COMPONENTS,
    STAGES,
    Fault,
    any_fault_active,
    sample_index,
)
from quadlib.simulation.faults.actuator import StuckActuator, ThrustLoss
from quadlib.simulation.faults.measurement import MeasurementDropout, SensorSpike
from quadlib.simulation.faults.prediction import LinkLoss, PredictionLoss
from quadlib.simulation.faults.schedule import FaultInjector, FaultSchedule, fault_description, fault_intervals

#: The fault classes of this package (a class defined elsewhere registers itself too: :meth:`Fault.registered`).
FAULT_TYPES = Fault.registered()
#: Fault kinds: keys of the per-sample flags ``fault_flags`` of a result.
FAULT_KINDS = tuple(kind for cls in FAULT_TYPES for kind in cls.kinds)
#: Counter names the summary of every run with a (non-empty) fault schedule reports, per agent (zero when
#: nothing happened); runs without faults leave them out (their summaries are unchanged).
FAULT_COUNTERS = tuple(name for cls in FAULT_TYPES for name in cls.counters)

__all__ = ["FAULT_COUNTERS", "FAULT_KINDS", "FAULT_TYPES", "MEASUREMENT_CHANNELS", "MEASUREMENT_COMPONENTS", "STAGES",
           "Fault", "FaultInjector", "FaultSchedule", "LinkLoss", "MeasurementDropout", "PredictionLoss", "SensorSpike",
           "StuckActuator", "ThrustLoss", "any_fault_active", "fault_description", "fault_intervals", "sample_index"]
