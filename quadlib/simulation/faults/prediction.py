"""Faults of the leader's broadcast P_{L,X}(k) on its way to a follower (formation runs): a lost interval
(:class:`PredictionLoss`) and random per-step losses (:class:`LinkLoss`)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from quadlib.core.validate import in_range, non_negative, positive
from quadlib.simulation.faults.base import Effect, Fault, _agent


def _drop(lost: np.ndarray, counter: str) -> Effect:
    """The effect that loses the broadcast at the samples where ``lost`` is set, counting into ``counter``."""
    def effect(k: int, prediction, counters: dict):
        if lost[k]:
            counters[counter] += 1
            return None
        return prediction
    return effect


@dataclass(frozen=True)
class PredictionLoss(Fault):
    """The leader's NMPC prediction P_{L,X}(k) is not received; NMPC followers use the naive reference instead.

    Attributes
    ----------
    start : time of the first lost broadcast [s], >= 0
    duration : length [s], > 0
    agent : the follower whose link fails, or ``None``: the leader stops broadcasting, every follower that
        uses the prediction is affected
    """

    acts_on: ClassVar[str] = "prediction"
    kinds: ClassVar[tuple] = ("prediction_loss",)
    counters: ClassVar[tuple] = ("fault_prediction_loss_steps",)

    start: float
    duration: float
    agent: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "start", non_negative("PredictionLoss.start", self.start))
        object.__setattr__(self, "duration", positive("PredictionLoss.duration", self.duration))
        object.__setattr__(self, "agent", _agent("PredictionLoss", self.agent))

    @classmethod
    def inject(cls, faults: tuple, dt: float, n_samples: int) -> Effect:
        lost = np.zeros(n_samples, dtype=bool)
        for f in faults:
            lost |= f.mask(dt, n_samples)
        return _drop(lost, "fault_prediction_loss_steps")


@dataclass(frozen=True)
class LinkLoss(Fault):
    """The leader-to-follower link drops each broadcast P_{L,X}(k) independently with ``probability`` per control
    step; a follower then uses the naive reference for that step (as under :class:`PredictionLoss`).

    Random: the losses are drawn once per run from a child stream of the follower's generator (deterministic per
    seed, the same for every rerun).  Only NMPC followers in ``'prediction'`` mode receive the broadcast.

    Attributes
    ----------
    probability : probability that one step's broadcast is lost [-], in [0, 1]
    start : first step that may be lost [s], >= 0;  duration : length [s], > 0, or ``None`` (until the end)
    agent : the follower whose link drops, or ``None``: every prediction follower (independent draws each)
    """

    acts_on: ClassVar[str] = "prediction"
    kinds: ClassVar[tuple] = ("link_loss",)
    counters: ClassVar[tuple] = ("fault_link_loss_steps",)
    random: ClassVar[bool] = True

    probability: float
    start: float = 0.0
    duration: float | None = None
    agent: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "probability", in_range("LinkLoss.probability", self.probability, 0.0, 1.0))
        object.__setattr__(self, "start", non_negative("LinkLoss.start", self.start))
        if self.duration is not None:
            object.__setattr__(self, "duration", positive("LinkLoss.duration", self.duration))
        object.__setattr__(self, "agent", _agent("LinkLoss", self.agent))

    @classmethod
    def inject(cls, faults: tuple, dt: float, n_samples: int, rng: np.random.Generator) -> Effect:
        lost = np.zeros(n_samples, dtype=bool)
        for f in faults:                                   # one uniform draw per sample and fault, always
            lost |= f.mask(dt, n_samples) & (rng.random(n_samples) < f.probability)
        return _drop(lost, "fault_link_loss_steps")
