"""Metrics of a run: MCR (eq. 4), MATLAB's movmean (§2.6.2), SRP (eq. 5), two convergence rules.

    curve = mcr(rewards)                         # rewards (T, A) -> (T,)
    smoothed = movmean(curve, 15_000)
    convergence_iteration(smoothed, 15_000)      # int | None: 90 % of the rise (the study's rule)
    settled_iteration(smoothed)                  # int | None: stays on the final plateau (the older rule)
    final_mcr(curve, 15_000)                     # mean MCR of the last window: `mcr_final` everywhere
    smoothed, figures = curve_figures(curve, 15_000)   # all three, as summary.json and the experiments report them
    srp(inside), srp_per_episode(inside, cfg.iterations)
"""

from __future__ import annotations

import numpy as np

CONVERGENCE_TAIL = 0.10  # the plateau is the mean of the last 10 % of the smoothed curve
CONVERGENCE_BAND = 0.05  # settled = within 5 % of the curve's largest departure from the plateau
CONVERGENCE_RISE = 0.90  # converged = the smoothed MCR has made 90 % of its rise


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


def final_mcr(curve: np.ndarray, window: int) -> float | None:
    """`mcr_final`: the mean of the raw MCR (eq. 4) over the last `window` iterations (None if empty)."""
    tail = np.asarray(curve, dtype=np.float64)[-int(window):]
    return float(tail.mean()) if tail.size else None


def convergence_iteration(smoothed_mcr: np.ndarray, window: int, tail: float = CONVERGENCE_TAIL,
                          rise: float = CONVERGENCE_RISE) -> int | None:
    """The first iteration at which the smoothed MCR has made `rise` (90 %) of its rise, or None.

    Declared before the study's data (issue 12): MCR_0 = the smoothed value at the first full
    movmean window (index window // 2), MCR_end = the mean of the last `tail` (10 %) of the
    smoothed curve; converged at the first t >= window // 2 with
    MCR(t) >= MCR_0 + rise * (MCR_end - MCR_0). A curve that does not rise (MCR_end <= MCR_0), or
    is shorter than one window, has no convergence iteration: None. Robust to noise on the
    plateau, unlike settled_iteration, because it asks when the curve first gets there, not
    whether it stays.
    """
    curve = np.asarray(smoothed_mcr, dtype=np.float64)
    n, start = curve.size, int(window) // 2
    if start >= n:
        return None
    start_value = curve[start]
    end_value = curve[n - max(1, int(round(tail * n))):].mean()
    if not end_value > start_value:
        return None
    reached = np.flatnonzero(curve[start:] >= start_value + rise * (end_value - start_value))
    return start + int(reached[0]) if reached.size else None


def settled_iteration(smoothed_mcr: np.ndarray, tail: float = CONVERGENCE_TAIL,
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


def curve_figures(curve: np.ndarray, window: int) -> tuple[np.ndarray, dict]:
    """The smoothed MCR and the figures every run reports from it: `mcr_final`, `convergence_iteration`
    (90 % of the rise) and `convergence_iteration_settled` (None for an empty run)."""
    curve = np.asarray(curve, dtype=np.float64)
    smoothed = movmean(curve, window)
    empty = curve.size == 0
    return smoothed, {"mcr_final": final_mcr(curve, window),
                      "convergence_iteration": None if empty else convergence_iteration(smoothed, window),
                      "convergence_iteration_settled": None if empty else settled_iteration(smoothed)}
