"""Q-learning (eq. 1) and Q-RTS (eqs. 2-3), vectorised over agents, as the paper writes them.

Eq. 3 here is what the swarm runs (the coordinator, the views of both engines). Eqs. 1-2 here are the
specification: the learners run eq. 2 inside their per-agent loop (core/learner.py, compiled in process),
and tests/test_qrts.py checks that loop against `qrts_update` bit for bit.

Shapes: S states, 3 actions, A agents. q_local (A, S, 3) holds every agent's table Q_i; a swarm
table Q_sw is (S, 3) when all agents share it, or (A, S, 3) when each agent keeps its own view
(p2p, or `independent`, where the caller passes q_local itself so that Q' = Q_i).

    swarm_table = swarm_aggregate(q_local)                     # eq. 3
    refresh_swarm_rows(swarm_table, q_local, rows)             # eq. 3 again on the rows that changed
    qrts_update(q_local, swarm_table, s, a, r, s_next, alpha, gamma, beta)   # eq. 2, in place
    tables = MemberTables(); tables.set_rows("a3", rows, values); tables.refresh()   # eq. 3 over members' rows
"""

from __future__ import annotations

import threading

import numpy as np

from qrts_swarm.core.state import N_ACTIONS, N_STATES

MEMBER_CAPACITY = 8  # arrays over a growing set of members start this wide and double when full


def _bellman(q_sa: np.ndarray, q_next: np.ndarray, r: np.ndarray, alpha: float, gamma: float) -> np.ndarray:
    """(1 - alpha) Q(s,a) + alpha [r + gamma max_a Q(s',a)] for q_sa (K,), q_next (K, 3), r (K,)."""
    return (1.0 - alpha) * q_sa + alpha * (r + gamma * np.maximum.reduce(q_next, axis=1))  # ufunc: no .max wrapper


def _agents(agents: np.ndarray | None, n: int) -> np.ndarray:
    return np.arange(n) if agents is None else np.asarray(agents, dtype=np.int64)


def q_learning_update(q: np.ndarray, s: np.ndarray, a: np.ndarray, r: np.ndarray, s_next: np.ndarray,
                      alpha: float, gamma: float, agents: np.ndarray | None = None) -> np.ndarray:
    """Eq. 1 on tables q (A, S, 3), in place: Q(s,a) <- Q(s,a) + alpha [r + gamma max Q(s',a) - Q(s,a)].

    s, a, r, s_next (K,): one transition for each agent in `agents` (K,) (default all A, K = A).
    Returns the new values (K,).
    """
    agents = _agents(agents, q.shape[0])
    new = _bellman(q[agents, s, a], q[agents, s_next], np.asarray(r, dtype=np.float64), alpha, gamma)
    q[agents, s, a] = new
    return new


def qrts_blend(q_local: np.ndarray, q_swarm: np.ndarray, beta: float) -> np.ndarray:
    """Eq. 2's Q' = beta Q_i + (1 - beta) Q_sw, entry by entry (any broadcastable shapes).

    Where Q_i equals Q_sw, Q' is Q_i exactly (the arithmetic would round it): so one agent, whose
    swarm table is its own, runs exactly plain Q-learning.
    """
    blended = np.asarray(beta * q_local + (1.0 - beta) * q_swarm)
    np.copyto(blended, q_local, where=q_local == q_swarm)  # np.where without a second result array
    return blended


def qrts_update(q_local: np.ndarray, q_swarm: np.ndarray, s: np.ndarray, a: np.ndarray, r: np.ndarray,
                s_next: np.ndarray, alpha: float, gamma: float, beta: float,
                agents: np.ndarray | None = None) -> np.ndarray:
    """Eq. 2 in place: Q_i(s,a) <- (1 - alpha) Q'_i(s,a) + alpha [r + gamma max_a Q'_i(s',a)].

    q_local (A, S, 3); q_swarm (S, 3) shared or (A, S, 3) one view per agent; s, a, r, s_next (K,)
    for the agents `agents` (K,) (default all, K = A). Only rows s and s' of Q' are formed.
    Returns the new values Q_i(s,a) (K,).
    """
    agents = _agents(agents, q_local.shape[0])
    k = len(agents)
    # rows s of every agent, then rows s': one gather per table and one blend for both
    owners, rows = np.concatenate((agents, agents)), np.concatenate((s, s_next))
    swarm_rows = q_swarm.take(rows, axis=0) if q_swarm.ndim == 2 else q_swarm[owners, rows]
    blended = qrts_blend(q_local[owners, rows], swarm_rows, beta)  # (2K, 3)
    new = _bellman(blended[np.arange(k), a], blended[k:], np.asarray(r, dtype=np.float64), alpha, gamma)
    q_local[agents, s, a] = new
    return new


