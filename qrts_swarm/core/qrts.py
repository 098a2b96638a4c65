"""Q-learning (eq. 1) and Q-RTS (eqs. 2-3), vectorised over agents: the one place this math lives.

Shapes: S states, 3 actions, A agents. q_local (A, S, 3) holds every agent's table Q_i; a swarm
table Q_sw is (S, 3) when all agents share it, or (A, S, 3) when each agent keeps its own view
(p2p, or `independent`, where the caller passes q_local itself so that Q' = Q_i).

    swarm_table = swarm_aggregate(q_local)                     # eq. 3
    qrts_update(q_local, swarm_table, s, a, r, s_next, alpha, gamma, beta)   # eq. 2, in place
"""

from __future__ import annotations

import numpy as np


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
    high, low = np.maximum.reduce(q_tables, axis=0), np.minimum.reduce(q_tables, axis=0)
    return np.where(np.abs(high) >= np.abs(low), high, low)
