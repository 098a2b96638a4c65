"""The learning side of A agents: the same code in the in-process engine (A = every agent) and in each
distributed agent process (A = 1, `indices=[i]`).

One tick, two phases; the caller recomputes the swarm table (eq. 3) in between, so every decision
uses Q_sw after this tick's updates:

    changed = learners.observe(obs.distances, obs.inside, obs.nearby, swarm_table)  # eq. 2 updates
    swarm_table[rows] = swarm_aggregate(learners.q_local[:, rows])                # eq. 3
    actions = learners.decide(swarm_table, training=True)                        # epsilon-greedy on Q'

`swarm_table` is (S, 3) when shared or (A, S, 3) with one view per agent. For
aggregation == "independent" the caller passes `learners.q_local` itself: then Q' = Q_i exactly
(the blend returns Q_i where the tables are equal) and eq. 2 is plain Q-learning (eq. 1).

Each agent draws only from its own stream agent_rng(seed, index), exactly two uniforms per
decision tick whatever the branch, and whether a tick is a decision tick depends only on the
agent's own observations: an agent process reproduces the engine's agent bit for bit.

The two phases are loops over agents on scalars (`_observe_agents`, `_decide_agents`), read top to
bottom. An agent process runs them as Python (one agent: ~14 us a tick, a third of the vectorised numpy
they replace); the in-process engine compiles them with numba (`compiled=True`: 8 agents ~14 us instead
of ~70, docs/performance.md), which the world loads anyway. Both give the same bits: IEEE arithmetic in the same order, no
fused operations; tests/test_qrts.py checks them against eqs. 1-2 as core/qrts.py writes them. (A NaN
reading would be passed over by the loop's comparisons where numpy's min/max propagate it; none occurs:
the ray cast gives finite ranges or inf, and the codec refuses NaN.)
"""

from __future__ import annotations

import functools
import math
from typing import Sequence

import numpy as np

from qrts_swarm.core.config import Config
from qrts_swarm.core.reward import case_lookup, case_table
from qrts_swarm.core.state import N_ACTIONS, N_SENSOR_STATES, N_SENSORS, N_STATES, STRAIGHT
from qrts_swarm.core.streams import agent_rng

NO_STATE = -1  # no pending transition / no row changed


