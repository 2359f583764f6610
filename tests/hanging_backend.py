"""A solver backend whose solve never returns (imported by the watchdog test and by its child process)."""
from __future__ import annotations

import time

from quadlib.control.nmpc.backends.ipopt import IpoptBackend


class HangingIpopt(IpoptBackend):
    """IPOPT in a watched child process, except that the child's solve first sleeps for 30 s, far beyond the
    2 s watchdog (not registered; without the watchdog the solve returns, late but successful, and the test
    fails instead of hanging)."""

    isolate = True
    solve_timeout = 2.0

    def solve_raw(self, warm, args):
        if self._remote is None:        # in the child: hang like FATROP in its restoration phase
            time.sleep(30)
        return super().solve_raw(warm, args)
