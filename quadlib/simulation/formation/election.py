"""Leader loss and election (beyond the thesis, issue 15): when the leader is lost, a follower takes its place and
the formation re-forms around it -- as often as leaders are lost.

When is the leader lost?  At every control period k the supervisor (run by the engine after the period) asks of
the CURRENT leader (the original one, or the follower elected last):

* has it failed itself?  An actuator fault (a fault of the ``'input'`` stage, e.g.
  :class:`quadlib.simulation.faults.ThrustLoss`, :class:`~quadlib.simulation.faults.StuckActuator`) active on
  it at t_k counts as a failure reported by its on-board health monitor;
* did its broadcast reach anybody?  When the followers that still follow receive the leader's prediction (NMPC
  followers in ``'prediction'`` mode, an NMPC leader), the link is down at t_k when none of them received it.

Which links can fail?  The fault schedule's link faults (:class:`quadlib.simulation.faults.LinkLoss`,
:class:`~quadlib.simulation.faults.PredictionLoss`) describe the ORIGINAL leader's broadcast to each follower:
``agent=None`` is the original leader's transmitter, ``agent='F2'`` its link to F2.  An elected leader's
broadcast travels on new links that no fault of the schedule hits, so an elected leader is lost only by its own
actuator faults (the link test above is applied to it all the same and, in this fault model, always passes).
The faults of the original leader's links stop acting -- and stop being flagged
(:func:`flags_after_elections`) -- from the first election on, since nobody listens on them any more.

The leader is declared lost after ``timeout`` [s] of consecutive periods with a failure or a link down (a
single lost broadcast is not a leader loss).  Then the rule of :class:`LeaderElection` elects a new leader among
the candidates: the followers never lost as leaders that are healthy at t_k (no actuator or measurement fault
active on them; a lost link to the leader does not count):

* ``'lowest_index'`` -- the first of them in the scenario's order (a fixed succession, F1 before F2, ...);
* ``'closest'`` -- the one closest to the lost leader's last position heard while it was healthy (ties: the
  lowest index).

The new leader takes over the mission: it flies its lost leader's reference translated by its own slot at that
instant (no jump; the original mission reference plus a constant shift), with its own controller (an NMPC agent
keeps its NMPC and warm start; a PD agent gets the cascade PD of a PD leader with ``leader_gains``).  The
remaining followers re-form around it: follower j flies lambda_j^d(t) - lambda_a^d(t) from the new leader a
(:class:`~quadlib.simulation.formation.followers.FormationSlots`, the original shape's slots), and, in
``'prediction'`` mode, builds its reference horizon from the new leader's prediction (when it has one).  A lost
leader stays in the simulation (it is still an obstacle for the avoiding NMPCs), keeps flying its own reference
and has no slot any more (its rows of ``desired_offsets`` and ``formation_error`` are NaN).

No candidate left (every other follower lost or faulty at t_k): no election; the lost leader stays the leader
the followers follow, the supervisor logs a warning (once per loss), tries again every period (a follower whose
fault ends becomes a candidate; a leader whose fault ends first leads on) and counts those periods in the lost
leader's counter ``election_no_candidate_steps``.

Each election is recorded (time, old and new leader, cause) in ``FormationResult.elections`` and the current
leader per sample in ``FormationResult.leader_index``.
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
#: Counter (per agent) of the periods it was lost as leader with no candidate to replace it.
NO_CANDIDATE_COUNTER = "election_no_candidate_steps"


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
    """Watches the current leader of a running formation and elects a new one each time it is lost (module
    docstring).

    Parameters
    ----------
    settings : :class:`LeaderElection`;  dt : control period [s]
    agents : the fleet's agents (0 = the original leader);  guidances : the followers' guidances (slot order)
    input_faults : per agent, a boolean (K+1,) array: an actuator fault is active at t_k
    any_fault : per agent, a boolean (K+1,) array: an actuator or measurement fault is active at t_k (the
        leader-link faults of the ``'prediction'`` stage do not make a follower unhealthy)
    promote : callback ``promote(j, t)`` that turns follower slot j into the leader at t [s] (the engine's)
    """

    def __init__(self, settings: LeaderElection, dt: float, agents: list, guidances: list,
                 input_faults: list[np.ndarray], any_fault: list[np.ndarray], promote) -> None:
        self.settings, self.dt, self.agents, self.guidances = settings, dt, agents, guidances
        self.input_faults, self.any_fault, self.promote = input_faults, any_fault, promote
        self.leader = 0
        self.lost: list[int] = []                      # agents lost as leaders, in order
        self.unhealthy_steps = 0
        self.no_candidate_steps = {a.name: 0 for a in agents}
        self.warned = False                            # this loss has been reported without a candidate
        self.last_heard = self._position(0)
        self.elections: list[dict] = []
        self.leader_index = np.zeros(len(input_faults[0]), dtype=np.int64)

    def _position(self, i: int) -> np.ndarray:
        return np.array(self.agents[i].feedback[POSITION], dtype=float)

    def _link_down(self) -> bool:
        """No follower still following that listens to the leader's broadcast received it this period."""
        receivers = [g for g in self.guidances if g.use_prediction and self.agents[g.index].guidance is g]
        return bool(receivers) and not any(g.link_ok for g in receivers)

    def candidates(self, k: int) -> list[int]:
        """Agents (fleet indices) that may be elected at t_k: followers never lost, not leading, healthy."""
        return [i for i in range(1, len(self.agents))
                if i != self.leader and i not in self.lost and not self.any_fault[i][k]]

    def after_period(self, k: int) -> None:
        """Judge the current leader's health at t_k and hold an election if it has been lost (applies from k+1)."""
        self.leader_index[k + 1:] = self.leader
        failed = bool(self.input_faults[self.leader][k])
        link_down = self._link_down()
        if not (failed or link_down):
            self.unhealthy_steps, self.warned = 0, False
            self.last_heard = self._position(self.leader)
            return
        self.unhealthy_steps += 1
        if self.unhealthy_steps * self.dt < self.settings.timeout - 1e-9:
            return
        old = self.agents[self.leader].name
        healthy = self.candidates(k)
        if not healthy:
            if not self.warned:
                self.warned = True
                log.warning("t = %.3f s: leader %s lost but no healthy follower left to elect; it stays the "
                            "leader, elections retried every period", (k + 1) * self.dt, old)
            self.no_candidate_steps[old] += 1
            return
        if self.settings.rule == "closest":
            new = healthy[int(np.argmin([np.linalg.norm(self._position(i) - self.last_heard) for i in healthy]))]
        else:
            new = healthy[0]
        t = (k + 1) * self.dt
        self.elections.append({"t": t, "lost": old, "elected": self.agents[new].name,
                               "cause": "leader failure" if failed else "link loss"})
        log.info("t = %.3f s: leader %s lost (%s), %s elected", t, old, self.elections[-1]["cause"],
                 self.agents[new].name)
        self.promote(new - 1, t)
        self.lost.append(self.leader)
        self.leader, self.unhealthy_steps, self.warned = new, 0, False
        self.last_heard = self._position(new)
        self.leader_index[k + 1:] = new


def lost_leaders(leader_index: np.ndarray, n_agents: int) -> np.ndarray:
    """Boolean (K+1, n_agents): agent i led before t_k and no longer leads at t_k (it has no slot any more)."""
    leads = np.asarray(leader_index)[:, None] == np.arange(n_agents)
    return np.logical_or.accumulate(leads, axis=0) & ~leads


def flags_after_elections(fault_flags: dict[str, np.ndarray], link_kinds, leader_index: np.ndarray | None) -> dict:
    """The run's per-kind (K+1, n) fault flags with the original leader's link faults (``link_kinds``, the
    ``'prediction'`` stage) cleared where the original leader no longer leads: those links are not listened to
    any more (module docstring), so nothing is lost on them."""
    if leader_index is None:
        return fault_flags
    original_leads = (np.asarray(leader_index) == 0)[:, None]
    return {kind: flags & original_leads if kind in link_kinds else flags for kind, flags in fault_flags.items()}
