"""MATLAB movmean, MCR (eq. 4), SRP (eq. 5) and the convergence iteration."""

import numpy as np
import pytest

from qrts_swarm.core.metrics import (CONVERGENCE_BAND, CONVERGENCE_RISE, convergence_iteration, final_mcr, settled_iteration, mcr, movmean, srp,
                                     srp_per_episode)

X = [4, 8, 6, -1, -2, -3, -1, 3, 4, 5]


def test_movmean_odd_window_matches_matlab():
    # MATLAB: movmean([4 8 6 -1 -2 -3 -1 3 4 5], 3) = [6 6 4.3333 1 -2 -2 -0.3333 2 4 4.5]
    expected = [6, 6, 13 / 3, 1, -2, -2, -1 / 3, 2, 4, 4.5]
    np.testing.assert_allclose(movmean(X, 3), expected, rtol=1e-14, atol=1e-14)


def test_movmean_even_window_matches_matlab_rule():
    # k = 4: the window of element i is [i-2, i+1] (centred on the current and previous
    # elements), cut at the ends:
    #  i=0 [0,1] (4+8)/2=6         i=1 [0,2] (4+8+6)/3=6        i=2 [0,3] (4+8+6-1)/4=17/4
    #  i=3 [1,4] (8+6-1-2)/4=11/4  i=4 [2,5] (6-1-2-3)/4=0      i=5 [3,6] (-1-2-3-1)/4=-7/4
    #  i=6 [4,7] (-2-3-1+3)/4=-3/4 i=7 [5,8] (-3-1+3+4)/4=3/4   i=8 [6,9] (-1+3+4+5)/4=11/4
    #  i=9 [7,9] (3+4+5)/3=4
    expected = [6, 6, 17 / 4, 11 / 4, 0, -7 / 4, -3 / 4, 3 / 4, 11 / 4, 4]
    np.testing.assert_allclose(movmean(X, 4), expected, rtol=1e-14, atol=1e-14)
    # k = 2: [i-1, i]
    np.testing.assert_allclose(movmean(X, 2), [4, 6, 7, 2.5, -1.5, -2.5, -2, 1, 3.5, 4.5], rtol=1e-14)


def test_movmean_edge_windows():
    np.testing.assert_array_equal(movmean(X, 1), X)
    np.testing.assert_allclose(movmean(X, 100), np.full(10, np.mean(X)), rtol=1e-14)  # one shrunk window
    with pytest.raises(ValueError):
        movmean(X, 0)


