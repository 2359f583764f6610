"""Leader loss and election (beyond the thesis, issue 15): when the leader is lost, a follower takes its place and
the formation re-forms around it.

When is the leader lost?  At every control period k the supervisor (run by the engine after the period) asks:

* has the leader failed itself?  An actuator fault (a fault of the ``'input'`` stage, e.g.
  :class:`quadlib.simulation.faults.ThrustLoss`, :class:`~quadlib.simulation.faults.StuckActuator`) active on
  the leader at t_k counts as a failure reported by its on-board health monitor;
* did its broadcast reach anybody?  When the run has followers that receive the leader's prediction (NMPC
  followers in ``'prediction'`` mode), the link is down at t_k when none of them received it
  (:class:`quadlib.simulation.faults.LinkLoss` / :class:`~quadlib.simulation.faults.PredictionLoss` on every
  follower).

The leader is declared lost after ``timeout`` [s] of consecutive periods with a failure or a link down (a
single lost broadcast is not a leader loss).  Then the rule of :class:`LeaderElection` elects a new leader among
the followers that are healthy at t_k (no actuator or measurement fault active on them; a lost link to the
leader does not count):

* ``'lowest_index'`` -- the first of them in the scenario's order (a fixed succession, F1 before F2, ...);
* ``'closest'`` -- the one closest to the lost leader's last position heard while it was healthy (ties: the
  lowest index).

The new leader takes over the mission: it flies the leader's reference translated by its own slot at that
instant (no jump), with its own controller (an NMPC agent keeps its NMPC and warm start; a PD agent gets the
cascade PD of a PD leader with ``leader_gains``).  The remaining followers re-form around it: follower j flies
lambda_j^d(t) - lambda_a^d(t) from the new leader a (:class:`~quadlib.simulation.formation.followers.FormationSlots`),
and, in ``'prediction'`` mode, builds its reference horizon from the new leader's prediction (a new link, which
the fault schedule's link faults do not hit).  The lost leader stays in the simulation (it is still an
obstacle).  One election per run: a second loss is not handled (documented limitation).

Each election is recorded (time, old and new leader) in ``FormationResult.elections`` and the current leader per
sample in ``FormationResult.leader_index``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from quadlib.core.validate import positive
from quadlib.simulation.formation.followers import POSITION

log = logging.getLogger(__name__)

#: Election rules (module docstring).
ELECTION_RULES = ("lowest_index", "closest")


@dataclass(frozen=True)
class LeaderElection:
    """How a lost leader is detected and replaced (module docstring).

    Attributes
    ----------
    rule : ``'lowest_index'`` or ``'closest'``
    timeout : how long [s] the leader must be failed or unheard, period after period, before it is declared lost
    """

    rule: str = "lowest_index"
    timeout: float = 0.25

    def __post_init__(self) -> None:
        if self.rule not in ELECTION_RULES:
            raise ValueError(f"LeaderElection.rule must be one of {ELECTION_RULES}, got {self.rule!r}")
        object.__setattr__(self, "timeout", positive("LeaderElection.timeout", self.timeout))


class Supervisor:
    """Watches the leader of a running formation and elects a new one (module docstring).

    Parameters
    ----------
    settings : :class:`LeaderElection`;  dt : control period [s]
    agents : the fleet's agents (0 = the original leader);  guidances : the followers' guidances (slot order)
    input_faults : per agent, a boolean (K+1,) array: an actuator fault is active at t_k
    any_fault : per agent, a boolean (K+1,) array: an actuator or measurement fault is active at t_k (the
        leader-link faults of the ``'prediction'`` stage do not make a follower unhealthy)
    promote : callback ``promote(j)`` that turns follower slot j into the leader (the engine's)
    """

    def __init__(self, settings: LeaderElection, dt: float, agents: list, guidances: list,
                 input_faults: list[np.ndarray], any_fault: list[np.ndarray], promote) -> None:
        self.settings, self.dt, self.agents, self.guidances = settings, dt, agents, guidances
        self.input_faults, self.any_fault, self.promote = input_faults, any_fault, promote
        self.leader = 0
        self.unhealthy_steps = 0
        self.no_candidate = False
        self.last_heard = np.array(agents[0].feedback[POSITION], dtype=float)
        self.elections: list[dict] = []
        self.leader_index = np.zeros(len(input_faults[0]), dtype=np.int64)

    def after_period(self, k: int) -> None:
        """Judge the leader's health at t_k and hold an election if it has been lost (applies from k+1)."""
        self.leader_index[k + 1:] = self.leader
        if self.elections:
            return
        receivers = [g for g in self.guidances if g.use_prediction]
        failed = bool(self.input_faults[0][k])
        link_down = bool(receivers) and not any(g.link_ok for g in receivers)
        if not (failed or link_down):
            self.unhealthy_steps = 0
            self.last_heard = np.array(self.agents[0].feedback[POSITION], dtype=float)
            return
        self.unhealthy_steps += 1
        if self.unhealthy_steps * self.dt < self.settings.timeout - 1e-9:
            return
        healthy = [j for j in range(len(self.guidances)) if not self.any_fault[j + 1][k]]
        if not healthy:
            if not self.no_candidate:
                log.warning("leader lost at t = %.3f s but no healthy follower to elect", (k + 1) * self.dt)
            self.no_candidate = True
            return
        if self.settings.rule == "closest":
            dist = [np.linalg.norm(self.agents[j + 1].feedback[POSITION] - self.last_heard) for j in healthy]
            new = healthy[int(np.argmin(dist))]
        else:
            new = healthy[0]
        t = (k + 1) * self.dt
        self.elections.append({"t": t, "lost": self.agents[0].name, "elected": self.agents[new + 1].name,
                               "cause": "leader failure" if failed else "link loss"})
        log.info("t = %.3f s: leader %s lost (%s), %s elected", t, self.agents[0].name,
                 self.elections[-1]["cause"], self.agents[new + 1].name)
        self.promote(new, t)
        self.leader = new + 1
        self.leader_index[k + 1:] = self.leader
