"""Calling CasADi functions on fixed NumPy arrays in place (CasADi's buffer interface), with size checks.

Converting between NumPy arrays and CasADi matrices costs more than evaluating a small function (a 12 x 252
result goes through a Python list); a :class:`BufferedCall` reads its inputs from, and writes its outputs to,
arrays allocated once.  A CasADi (n, m) matrix is stored column by column, so it is the C-ordered NumPy array
of shape (m, n): a (12, B) input is a (B, 12) array, one row per column.
"""
from __future__ import annotations

import casadi as ca
import numpy as np


def check_size(name: str, got: tuple, expected: tuple) -> None:
    """Raise ``AssertionError`` naming ``name`` unless the sizes agree (no blind slicing)."""
    if tuple(got) != tuple(expected):
        raise AssertionError(f"NMPC: {name} has size {tuple(got)}, expected {tuple(expected)}")


class BufferedCall:
    """Evaluate a CasADi function on fixed NumPy arrays in place (CasADi's buffer interface).

    ``inputs``/``outputs`` are C-contiguous float arrays with the functions's numbers of nonzeros; the
    function reads and writes them directly (no conversion per call).  Falls back to ordinary calls when
    the buffer interface is not available.
    """

    def __init__(self, fn: ca.Function, inputs: list[np.ndarray], outputs: list[np.ndarray]) -> None:
        for i, a in enumerate(inputs):
            check_size(f"{fn.name()} input {i}", (a.size,), (fn.nnz_in(i),))
        for i, a in enumerate(outputs):
            check_size(f"{fn.name()} output {i}", (a.size,), (fn.nnz_out(i),))
        self.fn, self._ins, self._outs = fn, inputs, outputs
        try:
            buf, self._trigger = fn.buffer()
            for i, a in enumerate(inputs):
                buf.set_arg(i, memoryview(a.reshape(-1)))
            for i, a in enumerate(outputs):
                buf.set_res(i, memoryview(a.reshape(-1)))
            self._buffer = buf
        except (AttributeError, RuntimeError, TypeError, NotImplementedError):
            self._buffer = None

    def __call__(self) -> bool:
        """Evaluate; ``False`` if the function reported an error."""
        if self._buffer is not None:
            self._trigger()
            return self._buffer.ret() == 0
        fn = self.fn                                      # column-major, as the buffers hold the matrices
        res = fn(*[a.reshape(-1).reshape((fn.size1_in(i), fn.size2_in(i)), order="F")
                   for i, a in enumerate(self._ins)])
        res = res if isinstance(res, (list, tuple)) else [res]
        for out, r in zip(self._outs, res):
            out.reshape(-1)[:] = np.asarray(r).ravel(order="F")
        return True