class Learners:
    """Q tables, pending transitions, holds and random streams of the agents `indices`.

    Per-agent arrays (A,), updated in place every tick: states (s_t of this tick), rewards (the recorded
    reward), cases (the pose case of this tick), actions (the current action), learning (a Q-learning step
    happened this tick). q_local (A, N_STATES, 3) float64 is updated in place (callers may keep a view).
    compiled: run the two phases compiled (numba; the in-process engine), else as Python.
    """

    def __init__(self, cfg: Config, indices: Sequence[int], seed: int, q_init: np.ndarray | None = None,
                 compiled: bool = False):
        self.cfg = cfg
        self._observe, self._decide = _compiled_kernels() if compiled else (_observe_agents, _decide_agents)
        self._cases = (*case_lookup(), *case_table(cfg.reward))  # the pose-case lookup and its rewards, once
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
        self._changed = np.full(n, NO_STATE, dtype=np.int64)
        self._uniforms = np.zeros((n, 2))  # decide()'s two draws per agent, filled in place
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

    def _views(self, q_swarm: np.ndarray) -> np.ndarray:
        """(V, S, 3): a shared (S, 3) table as one view for every agent (V = 1), else one view per agent."""
        q_swarm = np.asarray(q_swarm, dtype=np.float64)
        if q_swarm.shape not in ((N_STATES, N_ACTIONS), (len(self.indices), N_STATES, N_ACTIONS)):
            raise ValueError(f"swarm table of shape {q_swarm.shape}; expected ({N_STATES}, {N_ACTIONS}) or "
                             f"({len(self.indices)}, {N_STATES}, {N_ACTIONS})")
        return q_swarm[None] if q_swarm.ndim == 2 else q_swarm

    def observe(self, distances: np.ndarray, inside: np.ndarray, nearby: np.ndarray,
                q_swarm: np.ndarray, training: bool = True) -> np.ndarray:
        """Phase 1: state s_t, reward r_t and, at a decision tick, the eq. 2 update of (s, a, r_t, s_t).

        distances (A, 4) m, inside (A,) bool, nearby (A,) bool, q_swarm (S, 3) or (A, S, 3).
        nearby: learning paused, the pending transition dropped (it would span an avoidance
        manoeuvre the agent did not choose), hold reset. Holding (step delay): count down, no
        update, the recorded reward repeats the last decision tick's. training=False: no update.
        Returns the state row each agent updated (A,) int64, -1 where none.
        """
        lr, sensors = self.cfg.learning, self.cfg.sensors
        distances, inside = np.asarray(distances, dtype=np.float64), np.asarray(inside, dtype=bool)
        nearby, n = np.asarray(nearby, dtype=bool), len(self.indices)
        if distances.shape != (n, N_SENSORS) or inside.shape != (n,) or nearby.shape != (n,):
            raise ValueError(f"observe: distances {distances.shape}, inside {inside.shape}, nearby {nearby.shape}; "
                             f"expected ({n}, {N_SENSORS}), ({n},), ({n},)")  # the compiled loop checks no bounds
        self._observe(distances, inside, nearby, self.q_local, self._views(q_swarm), bool(training),
                      sensors.near, sensors.mid, self.cfg.reward.distance_cap, *self._cases,
                      lr.alpha, lr.gamma, lr.beta, self.states, self.rewards, self.cases, self.sees_nothing, self.hold,
                      self.deciding, self.learning, self.pending_state, self.pending_action, self._changed)
        return self._changed.copy()

    def decide(self, q_swarm: np.ndarray, training: bool) -> np.ndarray:
        """Phase 2: actions (A,) int64 (0 right, 1 left, 2 straight) with the updated swarm table.

        At a decision tick: every reading inf and far_away_search -> a random action other than
        the previous one (paper §2.3); else epsilon-greedy on Q'_i(s_t) (eq. 2), ties at random.
        Then (s_t, a) is pending and the action is held step_delay ticks. Other agents keep
        their action (in avoidance the world overrides it).
        """
        lr = self.cfg.learning
        # Two uniforms per deciding agent from its own stream, in agent order (separate Generators cannot be
        # drawn from in one call), written in place: u[:, 0] explore?, u[:, 1] which action.
        for i in self.deciding.nonzero()[0].tolist():
            self.rngs[i].random(out=self._uniform_rows[i])
        self._decide(self.q_local, self._views(q_swarm), self._uniforms, lr.epsilon if training else lr.eval_epsilon,
                     lr.beta, lr.far_away_search, lr.step_delay, self.states, self.sees_nothing, self.hold,
                     self.deciding, self.actions, self.pending_state, self.pending_action)
        return self.actions.copy()


