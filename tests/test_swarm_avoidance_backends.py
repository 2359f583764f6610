"""Neighbour avoidance (``NMPCSettings.avoidance``) on every solver backend that supports it (issue 15): the swap
of :func:`quadlib.simulation.formation.swarm.swap_scenario`, shortened to the crossing, keeps d_min with FATROP,
IPOPT and the SQP backend on a general QP solver (PIQP, HPIPM), as with the default RTI on PIQP
(``tests/test_swarm.py``); the Riccati QP kernel, which keeps input bounds only, is refused on RTI and SQP."""
from __future__ import annotations

import dataclasses

import pytest

from quadlib.control.nmpc import NMPCSettings, NeighbourAvoidance
from quadlib.simulation.formation import run_formation
from quadlib.simulation.formation.swarm import D_MIN, swap_scenario

#: As in tests/test_swarm.py: tolerance [m] below D_MIN in the closed loop (one-period-old neighbour plans,
#: the plant's RK4 against the NMPC's Euler prediction).
D_MIN_TOLERANCE = 0.02
#: The swap runs over 1..4 s; the closest approach is at about 2.5 s.
T_CROSSED = 4.0


@pytest.mark.parametrize("backend, qp_solver", [("fatrop", None), ("ipopt", None), ("sqp", "piqp"),
                                                ("sqp", "hpipm")])
def test_the_swap_keeps_d_min_on_every_backend_with_avoidance(backend, qp_solver):
    plain = swap_scenario(True, t_final=T_CROSSED)
    extra = {"backend": backend} if qp_solver is None else {"backend": backend, "rti_qp_solver": qp_solver}
    sc = dataclasses.replace(plain, follower_nmpc=dataclasses.replace(plain.follower_nmpc, **extra))
    r = run_formation(sc)
    assert r.meta["follower_nmpc"]["backend"] == backend
    d = r.distances[:, 1, 2]
    assert d.min() >= D_MIN - D_MIN_TOLERANCE
    assert r.counters["F1"]["nmpc_failures"] == r.counters["F2"]["nmpc_failures"] == 0
    # they did cross: F1 from y = -2 to the +y side, F2 the other way
    assert r.x[0, 1, 1] < 0 < r.x[-1, 1, 1] and r.x[-1, 2, 1] < 0 < r.x[0, 2, 1]


@pytest.mark.parametrize("backend", ["rti", "sqp"])
def test_avoidance_on_the_riccati_kernel_is_refused(backend):
    with pytest.raises(ValueError, match=rf"avoidance needs a QP solver that handles path constraints: with "
                                         rf"backend='{backend}', rti_qp_solver must be one of .*got 'riccati'"):
        NMPCSettings(backend=backend, avoidance=NeighbourAvoidance(2, D_MIN))
