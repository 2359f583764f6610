"""quadlib: estimation-based nonlinear control of multi-quadrotor formations (thesis reproduction)."""
from quadlib.vehicle.params import InputLimits, QuadParams

__all__ = ["QuadParams", "InputLimits"]
__version__ = "0.1.0"
