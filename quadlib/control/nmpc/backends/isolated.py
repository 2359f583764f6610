"""An ``nlpsol`` backend's solver in a child process, so that a solve that never returns can be stopped.

Why: FATROP (1.1.8, through CasADi) can loop forever, in its restoration phase, on some far-off-nominal
problems it cannot solve (measured: e.g. pitch -1.16 rad with 8.8 rad/s body rates and a 100 m offset;
also any 100 km position error, with or without the soft tilt bounds).  A C++ call cannot be interrupted
inside the process, so the solver lives in a child process: one call is one message each way (the
arrays, a few tens of kB), and a call that has not returned after ``timeout`` seconds kills the child and
counts as a failed solve; the next call starts a new child.
"""
from __future__ import annotations

import socket
import subprocess
import sys
import weakref
from multiprocessing.connection import Connection

import numpy as np

#: Building the solvers in the child (spawned interpreter, imports, the NLP) may take this long [s].
START_TIMEOUT = 600.0


def _plain(stats: dict) -> dict:
    """The solver statistics the backend reads, as plain picklable values."""
    return {k: v for k, v in stats.items() if isinstance(v, (bool, int, float, str))}


def _serve(conn: Connection) -> None:
    """Child process: build the backend's solvers in-process, then answer ``(warm, args)`` requests."""
    from quadlib.control.nmpc.ocp import OCP
    try:
        backend_cls, settings, params, limits = conn.recv()
        local = backend_cls(OCP(settings, params, limits), settings, in_process=True)
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send(("error", type(exc).__name__, str(exc)))
        return
    conn.send(("ready",))
    while True:
        request = conn.recv()
        if request is None:
            return
        sol, stats, error = local.solve_raw(*request)
        conn.send((sol, _plain(stats), error))


def _stop(proc: subprocess.Popen, conn: Connection) -> None:
    try:
        conn.send(None)
    except (OSError, ValueError):
        pass
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    conn.close()


class IsolatedSolver:
    """The solvers of ``backend_cls`` for ``ocp`` in a child process, each call watched by a timeout [s]."""

    def __init__(self, backend_cls, ocp, settings, timeout: float) -> None:
        self._spec = (backend_cls, settings, ocp.params, ocp.limits)
        self.timeout, self.timed_out = float(timeout), False
        self._proc = self._conn = None
        self._start()

    def _start(self) -> None:
        # a fresh interpreter (not fork: the parent holds CasADi objects and threads; not multiprocessing's
        # spawn: it would re-run the caller's main script), talking over a socket pair
        ours, theirs = socket.socketpair()
        self._proc = subprocess.Popen([sys.executable, "-m", __name__, str(theirs.fileno())],
                                      pass_fds=(theirs.fileno(),))
        theirs.close()
        self._conn = Connection(ours.detach())
        self._finalizer = weakref.finalize(self, _stop, self._proc, self._conn)
        self._conn.send(self._spec)
        if not self._conn.poll(START_TIMEOUT):
            self._kill()
            raise RuntimeError(f"the solver process did not start within {START_TIMEOUT:g} s")
        try:
            reply = self._conn.recv()
        except EOFError as exc:
            self._kill()
            raise RuntimeError("the solver process died while building the solvers") from exc
        if reply[0] == "error":
            self._finalizer()
            self._proc = None
            raise (ValueError if reply[1] == "ValueError" else RuntimeError)(reply[2])

    def _kill(self) -> None:
        self._finalizer.detach()
        self._proc.kill()
        self._proc.wait()
        self._conn.close()
        self._proc = None

    def solve(self, warm: bool, args: dict) -> tuple[dict | None, dict, str | None]:
        """``(solution arrays, stats, error)`` like ``NlpsolBackend.solve_raw``; a timeout is an error."""
        self.timed_out = False
        if self._proc is None:
            self._start()
        try:
            self._conn.send((warm, {k: np.asarray(v, dtype=float) for k, v in args.items()}))
            if self._conn.poll(self.timeout):
                return self._conn.recv()
        except (EOFError, OSError) as exc:                 # the child died
            self._kill()
            return None, {}, f"solver process lost: {exc}"
        self._kill()
        self.timed_out = True
        return None, {}, f"the solver did not return within {self.timeout:g} s (stopped)"


if __name__ == "__main__":
    _serve(Connection(int(sys.argv[1])))
