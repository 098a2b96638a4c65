"""The learning side of A agents, vectorised over agents: the same code in the in-process engine
(A = every agent) and in each distributed agent process (A = 1, `indices=[i]`).

One tick, two phases; the caller recomputes the swarm table (eq. 3) in between, so every decision
uses Q_sw after this tick's updates:

    changed = learners.observe(obs.distances, obs.inside, obs.nearby, swarm_table)  # eq. 2 updates
    swarm_table[rows] = swarm_aggregate(learners.q_local[:, rows])                # eq. 3
    actions = learners.decide(swarm_table, training=True)                        # epsilon-greedy on Q'

`swarm_table` is (S, 3) when shared or (A, S, 3) with one view per agent. For
aggregation == "independent" the caller passes `learners.q_local` itself: then Q' = Q_i exactly
(qrts_blend returns Q_i where the tables are equal) and eq. 2 is plain Q-learning (eq. 1).

Each agent draws only from its own stream agent_rng(seed, index), exactly two uniforms per
decision tick whatever the branch, and whether a tick is a decision tick depends only on the
agent's own observations: an agent process reproduces the engine's agent bit for bit.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from qrts_swarm.core.config import Config
from qrts_swarm.core.qrts import qrts_blend, qrts_update
from qrts_swarm.core.reward import reward
from qrts_swarm.core.state import N_ACTIONS, N_STATES, STRAIGHT, encode_state, sensor_states
from qrts_swarm.core.streams import agent_rng

NO_STATE = -1  # no pending transition / no row changed


class Learners:
    """Q tables, pending transitions, holds and random streams of the agents `indices`.

    Per-agent arrays (A,): states (s_t of this tick), rewards (the recorded reward), cases (the
    pose case of this tick), actions (the current action), learning (a Q-learning step happened
    this tick). q_local (A, N_STATES, 3) float64 is updated in place (callers may keep a view).
    """

    def __init__(self, cfg: Config, indices: Sequence[int], seed: int, q_init: np.ndarray | None = None):
        self.cfg = cfg
        self.indices = np.array(list(indices), dtype=np.int64)
        n = len(self.indices)
        self.rngs = [agent_rng(seed, int(i)) for i in self.indices]
        if q_init is None:
            self.q_local = np.zeros((n, N_STATES, N_ACTIONS))
        else:
            q_init = np.asarray(q_init, dtype=np.float64)
            if q_init.shape not in ((N_STATES, N_ACTIONS), (n, N_STATES, N_ACTIONS)):
                raise ValueError(f"q_init has shape {q_init.shape}; expected ({N_STATES}, {N_ACTIONS}) "
                                 f"or ({n}, {N_STATES}, {N_ACTIONS})")
            self.q_local = np.array(np.broadcast_to(q_init, (n, N_STATES, N_ACTIONS)))
        self.states = np.zeros(n, dtype=np.int64)
        self.rewards = np.zeros(n)
        self.cases = np.zeros(n, dtype=np.int8)
        self.actions = np.full(n, STRAIGHT, dtype=np.int64)
        self.learning = np.zeros(n, dtype=bool)
        self.pending_state = np.full(n, NO_STATE, dtype=np.int64)  # s of the transition in flight
        self.pending_action = np.zeros(n, dtype=np.int64)
        self.hold = np.zeros(n, dtype=np.int64)  # ticks left holding the action (step delay)
        self.deciding = np.zeros(n, dtype=bool)  # set by observe, consumed by decide
        self.sees_nothing = np.zeros(n, dtype=bool)  # every reading inf: far-away search
        self._uniforms = np.empty((n, 2))  # decide()'s two draws per agent, filled in place
        self._uniform_rows = list(self._uniforms)  # row views, one per agent (made once, not per tick)

    def reset_episode(self) -> None:
        """A new episode starts at random poses: drop transitions in flight and holds."""
        self.pending_state[:] = NO_STATE
        self.hold[:] = 0
        self.deciding[:] = False
        self.actions[:] = STRAIGHT

    def replace(self, agents: np.ndarray) -> None:
        """Churn: new learners take over `agents` (positions in this object), with empty tables and nothing
        in flight; each keeps drawing from its slot's stream, so both engines stay equal."""
        self.q_local[agents] = 0.0
        self.pending_state[agents] = NO_STATE
        self.hold[agents] = 0
        self.deciding[agents] = False
        self.actions[agents] = STRAIGHT

    def observe(self, distances: np.ndarray, inside: np.ndarray, nearby: np.ndarray,
                q_swarm: np.ndarray, training: bool = True) -> np.ndarray:
        """Phase 1: state s_t, reward r_t and, at a decision tick, the eq. 2 update of (s, a, r_t, s_t).

        distances (A, 4) m, inside (A,) bool, nearby (A,) bool, q_swarm (S, 3) or (A, S, 3).
        nearby: learning paused, the pending transition dropped (it would span an avoidance
        manoeuvre the agent did not choose), hold reset. Holding (step delay): count down, no
        update, the recorded reward repeats the last decision tick's. training=False: no update.
        Returns the state row each agent updated (A,) int64, -1 where none.
        """
        distances = np.asarray(distances, dtype=np.float64)
        nearby = np.asarray(nearby, dtype=bool)
        lr = self.cfg.learning
        self.states = encode_state(sensor_states(distances, self.cfg.sensors), inside)
        r, self.cases = reward(distances, inside, self.cfg.reward, self.cfg.sensors, self.states)
        self.sees_nothing = ~np.logical_or.reduce(np.isfinite(distances), axis=1)  # ufunc: no .any wrapper

        # nearby: hold reset; holding: count down. ~holding are nearby or deciding agents.
        self.hold[nearby] = 0
        holding = self.hold > 0
        self.hold -= holding
        self.deciding = ~(nearby | holding)
        pending = self.pending_state
        # a deciding agent learns its pending transition (none pending: already NO_STATE)
        changed = np.where(self.deciding, pending, NO_STATE) if training else np.full_like(pending, NO_STATE)
        self.learning = changed != NO_STATE

        agents = self.learning.nonzero()[0]
        if agents.size:
            qrts_update(self.q_local, q_swarm, changed[agents], self.pending_action[agents], r[agents],
                        self.states[agents], lr.alpha, lr.gamma, lr.beta, agents=agents)
        pending[~holding] = NO_STATE  # nearby: dropped; deciding: consumed, decide() sets the next one
        np.copyto(r, self.rewards, where=holding)  # holding: the recorded reward repeats
        self.rewards = r
        return changed

    def decide(self, q_swarm: np.ndarray, training: bool) -> np.ndarray:
        """Phase 2: actions (A,) int64 (0 right, 1 left, 2 straight) with the updated swarm table.

        At a decision tick: every reading inf and far_away_search -> a random action other than
        the previous one (paper §2.3); else epsilon-greedy on Q'_i(s_t) (eq. 2), ties at random.
        Then (s_t, a) is pending and the action is held step_delay ticks. Other agents keep
        their action (in avoidance the world overrides it).
        """
        agents = self.deciding.nonzero()[0]
        if agents.size == 0:
            return self.actions.copy()
        lr = self.cfg.learning
        epsilon = lr.epsilon if training else lr.eval_epsilon
        # Two uniforms per deciding agent from its own stream: u[:, 0] explore?, u[:, 1] which action.
        # One call per agent (separate Generators cannot be drawn from in one call), in agent order,
        # written in place into preallocated rows.
        for i in agents.tolist():
            self.rngs[i].random(out=self._uniform_rows[i])
        u = self._uniforms.take(agents, axis=0)
        pick = u[:, 1]
        s = self.states[agents]
        swarm_rows = q_swarm.take(s, axis=0) if q_swarm.ndim == 2 else q_swarm[agents, s]
        q_rows = qrts_blend(self.q_local[agents, s], swarm_rows, lr.beta)  # (K, 3) Q'_i(s_t)

        best = q_rows == np.maximum.reduce(q_rows, axis=1, keepdims=True)
        # exploring: every action counts as best, so the same draw picks one uniformly
        best |= (u[:, 0] < epsilon)[:, None]
        # ranks[:, k]: best actions among 0..k, the last column counts them all (cumsum, minus its wrapper)
        ranks = np.add.accumulate(best, axis=1, dtype=np.int64)
        n_best = ranks[:, -1]
        tie_pick = np.minimum((pick * n_best).astype(np.int64), n_best - 1)
        chosen = (ranks > tie_pick[:, None]).argmax(axis=1)  # the tie_pick-th best action
        far_away = self.sees_nothing[agents]
        if lr.far_away_search and np.count_nonzero(far_away):  # count_nonzero: .any() without its wrapper
            previous = self.actions[agents]
            other = (previous + 1 + np.minimum((pick * 2).astype(np.int64), 1)) % N_ACTIONS
            chosen = np.where(far_away, other, chosen)

        self.actions[agents] = chosen
        self.pending_state[agents] = s
        self.pending_action[agents] = chosen
        self.hold[agents] = lr.step_delay
        self.deciding.fill(False)
        return self.actions.copy()
