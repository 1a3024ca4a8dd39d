"""``sb3_tdmpc.compare`` on hand-made run folders (no training): the band, the plot and results.md."""

import numpy as np
import pytest

from sb3_tdmpc.compare import Curves, confidence_band, draw_curves, format_cell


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


def test_plot_marks_a_single_evaluation_and_draws_each_run():
    one_eval = Curves("sac", np.array([1000]), np.array([[-300.0], [-500.0]]))
    three_scores = np.array([[-900.0, -200.0, -150.0], [-1100.0, -400.0, -160.0]])
    three_evals = Curves("tdmpc2", np.array([1000, 2000, 3000]), three_scores)
    ax = draw_curves([one_eval, three_evals], [], "Pendulum-v1", "Episode return").axes[0]
    lines = ax.get_lines()
    assert [line.get_label() for line in lines if not line.get_label().startswith("_")] == ["sac (n=2)", "tdmpc2 (n=2)"]
    # a line through one point draws nothing: only its marker shows it
    assert all(line.get_marker() not in ("None", "", " ", None) for line in lines)
    one_eval_lines = [line for line in lines if len(line.get_xdata()) == 1]
    assert sorted(float(line.get_ydata()[0]) for line in one_eval_lines) == [-500.0, -400.0, -300.0]  # 2 runs and mean
    unlabelled = [line for line in lines if line.get_label().startswith("_")]
    assert [line.get_ydata().tolist() for line in unlabelled if len(line.get_xdata()) == 3] == three_scores.tolist()
    assert "clipped to the lowest and highest run" in " ".join(ax.get_legend().get_title().get_text().split())
