import numpy as np
import pytest

from quadlib.vehicle.model import State, dynamics
from quadlib.vehicle.reference import ConstantYaw, Helix, YawSquareWave, chapter4_reference, chapter5_leader_reference


def test_helix_positions_and_derivatives():
    ref = chapter4_reference()
    t = np.linspace(0, 60, 601)
    s = ref.states(t)
    assert np.allclose(s[:, State.X], 2 * np.sin(0.1 * t))
    assert np.allclose(s[:, State.Y], 2 - 2 * np.cos(0.1 * t))
    assert np.allclose(s[:, State.Z], 0.1 * t)
    for pos, vel in ((State.X, State.XDOT), (State.Y, State.YDOT), (State.Z, State.ZDOT)):
        assert np.allclose(np.gradient(s[:, pos], t, edge_order=2), s[:, vel], atol=1e-4)


def test_flat_reference_is_dynamically_consistent():
    """With psi constant, the flat attitude and a suitable thrust reproduce the reference acceleration."""
    ref = chapter5_leader_reference()
    for t in (0.0, 7.0, 31.0):
        x = ref.states(np.array(t))
        acc = ref.acceleration(np.array(t))
        thrust = ref.params.m * np.linalg.norm(acc + np.array([0, 0, ref.params.g]))
        xdot = dynamics(x, np.array([thrust, 0, 0, 0]), ref.params)
        assert np.allclose(xdot[State.XDOT:State.ZDOT + 1], acc, atol=1e-9)


def test_yaw_square_wave_levels_and_switches():
    yaw = YawSquareWave(high=0.5, low=0.0, period=20.0)
    assert yaw(np.array([0.0, 9.99, 10.0, 19.99, 20.0])).tolist() == [0.5, 0.5, 0.0, 0.0, 0.5]
    assert np.allclose(yaw.switch_times(40.0), [10, 20, 30, 40])
    assert ConstantYaw(0.0)(np.arange(3)).tolist() == [0, 0, 0]


def test_chapter5_reference_has_zero_yaw():
    s = chapter5_leader_reference().states(np.linspace(0, 30, 31))
    assert np.all(s[:, State.PSI] == 0.0)


def test_bad_yaw_parameters():
    with pytest.raises(ValueError, match="period"):
        YawSquareWave(period=0.0)
    with pytest.raises(ValueError, match="levels"):
        YawSquareWave(high=4.0)
    with pytest.raises(ValueError, match="radius"):
        Helix(radius=float("nan"))