def _observe_agents(distances, inside, nearby, q_local, q_swarm, training, near, mid, cap, cases_lookup, offsets,
                    constant, gain, alpha, gamma, beta, states, rewards, cases, sees_nothing, hold, deciding,
                    learning, pending_state, pending_action, changed):
    """Learners.observe for every agent k, in place. q_swarm (V, S, 3), V = 1 (shared) or A."""
    shared = q_swarm.shape[0] == 1
    for k in range(distances.shape[0]):
        # Table 1 state and the comparisons the pose rules read (core/reward.py: one lookup)
        state, code, seen = 0, 0, False
        for j in range(N_SENSORS):
            d = distances[k, j]
            state = state * N_SENSOR_STATES + 2 - int(d <= mid) - int(d <= near)  # digit s_j - 1
            if math.isfinite(d):
                code |= 1 << j
                seen = True
        d0, d1, d2, d3 = distances[k, 0], distances[k, 1], distances[k, 2], distances[k, 3]
        code |= int(d0 <= d2) << 4 | int(d1 <= d0) << 5 | int(d1 <= d2) << 6
        code |= int(d0 < d2) << 7 | int(d3 < d1) << 8 | int(d3 < d0) << 9 | int(d3 < d2) << 10
        state += int(inside[k]) * N_SENSOR_STATES**N_SENSORS
        case = cases_lookup[offsets[state] + code]
        border = cap  # the nearest border, capped
        for j in range(N_SENSORS):
            if distances[k, j] < border:
                border = distances[k, j]
        r = constant[case] + gain[case] * border
        states[k], cases[k], sees_nothing[k] = state, case, not seen

        # nearby: hold reset; holding: count down; the others decide, and learn what is pending
        if nearby[k]:
            hold[k] = 0
        holding = hold[k] > 0
        if holding:
            hold[k] -= 1
        deciding[k] = not (nearby[k] or holding)
        s = pending_state[k] if deciding[k] and training else NO_STATE
        changed[k], learning[k] = s, s != NO_STATE
        if s != NO_STATE:  # eq. 2 on (s, a, r, state): Q' = beta Q_i + (1 - beta) Q_sw, exactly Q_i where equal
            v, a = 0 if shared else k, pending_action[k]
            mine, swarm = q_local[k, s, a], q_swarm[v, s, a]
            q_sa = mine if mine == swarm else beta * mine + (1.0 - beta) * swarm
            best = 0.0
            for j in range(N_ACTIONS):
                mine, swarm = q_local[k, state, j], q_swarm[v, state, j]
                blended = mine if mine == swarm else beta * mine + (1.0 - beta) * swarm
                if j == 0 or blended > best:
                    best = blended
            q_local[k, s, a] = (1.0 - alpha) * q_sa + alpha * (r + gamma * best)
        if holding:
            r = rewards[k]  # the recorded reward repeats
        else:
            pending_state[k] = NO_STATE  # nearby: dropped; deciding: consumed, decide sets the next one
        rewards[k] = r


def _decide_agents(q_local, q_swarm, uniforms, epsilon, beta, far_away_search, step_delay, states, sees_nothing,
                   hold, deciding, actions, pending_state, pending_action):
    """Learners.decide for every deciding agent k, in place (uniforms (A, 2) drawn for them)."""
    shared = q_swarm.shape[0] == 1
    for k in range(q_local.shape[0]):
        if not deciding[k]:
            continue
        v, s = 0 if shared else k, states[k]
        explore, pick = uniforms[k, 0] < epsilon, uniforms[k, 1]
        blended = np.empty(N_ACTIONS)
        for j in range(N_ACTIONS):  # Q'_i(s_t), eq. 2's blend
            mine, swarm = q_local[k, s, j], q_swarm[v, s, j]
            blended[j] = mine if mine == swarm else beta * mine + (1.0 - beta) * swarm
        top = blended[0]
        for j in range(1, N_ACTIONS):
            if blended[j] > top:
                top = blended[j]
        # the best actions (exploring: every action), and the pick-th of them: one draw picks either way
        n_best = 0
        for j in range(N_ACTIONS):
            n_best += int(explore or blended[j] == top)
        tie = min(int(pick * n_best), n_best - 1)
        chosen, rank = 0, 0
        for j in range(N_ACTIONS):
            if explore or blended[j] == top:
                if rank == tie:
                    chosen = j
                    break
                rank += 1
        if far_away_search and sees_nothing[k]:  # a random action other than the previous one
            chosen = (actions[k] + 1 + min(int(pick * 2), 1)) % N_ACTIONS
        actions[k], pending_state[k], pending_action[k], hold[k] = chosen, s, chosen, step_delay
        deciding[k] = False


@functools.cache
def _compiled_kernels():
    """The two phases compiled (numba, cached on disk): loaded only by a process that asks for them."""
    import numba

    jit = numba.njit(cache=True, nogil=True)
    return jit(_observe_agents), jit(_decide_agents)