def swarm_aggregate(q_tables: np.ndarray) -> np.ndarray:
    """Eq. 3 over axis 0: entry by entry the signed value of largest magnitude among the tables.

    q_tables (A, ...) -> (...): max_i Q_i if |max| >= |min|, else min_i Q_i. Works on whole
    tables (A, S, 3) or on selected rows (q_tables[:, rows] -> (R, 3)).
    """
    return signed_extreme(np.maximum.reduce(q_tables, axis=0), np.minimum.reduce(q_tables, axis=0))


def signed_extreme(high: np.ndarray, low: np.ndarray) -> np.ndarray:
    """Eq. 3 from the entrywise max and min over the tables: the one of larger magnitude (the max on a tie)."""
    return np.where(np.abs(high) >= np.abs(low), high, low)


def refresh_swarm_rows(view: np.ndarray, tables: np.ndarray, rows: np.ndarray) -> None:
    """Eq. 3 again on the rows that changed, in place: view (S, 3)[rows] <- swarm_aggregate(tables (A, S, 3)[:, rows])."""
    view[rows] = swarm_aggregate(tables.take(rows, axis=1))


class MemberTables:
    """Every member's latest Q table and the swarm table over them, eq. 3 recomputed on the rows that change.

    The same rule as the in-process engine (refresh_swarm_rows), over the rows members sent
    (coordinator, p2p agents) instead of tables in memory. A member joins with a zero table unless one is
    given: a zero table never changes eq. 3's result, so joining alone does not move Q_sw.
    """

    def __init__(self, capacity: int = MEMBER_CAPACITY):
        self.ids: list[str] = []
        self.index: dict[str, int] = {}
        self.tables = np.zeros((capacity, N_STATES, N_ACTIONS))
        # the tick each held row was made at, for newest-row-wins callers (-1: a start or whole table)
        self.stamps = np.full((capacity, N_STATES), -1, dtype=np.int64)
        self.view = np.zeros((N_STATES, N_ACTIONS))
        self._dirty = np.zeros(N_STATES, dtype=bool)
        self.lock = threading.Lock()  # queries read view/tables from Zenoh's thread

    def add(self, member: str, table: np.ndarray | None = None) -> int:
        if member in self.index:
            return self.index[member]
        n = len(self.ids)
        if n == self.tables.shape[0]:  # doubling: n members cost O(n) copies in all
            self.tables = np.concatenate([self.tables, np.zeros_like(self.tables)])
            self.stamps = np.concatenate([self.stamps, np.full_like(self.stamps, -1)])
        self.ids.append(member)
        self.index[member] = n
        if table is not None:
            self.tables[n] = table
            self.view[:] = swarm_aggregate(self.tables[:n + 1])  # a whole table joined: every row may move
        return n

    def set_rows(self, member: str, states: np.ndarray, values: np.ndarray) -> None:
        if states.size:
            i = self.add(member)  # first: add() may reallocate self.tables
            self.tables[i, states] = values
            self._dirty[states] = True

    def put_rows(self, members: np.ndarray, states: np.ndarray, values: np.ndarray) -> None:
        """set_rows for rows of several members at once: members (K,) indices of members already added."""
        self.tables[members, states] = values
        self._dirty[states] = True

    def set_table(self, member: str, table: np.ndarray) -> None:
        """Replace a member's whole table (a re-sync or a rebuild); every row is recomputed at the next refresh."""
        i = self.add(member)  # first: add() may reallocate self.tables
        self.tables[i] = table
        self._dirty[:] = True

    def refresh(self) -> np.ndarray:
        """Recompute the rows set since the last refresh; return them (sorted)."""
        rows = np.flatnonzero(self._dirty)
        if rows.size:
            self._dirty[rows] = False
            refresh_swarm_rows(self.view, self.members(), rows)
        return rows

    def table_of(self, member: str) -> np.ndarray | None:
        i = self.index.get(member)
        return None if i is None else self.tables[i]

    def members(self) -> np.ndarray:
        return self.tables[:len(self.ids)]

    def held_stamps(self) -> np.ndarray:
        """(members, S) the stamps of the rows held, aligned with members()."""
        return self.stamps[:len(self.ids)]
