"""The NMPC's backend registry and the solver-option pass-through (issue 13, item 2).

A backend is one class registered by name; nothing outside the registry compares backend names; the
``solver_options`` of :class:`NMPCSettings` reach the NLP solver, merged over ours, and bad ones are
rejected with the field's name.
"""
import ast

import casadi as ca
import numpy as np
import pytest

from quadlib.control.nmpc import BACKENDS, NMPC, NMPCSettings, available_backends
from quadlib.control.nmpc import backend as registry
from quadlib.control.nmpc.backends.nlpsol import NlpsolBackend
from quadlib.control.nmpc.settings import merge_options
from quadlib.core.paths import PACKAGE_DIR
from quadlib.vehicle.model import N_STATES, State
from quadlib.vehicle.reference import chapter4_reference

N = 15
DT = 0.05


def _problem():
    x0 = np.zeros(N_STATES)
    x0[State.X] = x0[State.Y] = 0.3
    return x0, chapter4_reference().states(DT * np.arange(N + 1))


# --- the registry -----------------------------------------------------------------------------------------

def _backend_name_comparisons(path):
    """(line, text) of every comparison with a backend-name string literal (``==``, ``!=``, ``in``)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))

    def names_in(node):
        if isinstance(node, ast.Constant) and node.value in BACKENDS:
            return True
        return isinstance(node, (ast.Tuple, ast.List, ast.Set)) and any(names_in(e) for e in node.elts)

    return [(n.lineno, ast.unparse(n)) for n in ast.walk(tree)
            if isinstance(n, ast.Compare) and any(names_in(x) for x in [n.left, *n.comparators])]


def test_no_backend_name_is_compared_outside_the_registry():
    # the benchmark (reproduction/bench.py) looks its own results up by backend name (the per-backend
    # targets); it dispatches nothing, so it is not scanned
    found = {}
    for path in sorted(PACKAGE_DIR.rglob("*.py")):
        rel = path.relative_to(PACKAGE_DIR).as_posix()
        if rel in ("control/nmpc/backend.py", "reproduction/bench.py"):
            continue
        if hits := _backend_name_comparisons(path):
            found[rel] = hits
    assert not found, f"backend names compared outside the registry: {found}"


def test_registry_lists_the_built_in_backends_in_order():
    assert BACKENDS == registry.names() == ("ipopt", "fatrop", "rti", "sqp")
    assert available_backends() == BACKENDS
    for name in BACKENDS:
        cls = registry.backend_class(name)
        assert cls.name == name and cls.available()
    with pytest.raises(ValueError, match=r"unknown NMPC backend 'acados'; registered backends: \['ipopt'"):
        registry.backend_class("acados")


@pytest.fixture
def scratch_registry(monkeypatch):
    """The registry as it is, restored after the test (a test backend must not leak into other tests)."""
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    return registry


def test_a_new_backend_is_one_class_and_one_registration(scratch_registry):
    """CasADi's own SQP method (QRQP subproblems) as a fifth backend: one class, one ``register``."""

    @scratch_registry.register
    class CasadiSQP(NlpsolBackend):
        name = "casadi_sqpmethod"
        plugin = "sqpmethod"

        def options(self, warm):
            return {"qpsol": "qrqp", "print_header": False, "print_iteration": False, "print_status": False,
                    "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False,
                                      "error_on_fail": False}, "max_iter": self.settings.max_iter}

    assert "casadi_sqpmethod" in scratch_registry.names() and "casadi_sqpmethod" in available_backends()
    x0, xr = _problem()
    new = NMPC(NMPCSettings(horizon=N, backend="casadi_sqpmethod"))
    ref = NMPC(NMPCSettings(horizon=N, backend="ipopt"))
    a, b = new.solve(x0, xr), ref.solve(x0, xr)
    assert a.success and b.success and not a.fallback
    assert np.max(np.abs(a.u - b.u)) < 1e-6 and a.cost == pytest.approx(b.cost, rel=1e-7)
    # the core applies the fallback for it, as for every backend
    assert new.solve(np.full(N_STATES, np.nan), xr).fallback and new.counters["nmpc_fallbacks"] == 1
    with pytest.raises(ValueError, match="already registered"):
        @scratch_registry.register
        class Impostor(NlpsolBackend):
            name = "ipopt"
            plugin = "ipopt"