@pytest.mark.parametrize("k", [5, 6, 49, 50])
def test_movmean_equals_the_windowed_mean_on_random_data(k):
    x = np.random.default_rng(k).normal(size=(400, 3))
    lo = np.maximum(np.arange(400) - k // 2, 0)
    hi = np.minimum(np.arange(400) + (k - 1) // 2 + 1, 400)
    naive = np.array([x[a:b].mean(axis=0) for a, b in zip(lo, hi)])
    np.testing.assert_allclose(movmean(x, k), naive, rtol=1e-10, atol=1e-12)  # cumulative-sum rounding


def test_mcr_is_the_mean_over_agents_each_iteration():
    rewards = np.array([[1.0, 3.0], [-2.0, 0.0], [0.5, 0.5]])
    np.testing.assert_array_equal(mcr(rewards), [2.0, -1.0, 0.5])


def test_srp_counts_agent_iterations_inside():
    inside = np.array([[True, False], [True, True], [False, False], [True, True]])
    assert srp(inside) == 62.5
    np.testing.assert_array_equal(srp_per_episode(inside, 2), [75.0, 50.0])
    with pytest.raises(ValueError):
        srp_per_episode(inside, 3)


def _approach(n=10_000, tau=1000.0, start=-3.0, plateau=1.5):
    t = np.arange(n)
    return plateau - (plateau - start) * np.exp(-t / tau)


def test_settling_of_an_exponential_approach():
    tau = 1000.0
    got = settled_iteration(_approach(tau=tau))
    # |c - plateau| = D exp(-t/tau) <= band * D  <=>  t >= tau ln(1/band), up to the 1e-4 D by which
    # the tail mean sits below the asymptote (a shift of ~tau * 1e-4 / band = 2 iterations)
    assert abs(got - tau * np.log(1 / CONVERGENCE_BAND)) <= 5


def test_settling_is_invariant_to_offset_and_scale():
    curve = _approach()
    assert settled_iteration(3.0 * curve - 7.0) == settled_iteration(curve)
    assert settled_iteration(-curve) == settled_iteration(curve)  # a falling curve too


def test_settling_of_a_noisy_smoothed_curve_lands_near_the_noiseless_one():
    rng = np.random.default_rng(0)
    n, tau = 200_000, 20_000.0
    noiseless = _approach(n=n, tau=tau)
    got = settled_iteration(movmean(noiseless + rng.normal(0, 1.0, n), 15_000))
    # smoothing shifts the answer (the shrunk first windows lower the departure); the noise left
    # after smoothing (sigma / sqrt(k) = 0.008, peaks ~0.02) moves it by at most ~0.02 over the
    # slope at the crossing (band * departure / tau = 0.19 / tau per iteration): ~0.1 tau
    assert abs(got - settled_iteration(movmean(noiseless, 15_000))) < 0.1 * tau


def test_curves_that_never_settle_are_not_converged():
    assert settled_iteration(np.linspace(0, 1, 1000)) is None  # still rising at the end
    late_drop = _approach()
    late_drop[9500:] -= 2.0  # the plateau is lost in the last 5 %
    assert settled_iteration(late_drop) is None


def test_a_flat_curve_settles_at_once_and_a_late_dip_delays_settling():
    assert settled_iteration(np.full(500, 2.0)) == 0
    curve = _approach()
    dipped = curve.copy()
    dipped[6000:6100] -= 4.0  # a transient (e.g. the track moved) after the first convergence
    assert settled_iteration(curve) < 6000
    assert settled_iteration(dipped) == 6100


def test_rise_rule_of_an_exponential_approach():
    # MCR_0 = c(k/2); the 90 % level is reached where exp(-t/tau) = 0.1 exp(-(k/2)/tau), i.e. at
    # t = k/2 + tau ln 10 (up to the tail mean sitting 1e-4 below the asymptote)
    tau, window = 1000.0, 200
    got = convergence_iteration(_approach(tau=tau), window)
    assert abs(got - (window // 2 + tau * np.log(1 / (1 - CONVERGENCE_RISE)))) <= 3


def test_rise_rule_ignores_noise_on_the_plateau_where_settling_does_not():
    rng = np.random.default_rng(1)
    n, tau, window = 200_000, 10_000.0, 15_000
    curve = movmean(_approach(n=n, tau=tau) + rng.normal(0, 1.0, n), window)
    curve[150_000:] += 0.3 * np.sin(np.arange(n - 150_000) / 3000.0)  # a late swing on the plateau
    got = convergence_iteration(curve, window)
    assert window // 2 < got < window // 2 + 4 * tau
    assert settled_iteration(curve) is None or settled_iteration(curve) > 150_000


def test_rise_rule_has_no_answer_without_a_rise():
    assert convergence_iteration(np.linspace(1, 0, 1000), 10) is None  # falling
    assert convergence_iteration(np.full(1000, 2.0), 10) is None  # flat
    assert convergence_iteration(_approach(n=100), 400) is None  # shorter than one window


def test_final_mcr_is_the_mean_of_the_last_window():
    curve = np.arange(10.0)
    assert final_mcr(curve, 4) == pytest.approx(7.5)
    assert final_mcr(curve, 50) == pytest.approx(4.5)
    assert final_mcr(np.zeros(0), 4) is None
