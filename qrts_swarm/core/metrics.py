"""Metrics of a run: MCR (eq. 4), MATLAB's movmean (§2.6.2), SRP (eq. 5), convergence iteration.

    smoothed = movmean(mcr(rewards), 15_000)     # rewards (T, A)
    convergence_iteration(smoothed)              # int | None
    srp(inside), srp_per_episode(inside, cfg.iterations)
"""

from __future__ import annotations

import numpy as np

CONVERGENCE_TAIL = 0.10  # the plateau is the mean of the last 10 % of the smoothed curve
CONVERGENCE_BAND = 0.05  # converged = within 5 % of the curve's largest departure from the plateau


def movmean(x: np.ndarray, k: int) -> np.ndarray:
    """MATLAB movmean(x, k) along axis 0 with the default 'shrink' endpoints, O(n).

    Odd k: window [i - (k-1)/2, i + (k-1)/2]; even k: [i - k/2, i + k/2 - 1] (centred on the
    current and previous elements). Windows are truncated at the ends and the mean is over the
    elements inside. x (n, ...) -> (n, ...) float64.
    """
    if int(k) != k or k < 1:
        raise ValueError(f"movmean window k must be a positive integer, got {k!r}")
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[0]
    before, after = k // 2, (k - 1) // 2
    idx = np.arange(n)
    lo = np.maximum(idx - before, 0)
    hi = np.minimum(idx + after + 1, n)  # exclusive
    totals = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0)])
    counts = (hi - lo).reshape((n,) + (1,) * (x.ndim - 1))
    return (totals[hi] - totals[lo]) / counts


def mcr(rewards: np.ndarray) -> np.ndarray:
    """Eq. 4, (T,): the mean over agents of the recorded reward, rewards (T, A), every iteration."""
    return np.asarray(rewards, dtype=np.float64).mean(axis=1)


def srp(inside: np.ndarray) -> float:
    """Eq. 5: % of agent-iterations inside the track, inside (T, A) bool (or (T,))."""
    return 100.0 * float(np.mean(inside))


def srp_per_episode(inside: np.ndarray, iterations: int) -> np.ndarray:
    """(E,) eq. 5 over each episode of `iterations` ticks, inside (E * iterations, A) bool."""
    inside = np.asarray(inside)
    if inside.shape[0] % iterations:
        raise ValueError(f"{inside.shape[0]} ticks are not whole episodes of {iterations}")
    episodes = inside.reshape(inside.shape[0] // iterations, -1)
    return 100.0 * episodes.mean(axis=1)


def convergence_iteration(smoothed_mcr: np.ndarray, tail: float = CONVERGENCE_TAIL,
                          band: float = CONVERGENCE_BAND) -> int | None:
    """The first iteration after which the smoothed MCR stays on its final plateau, or None.

    plateau = mean of the last `tail` (10 %) of the curve; departure = max |curve - plateau| over
    the whole curve; the curve converges at the first index t with |curve[t:] - plateau| <=
    band (5 %) * departure. A curve with no departure (flat) converges at 0. If t falls inside
    the tail itself the curve never settled before the plateau window: None (not converged).
    """
    curve = np.asarray(smoothed_mcr, dtype=np.float64)
    n = curve.size
    tail_length = max(1, int(round(tail * n)))
    plateau = curve[n - tail_length:].mean()
    deviation = np.abs(curve - plateau)
    departure = deviation.max()
    if departure == 0.0:
        return 0
    outside = np.flatnonzero(deviation > band * departure)
    first_settled = int(outside[-1]) + 1 if outside.size else 0
    return first_settled if first_settled < n - tail_length else None
