"""The built-in NMPC solver backends, one module each, registered by name on import.

The import order is the order of :data:`quadlib.control.nmpc.BACKENDS`: the thesis's IPOPT first.  A new
backend is one more module here with a :func:`quadlib.control.nmpc.backend.register`-ed class, imported
below.
"""
from quadlib.control.nmpc.backends import ipopt  # noqa: F401, I001  (order matters: registration order)
from quadlib.control.nmpc.backends import fatrop  # noqa: F401
from quadlib.control.nmpc.backends import rti  # noqa: F401
from quadlib.control.nmpc.backends import sqp  # noqa: F401
