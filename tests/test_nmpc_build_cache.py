"""The NMPC build cache: identical NMPCs (``share=True``) share one build and keep their own state.

Builds are counted by wrapping the OCP constructor the cache calls, so a test fails if a second identical
NMPC builds again or if a different key shares a build.
"""
from dataclasses import replace

import numpy as np
import pytest

import quadlib.control.nmpc.core as core
from quadlib.control.nmpc import NMPC, NMPCSettings
from quadlib.control.nmpc.core import BUILD_CACHE, build_key, unshared
from quadlib.simulation.scenarios import chapter4_x0
from quadlib.vehicle.params import InputLimits, QuadParams
from quadlib.vehicle.reference import chapter4_reference

N = 10
DT = 0.05


@pytest.fixture
def builds(monkeypatch):
    """A fresh cache; returns the list of OCPs it builds."""
    BUILD_CACHE.clear()
    built = []
    original = core.OCP

    def counting_ocp(*args, **kw):
        built.append(args)
        return original(*args, **kw)
    monkeypatch.setattr(core, "OCP", counting_ocp)
    yield built
    BUILD_CACHE.clear()


def horizon(t: float) -> np.ndarray:
    return chapter4_reference().states(t + DT * np.arange(N + 1))


def test_a_second_identical_nmpc_does_not_build_again(builds):
    s = NMPCSettings(horizon=N)
    a = NMPC(s, share=True)
    b = NMPC(NMPCSettings(horizon=N), QuadParams(), InputLimits(), share=True)   # equal, not the same objects
    assert len(builds) == 1 and (BUILD_CACHE.builds, BUILD_CACHE.hits) == (1, 1)
    assert a.ocp is b.ocp and a.backend.kernel is b.backend.kernel            # one OCP, one compiled kernel
    assert a.backend is not b.backend and a.backend.stats is not b.backend.stats
    NMPC(s)                                                                     # share=False builds its own
    assert len(builds) == 2 and BUILD_CACHE.builds == 1


@pytest.mark.parametrize("change", [
    {"horizon": N + 1}, {"Q": (2.0,) + (1.0,) * 11}, {"backend": "ipopt"}, {"integrator": "rk4"},
    {"solver_options": {"ipopt.max_iter": 50}}, {"tilt_penalty": 1e3}, {"jit": False}])
def test_a_different_key_builds_again(builds, change):
    NMPC(NMPCSettings(horizon=N), share=True)
    NMPC(replace(NMPCSettings(horizon=N), **change), share=True)
    assert len(builds) == 2 and BUILD_CACHE.builds == 2 and BUILD_CACHE.hits == 0


def test_params_limits_option_types_and_environment_are_part_of_the_key(monkeypatch):
    s = NMPCSettings(horizon=N, backend="ipopt", solver_options={"ipopt.max_iter": 50})
    key = build_key(s, QuadParams(), InputLimits())
    assert hash(key) == hash(build_key(replace(s), QuadParams(), InputLimits()))
    assert key == build_key(replace(s), QuadParams(), InputLimits())
    assert key != build_key(s, QuadParams(m=0.21), InputLimits())
    assert key != build_key(s, QuadParams(), InputLimits(tilt_ref_max=0.9))
    assert key != build_key(replace(s, solver_options={"ipopt.max_iter": 50.0}), QuadParams(), InputLimits())
    monkeypatch.setenv("QUADLIB_NO_JIT", "1")
    assert key != build_key(s, QuadParams(), InputLimits())


def test_shared_nmpcs_keep_their_own_warm_start_and_match_unshared_ones(builds):
    """Two shared NMPCs on different problems, interleaved, give exactly what two NMPCs of their own give."""
    s = NMPCSettings(horizon=N)
    shared = [NMPC(s, share=True), NMPC(s, share=True)]
    with unshared():
        own = [NMPC(s, share=True), NMPC(s, share=True)]
    assert len(builds) == 3 and own[0].ocp is not own[1].ocp
    x0 = [chapter4_x0(), chapter4_x0() + 0.2]
    for k in range(6):
        for i in range(2):
            a, b = shared[i].solve(x0[i], horizon(k * DT)), own[i].solve(x0[i], horizon(k * DT))
            assert np.array_equal(a.u, b.u) and np.array_equal(a.X, b.X) and a.iterations == b.iterations
    assert not np.array_equal(shared[0].iterate.w, shared[1].iterate.w)
    assert shared[0].backend.stats == own[0].backend.stats and shared[0].backend.stats["riccati_solves"] > 0
    shared[1].reset()                                   # resets its own statistics, not its twin's
    assert shared[1].backend.stats["riccati_solves"] == 0 and shared[0].backend.stats["riccati_solves"] > 0


def test_cache_keeps_at_most_maxsize_builds():
    cache = core.BuildCache(maxsize=2)
    for n in (N, N + 1, N + 2):
        cache.get(NMPCSettings(horizon=n), QuadParams(), InputLimits())
    assert len(cache) == 2 and cache.builds == 3
    cache.get(NMPCSettings(horizon=N + 2), QuadParams(), InputLimits())
    assert cache.hits == 1


def test_share_must_be_a_bool():
    with pytest.raises(ValueError, match="share must be a bool"):
        NMPC(NMPCSettings(horizon=N), share="yes")
