"""Success-rate intervals: the Wilson score interval against a brute-force inversion of its test."""

from __future__ import annotations

import numpy as np
import pytest

from lift3dvla.evaluation import EpisodeResult, summarize, wilson_interval


@pytest.mark.parametrize("successes,trials", [(0, 50), (3, 50), (25, 50), (49, 50), (50, 50), (1, 1), (7, 20)])
def test_wilson_interval_is_the_set_of_rates_its_score_test_accepts(successes, trials):
    grid = np.linspace(0, 1, 200_001)
    rate = successes / trials
    accepted = grid[np.abs(rate - grid) <= 1.96 * np.sqrt(grid * (1 - grid) / trials)]
    low, high = wilson_interval(successes, trials)
    assert low == pytest.approx(accepted.min(), abs=1e-5) and high == pytest.approx(accepted.max(), abs=1e-5)
    assert low <= rate <= high


def test_wilson_interval_narrows_with_more_trials_and_refuses_nonsense():
    assert np.diff(wilson_interval(30, 50)) > np.diff(wilson_interval(300, 500))
    for successes, trials in [(3, 0), (-1, 5), (6, 5)]:
        with pytest.raises(ValueError, match="successes"):
            wilson_interval(successes, trials)


def test_summarize_reports_successes_and_their_interval_per_task():
    results = [EpisodeResult("reach", 100_000 + i, i < 3, None, 0.0, 10) for i in range(10)]
    row = summarize(results, [0], 10)["per_task"]["reach"]
    assert row["successes"] == 3 and row["episodes"] == 10
    assert row["wilson_95"] == pytest.approx(list(wilson_interval(3, 10)))
