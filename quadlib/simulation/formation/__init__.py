"""Multi-agent leader-follower simulation of thesis chapter 5: one leader, any number of followers.

:class:`FormationScenario` (:mod:`.scenario`) describes a run (agents, formation, controller per agent, follower
reference mode, EKF on/off, noise, seed, duration, control period); :func:`run_formation` (:mod:`.engine`)
simulates it and returns a :class:`FormationResult` (:mod:`.result`) that saves to and loads from ONE ``.npz``
file without re-simulating.  The followers' guidance and PD are in :mod:`.followers`.

Every quadrotor is an :class:`quadlib.simulation.agent.Agent` (the same agent and step as a single-vehicle run);
per control period ``k`` (time ``t_k = k dt``) every agent senses (step 1), then the leader acts and, after it,
each follower in order (step 2; the current leader first, also after an election):

1. measures ``z = h_mes(x) + v`` (when a noise model is given) and, with the estimator on, its own EKF fuses
   it; the FEEDBACK state of an agent is its EKF estimate (estimator on) or its true state;
2. acts on its feedback:
   * the leader: cascade PD (4.1)-(4.13) on the reference, or NMPC (``NMPCController``) on the reference
     sampled over the horizon; an NMPC leader's predicted states P_{L,X}(k) (5.60) are its broadcast;
   * a follower: its guidance first builds the formation reference from the leader's and its own FEEDBACK
     states -- PD follower: the Lyapunov controller (5.25) gives body-frame velocity references, tracked by
     the follower PD (5.30)-(5.41) at the leader's altitude; NMPC follower: a full reference horizon
     (5.60)-(5.64) built from P_{L,X}(k) (``'prediction'``, the thesis's scheme; the leader's prediction at
     the same instant k is used, i.e. communication is taken as instantaneous) or from the leader's current
     state held constant (``'naive'``), tracked by an ``NMPCController``; all followers' references are built
     in one batched call (the numbers of building them one by one, tested);
3. all plants move one period (RK4 sub-steps; identical agents, so one batched call);
4. process noise is added per agent, and each EKF predicts with its agent's command.

Random numbers: ONE ``numpy.random.default_rng(seed)`` per run, from which one independent child stream per
agent (leader first, then the followers in order) is spawned with ``Generator.spawn``; an agent's
measurement and process noise are drawn from its own stream only.

Faults (:mod:`quadlib.simulation.faults`, ``FormationScenario.faults``) act inside this loop, per agent: measurement
faults on z before the EKF update (step 1), a :class:`quadlib.simulation.faults.PredictionLoss` replaces
P_{L,X}(k) by the naive prediction for the NMPC followers it hits (step 2), actuator faults sit between each
agent's command and its plant (step 3; the EKFs predict with the commands).  They draw no random numbers.

Beyond the thesis (issue 15): the offsets may follow a shape schedule (every follower's reference uses
lambda^d(t) and its rate, :class:`~quadlib.simulation.formation.followers.FormationSlots`); NMPC followers with
``follower_nmpc.avoidance`` keep a minimum distance to the other agents' plans of the previous period
(:class:`~quadlib.simulation.formation.followers.NeighbourBoard`, refreshed after every period); with
``election`` a lost leader is replaced by a follower (:mod:`.election`, judged after every period).  The
runs of notebook 08 are built by :mod:`.swarm`.

Choices (documented here, surfaced in the report): all agents share one control period ``dt`` (NMPC and EKF
settings must use the same ``dt``); every EKF starts at its agent's true initial state (the thesis's
P_0 = 0.001 I says the initial state is known); in ``'prediction'`` mode the first row of P_{L,X}(k) is
replaced by the leader's feedback state (it equals it up to the NLP's constraint tolerance); the recorded
follower reference ``x_ref`` is row 0 of its reference horizon (for PD followers: the instantaneous
formation reference, positions by (5.64) and velocities by (5.25)).
"""
from quadlib.simulation.formation.election import ELECTION_RULES, LeaderElection
from quadlib.simulation.formation.engine import recorded_bytes, run_formation
from quadlib.simulation.formation.result import NOT_NMPC, FormationResult, desired_positions
from quadlib.simulation.formation.scenario import CONTROLLERS, REFERENCE_MODES, AgentSpec, FormationScenario

__all__ = ["AgentSpec", "CONTROLLERS", "ELECTION_RULES", "FormationResult", "FormationScenario", "LeaderElection",
           "NOT_NMPC", "REFERENCE_MODES", "desired_positions", "recorded_bytes", "run_formation"]
