"""The per-step means behind estimates.png (paper Fig. 5): every run counts at every step,
with its latest estimate."""

from __future__ import annotations

import numpy as np

from capframe.plotting import MAX_LINE_POINTS, _mean_by_step
from capframe.trace import Trace


def test_each_step_averages_every_run_with_its_latest_estimate():
    a = Trace([0, 10], [[0.8, 0.8], [0.2, 0.9]])
    b = Trace([0, 5, 20], [[0.8, 0.8], [0.6, 0.7], [0.4, 0.1]])
    steps, means = _mean_by_step([a, b], 10, 2)
    assert steps.tolist() == [0, 5, 10]
    # step 5: a still at its prior, b at its first update; step 10: a updated, b as at 5
    np.testing.assert_allclose(means, [[0.8, 0.8], [0.7, 0.75], [0.4, 0.8]])


def test_long_runs_are_thinned_to_the_line_budget_and_keep_the_ends():
    rng = np.random.default_rng(0)
    runs = [Trace(np.arange(0, 50_000, 3 + i), rng.random((len(range(0, 50_000, 3 + i)), 1)))
            for i in range(3)]
    steps, means = _mean_by_step(runs, 40_000, 1)
    assert len(steps) <= MAX_LINE_POINTS + 1 and steps[0] == 0 and steps[-1] <= 40_000
    assert set(range(0, 101, 3)) <= set(steps.tolist())  # every early record kept
    last = np.mean([r.marginals[np.searchsorted(r.steps, steps[-1], "right") - 1, 0]
                    for r in runs])
    assert means[-1, 0] == last


def test_no_runs_give_empty_lines():
    steps, means = _mean_by_step([], 10, 3)
    assert steps.shape == (0,) and means.shape == (0, 3)
