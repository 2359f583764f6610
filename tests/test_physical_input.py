"""Physically impossible or mistyped input is rejected with an error naming the field, not simulated."""
import re

import numpy as np
import pytest

from quadlib.control.pd import PD_DT, CascadePD, PDGains
from quadlib.core.validate import finite_array, finite_scalar
from quadlib.vehicle.model import (
    SingularityError,
    dynamics,
    euler_rate_matrix_inverse,
    euler_rates,
    hover_input,
    linearize,
)
from quadlib.vehicle.params import InputLimits, QuadParams, check_hover_feasible
from quadlib.vehicle.reference import ConstantYaw, Helix, chapter4_reference


def test_a_vehicle_heavier_than_its_thrust_limit_is_rejected():
    with pytest.raises(ValueError, match=r"CascadePD: the hover thrust m g = 2 kg .* 19.62 N must lie in"):
        CascadePD(PDGains.thesis_table_4_3(), chapter4_reference(), PD_DT, QuadParams(m=2.0), InputLimits())
    check_hover_feasible(QuadParams(), InputLimits(), "thesis")  # 1.962 N < 2.1 N: flies


@pytest.mark.parametrize("field, value", [("m", 1e-300), ("m", 1e300), ("Ix", 1e-300), ("Iz", 1e300),
                                          ("g", 1e-30), ("arm_length", 1e6)])
def test_absurd_magnitudes_are_rejected_with_the_allowed_range(field, value):
    with pytest.raises(ValueError, match=rf"QuadParams\.{field} must lie in \[.*\] .*, got {re.escape(repr(value))}"):
        QuadParams(**{field: value})


def test_inertias_that_violate_the_triangle_inequality_are_rejected():
    with pytest.raises(ValueError, match=r"QuadParams\.Iz = 0.3 exceeds the sum of the other two .*\(triangle"):
        QuadParams(Ix=0.1, Iy=0.1, Iz=0.3)
    QuadParams(Ix=0.1, Iy=0.1, Iz=0.2)  # a flat disc: the equality holds


@pytest.mark.parametrize("field, value", [("radius", 1e300), ("omega", 1e200), ("climb_rate", -1e308)])
def test_references_that_would_overflow_are_rejected(field, value):
    with pytest.raises(ValueError, match=rf"Helix\.{field} must lie in"):
        Helix(**{field: value})


def test_constant_yaw_far_outside_pi_is_rejected():
    with pytest.raises(ValueError, match=r"ConstantYaw\.value must lie in \[-3.14159, 3.14159\] rad"):
        ConstantYaw(100.0)
    assert ConstantYaw(-np.pi)(0.0) == -np.pi


@pytest.mark.parametrize("value", ["0.2", 0.2 + 0j, None, [0.2]])
def test_wrong_types_name_the_field(value):
    with pytest.raises(ValueError, match=r"QuadParams\.m must be a real number"):
        QuadParams(m=value)


def test_complex_and_text_arrays_name_the_field():
    with pytest.raises(ValueError, match=r"x0 must be real, got the complex value"):
        finite_array("x0", [0.0, 1j])
    with pytest.raises(ValueError, match=r"x0 must be a numeric array, got 'abc'"):
        finite_array("x0", "abc")
    with pytest.raises(ValueError, match=r"dt must be a real number"):
        finite_scalar("dt", np.complex128(0.01))


def test_objects_of_the_wrong_kind_are_errors_naming_the_field():
    with pytest.raises(ValueError, match=r"CascadePD\.params must be a QuadParams, got 'heavy'"):
        CascadePD(PDGains.thesis_table_4_3(), chapter4_reference(), PD_DT, "heavy")
    with pytest.raises(ValueError, match=r"CascadePD\.reference must have a states\(t\) method"):
        CascadePD(PDGains.thesis_table_4_3(), 3.0, PD_DT)
    with pytest.raises(ValueError, match=r"Helix\.yaw must be a YawSquareWave or ConstantYaw"):
        Helix(yaw=0.5)


@pytest.mark.parametrize("theta", [np.pi / 2, -np.pi / 2, 1.5705])
def test_every_public_evaluation_of_the_model_stops_at_the_singularity(theta):
    x = np.zeros(12)
    x[7] = theta
    for evaluate in (lambda: dynamics(x, hover_input()), lambda: euler_rates(x),
                     lambda: euler_rate_matrix_inverse(0.0, theta), lambda: linearize(x, hover_input())):
        with pytest.raises(SingularityError, match=r"singularity \|theta\| >= pi/2"):
            evaluate()
    batch = np.zeros((3, 12))
    batch[1, 7] = theta
    with pytest.raises(SingularityError):
        dynamics(batch, np.tile(hover_input(), (3, 1)))
