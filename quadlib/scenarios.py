"""The thesis's simulation scenarios as ready-made runs, so notebooks stay thin."""
from __future__ import annotations

import numpy as np

from quadlib.choices import PD_DT
from quadlib.model import N_STATES, State
from quadlib.params import InputLimits, QuadParams
from quadlib.pd import CascadePD, PDGains
from quadlib.reference import chapter4_reference
from quadlib.sim import Result, run_closed_loop


def chapter4_x0() -> np.ndarray:
    """Initial state of section 4.5: x = y = 0.3 m, everything else 0 (the thesis prints 10 entries)."""
    x0 = np.zeros(N_STATES)
    x0[State.X] = 0.3
    x0[State.Y] = 0.3
    return x0


def run_chapter4_pd(gains: PDGains, t_final: float, params: QuadParams = QuadParams(),
                    limits: InputLimits = InputLimits(), reference=None, estimator=None, noise=None,
                    rng=None) -> Result:
    """Cascade PD on the section-4.5 helix from :func:`chapter4_x0` (optionally EKF-based)."""
    reference = reference or chapter4_reference(params=params)
    controller = CascadePD(gains, reference, PD_DT, params, limits)
    return run_closed_loop(controller, reference, chapter4_x0(), t_final, PD_DT, params,
                           estimator=estimator, noise=noise, rng=rng, record_signals=True,
                           meta={"controller": "PD", "gains": gains.as_array().tolist()})