def test_a_backend_without_its_solver_is_refused_by_name(scratch_registry):
    @scratch_registry.register
    class Missing(NlpsolBackend):
        name = "not_installed"
        plugin = "no_such_nlpsol_plugin"

    assert "not_installed" in scratch_registry.names() and "not_installed" not in available_backends()
    with pytest.raises(ValueError, match=r"backend='not_installed' is not available in the installed CasADi"):
        NMPCSettings(backend="not_installed")


# --- solver_options ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("backend, options", [("ipopt", {"ipopt.max_iter": 2}), ("fatrop", {"fatrop": {"max_iter": 2}}),
                                              ("sqp", {"ipopt": {"max_iter": 2}})])
def test_solver_options_reach_the_solver_over_our_defaults(backend, options):
    """Our max_iter is 200; the pass-through's 2 wins, so the cold first solve stops after two iterations.

    (For 'sqp' the options are the IPOPT backup's: a tilt bound active at the first solve sends the NLP
    there, see test_nmpc.test_sqp_with_an_active_tilt_bound_is_solved_by_the_ipopt_backup.)"""
    x0, xr = _problem()
    if backend == "sqp":
        x0[State.X], x0[State.XDOT] = -5.0, -10.0
    plain = NMPC(NMPCSettings(horizon=N, backend=backend)).solve(x0, xr)
    capped = NMPC(NMPCSettings(horizon=N, backend=backend, solver_options=options)).solve(x0, xr)
    assert plain.success and plain.iterations > 2
    assert not capped.success and capped.fallback


def test_solver_options_are_normalised_and_merged():
    s = NMPCSettings(solver_options={"ipopt.max_iter": 5, "ipopt": {"tol": 1e-6}, "print_time": True})
    assert s.solver_options == {"ipopt": {"max_iter": 5, "tol": 1e-6}, "print_time": True}
    merged = merge_options({"print_time": False, "ipopt": {"print_level": 0, "max_iter": 200}}, s.solver_options)
    assert merged == {"print_time": True, "ipopt": {"print_level": 0, "max_iter": 5, "tol": 1e-6}}
    assert NMPCSettings().solver_options == {}


@pytest.mark.parametrize("options, match", [
    ("max_iter=5", r"solver_options must be a dict of solver options, got 'max_iter=5' \(str\)"),
    ({3: 1}, r"solver_options keys must be option names"),
    ({"ipopt.tol": 1e-6 + 1j}, r"solver_options\['ipopt.tol'\] must be a bool, int, float, str .* \(complex\)"),
    ({"ipopt": {"tol": float("nan")}}, r"solver_options\['ipopt'\]\['tol'\] must be finite"),
    ({"ipopt": {"hessian": np.eye(2)}}, r"(?s)solver_options\['ipopt'\]\['hessian'\] must be .* \(ndarray\)"),
    ({"ipopt": {"a": {"b": 1}}}, r"solver_options\['ipopt'\] may hold option values only"),
    ({"ipopt": 1, "ipopt.tol": 1e-6}, r"conflicts with the option 'ipopt'"),
])
def test_bad_solver_options_name_the_field(options, match):
    with pytest.raises(ValueError, match=match):
        NMPCSettings(solver_options=options)


@pytest.mark.parametrize("backend, options, match", [
    ("ipopt", {"ipopt": {"no_such_option": 1}}, r"rejected by ipopt: No such IPOPT option: no_such_option"),
    ("fatrop", {"fatrop.no_such_option": 1}, r"rejected by fatrop: Fatrop option not supported: no_such_option"),
    ("rti", {"not_an_nlpsol_option": 1}, r"rejected by ipopt: Unknown option: not_an_nlpsol_option"),
])
def test_unknown_solver_option_names_are_rejected_when_the_nmpc_is_built(backend, options, match):
    s = NMPCSettings(horizon=5, backend=backend, solver_options=options)      # the type is fine
    with pytest.raises(ValueError, match=match):
        NMPC(s)


def test_pinned_casadi_has_the_plugins_the_tests_use():
    assert ca.has_nlpsol("sqpmethod") and ca.has_conic("qrqp")
