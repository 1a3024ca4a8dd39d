"""``sb3_tdmpc.compare`` on hand-made run folders (no training): the band, the plot and results.md."""

import numpy as np
import pytest

from sb3_tdmpc.compare import confidence_band, format_cell


def test_band_stays_within_the_runs():
    # Two runs far apart: the 95% t-interval of their mean (t = 12.7) would reach about ±1270 around -500.
    scores = np.array([[-600.0, -1000.0, -10.0], [-400.0, 0.0, -10.0]])
    mean, lower, upper = confidence_band(scores)
    np.testing.assert_allclose(mean, [-500.0, -500.0, -10.0])
    np.testing.assert_allclose(lower, [-600.0, -1000.0, -10.0])
    np.testing.assert_allclose(upper, [-400.0, 0.0, -10.0])
    assert format_cell(scores[:, 1], decimals=1) == "-500.0 [-1000.0, 0.0]"


def test_band_is_the_t_interval_when_the_runs_reach_beyond_it():
    scores = np.array([[0.0], [1.0], [1.0], [1.0], [1.0], [1.0], [1.0], [1.0], [1.0], [2.0]])
    mean, lower, upper = confidence_band(scores)
    half_width = 2.262 * scores.std(ddof=1) / np.sqrt(10)  # t quantile of 9 degrees of freedom
    assert lower[0] > 0.0 and upper[0] < 2.0
    np.testing.assert_allclose([lower[0], mean[0], upper[0]], [1.0 - half_width, 1.0, 1.0 + half_width], rtol=1e-3)


def test_band_of_a_single_run_is_the_run():
    mean, lower, upper = confidence_band(np.array([[3.0, 4.0]]))
    for edge in (mean, lower, upper):
        np.testing.assert_array_equal(edge, [3.0, 4.0])
    assert format_cell(np.array([3.0]), decimals=2) == "3.00 [3.00, 3.00]"


@pytest.mark.parametrize("n_runs", [2, 3, 5])
def test_band_within_min_max_for_random_runs(n_runs: int):
    scores = np.random.default_rng(n_runs).normal(size=(n_runs, 50)) * 100
    mean, lower, upper = confidence_band(scores)
    assert np.all(scores.min(axis=0) <= lower) and np.all(lower <= mean)
    assert np.all(mean <= upper) and np.all(upper <= scores.max(axis=0))
