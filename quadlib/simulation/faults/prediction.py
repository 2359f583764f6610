"""Faults of the leader's broadcast P_{L,X}(k) on its way to a follower (formation runs)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from quadlib.core.validate import non_negative, positive
from quadlib.simulation.faults.base import Effect, Fault, _agent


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

        def effect(k: int, prediction, counters: dict):
            if lost[k]:
                counters["fault_prediction_loss_steps"] += 1
                return None
            return prediction
        return effect
