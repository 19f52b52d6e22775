"""capframe.results.convergence: how often and how fast the thresholded estimate is right."""

from __future__ import annotations

import pytest

from capframe.capabilities import CapabilitySpace
from capframe.results import (
    capability_markdown,
    convergence,
    convergence_markdown,
    run_convergence,
)

SPACE = CapabilitySpace(("fast", "open"))  # combinations: none, fast, open, fast+open


def seq(*rows):
    return [(step, tuple(m)) for step, m in rows]


def test_a_run_that_turns_right_wrong_and_right_again():
    # person "fast" (index 1): right means P(fast) >= 0.5 and P(open) < 0.5
    s = seq((0, (0.8, 0.8)), (10, (0.9, 0.3)), (20, (0.4, 0.3)), (30, (0.6, 0.2)),
            (40, (0.7, 0.1)))
    r = run_convergence(s, SPACE.combination_index("fast"), 0.5)
    assert r["right_at_end"] and r["first_right"] == 10 and r["right_for_good"] == 30
    assert r["fraction_right"] == pytest.approx(3 / 5)
    assert r["capability_right_for_good"] == [30, 10]
    assert r["final_step"] == 40


def test_a_run_wrong_at_the_end_is_never_right_for_good():
    s = seq((0, (0.8, 0.8)), (10, (0.9, 0.3)), (20, (0.9, 0.6)))
    r = run_convergence(s, SPACE.combination_index("fast"), 0.5)
    assert not r["right_at_end"] and r["right_for_good"] is None and r["first_right"] == 10
    assert r["capability_right_for_good"] == [0, None]


def test_right_from_the_prior_on_counts_as_step_0():
    s = seq((0, (0.8, 0.8)), (10, (0.9, 0.7)))
    assert run_convergence(s, 3, 0.5)["right_for_good"] == 0


def test_the_threshold_is_inclusive():
    s = seq((0, (0.5, 0.2)),)
    assert run_convergence(s, SPACE.combination_index("fast"), 0.5)["right_at_end"]


def test_table_over_trials_and_the_episode_conversion():
    right_late = seq((0, (0.8, 0.8)), (50, (0.8, 0.8)), (100, (0.1, 0.8)), (200, (0.1, 0.9)))
    right_early = seq((0, (0.8, 0.8)), (50, (0.2, 0.9)), (100, (0.1, 0.8)), (200, (0.1, 0.9)))
    wrong = seq((0, (0.8, 0.8)), (200, (0.8, 0.9)))
    est = {"rlc": {(0, "open"): right_late, (1, "open"): right_early, (2, "open"): wrong,
                   (0, "fast+open"): wrong}}
    table = convergence(est, SPACE, 0.5, episodes=20)["rlc"]
    assert list(table) == ["open", "fast+open"]  # combination order
    e = table["open"]
    assert e["runs"] == 3
    assert e["right_at_end"] == pytest.approx(2 / 3)
    assert e["median_steps"] == pytest.approx(75.0)   # 100 and 50
    assert e["mean_steps"] == pytest.approx(75.0)
    assert e["median_first_right"] == pytest.approx(75.0)
    assert e["capability_right_at_end"] == {"fast": pytest.approx(2 / 3), "open": 1.0}
    # 200 pairs over 20 episodes: 10 pairs an episode -> 10 and 5 episodes
    assert e["median_episodes"] == pytest.approx(7.5)
    assert table["fast+open"]["right_at_end"] == 1.0
    assert table["fast+open"]["median_steps"] == 0.0
    # per capability: fast right for good at 100 and 50 (median 75), open from the prior on
    assert e["capability_median_steps"] == {"fast": 75.0, "open": 0.0}
    assert capability_markdown(table, SPACE).splitlines()[2] == \
        "| open | 0.67 in 75 | 1.00 in 0 |"
    md = convergence_markdown(table, SPACE)
    assert md.splitlines()[2].startswith("| open | 0.67 | 75 (7.5) | 75 | ")
    assert len(md.splitlines()) == 4


def test_a_combination_never_right_reads_never():
    est = {"rlc": {(0, "none"): seq((0, (0.8, 0.8)), (10, (0.9, 0.9)))}}
    table = convergence(est, SPACE, 0.5)["rlc"]
    assert table["none"]["median_steps"] is None and "median_episodes" not in table["none"]
    assert "| none | 0.00 | never | never |" in convergence_markdown(table, SPACE)
