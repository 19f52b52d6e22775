"""The Scavenger Hunt task (paper §VI-A) against the paper's reward list and d_max = 4, and
the module's own person model (its probabilities checked with binomial tolerances of 4
standard errors on seeded draws)."""

from __future__ import annotations

import csv
import importlib.util
import math
import random
import re
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from capframe_plugins.learners.tabular_q import TabularQ, TabularQParams
from capframe_plugins.tasks import scavenger_hunt as sh
from capframe_plugins.tasks.scavenger_hunt import ScavengerHuntParams, ScavengerHuntTask

import capframe
from capframe.agent import PretrainParams, greedy_return, pretrain_policy
from capframe.config import load_config
from capframe.experiment import run_experiment
from capframe.testing import check_task

SLOW, FAST, ASK, INFORM, ACCEPT, REJECT = range(6)
RED, CHICK, BREAD, SPEAKER = range(4)
ALL = 15


def tol(p: float, n: int, k: float = 4.0) -> float:
    return k * math.sqrt(p * (1 - p) / n)


def task_with(capabilities, layout=(0, 0, 0, 0), balls=None, **params) -> ScavengerHuntTask:
    """A task reset with a chosen layout (the target rooms) and balls (default: only the red
    ball)."""
    task = ScavengerHuntTask(capabilities=capabilities, params=ScavengerHuntParams(**params))
    task.reset(seed=0)
    task.layout = tuple(layout)
    task.balls = frozenset({layout[0]} if balls is None else balls)
    return task


def settle_room(task, how=INFORM):
    """Settle the current room's four targets with ``how`` (INFORM, or ASK then ACCEPT /
    REJECT); returns the rewards."""
    rewards = []
    for _ in range(4):
        if how == INFORM:
            rewards.append(task.step(INFORM)[1])
        else:
            rewards.append(task.step(ASK)[1])
            rewards.append(task.step(how)[1])
    return rewards


# ------------------------------------------------------------------------------------------
# the paper's numbers
# ------------------------------------------------------------------------------------------


def test_rewards_and_d_max_are_the_papers():
    p = ScavengerHuntParams()
    assert p.d_max == 4.0
    assert (p.reward_drive_fast, p.reward_drive_slow) == (-1.0, -2.0)
    assert (p.reward_drive_fast_far, p.reward_drive_slow_far) == (-20.0, -10.0)
    assert p.reward_found == (80.0, 60.0, 40.0)   # accept, inform, reject
    assert p.reward_absent == (30.0, 20.0, 10.0)


def test_six_rooms_four_targets_four_capabilities_sixteen_combinations():
    task = ScavengerHuntTask()
    assert sh.N_ROOMS == 6 and len(ScavengerHuntParams().distributions[0]) == 6
    assert sh.TARGETS == ("red_ball", "chickpeas", "breadsticks", "speaker")
    assert task.capability_names == ("fast", "color", "sight", "sound")
    assert task.capability_space.n_combinations == 16
    assert task.action_names == ("drive_slow", "drive_fast", "ask", "inform", "accept",
                                 "reject")
    assert task.action_space.n == 6
    assert dict(zip(task.action_names, task.action_requirements))["drive_fast"] == ("fast",)
    assert sum(len(r) for r in task.action_requirements) == 1
    assert dict(zip(sh.TARGETS, sh.NEEDS)) == {"red_ball": "color", "chickpeas": None,
                                                "breadsticks": "sight", "speaker": "sound"}
    assert task.n_discrete_states == 11 * 5 * 3 * 3 == 495
    assert ScavengerHuntTask(found_in_state=True).n_discrete_states == 495 * 16


def test_params_validated_with_clear_messages():
    with pytest.raises(ValueError, match="red_ball_rooms must be 6 probabilities"):
        ScavengerHuntParams(red_ball_rooms=(0.5, 0.5, 0.5, 0, 0, 0))
    with pytest.raises(ValueError, match="speaker_rooms must be 6"):
        ScavengerHuntParams(speaker_rooms=(1.0,))
    with pytest.raises(ValueError, match="answer_accuracy must lie in"):
        ScavengerHuntParams(answer_accuracy=1.5)
    with pytest.raises(ValueError, match="reward_found must be 3 rewards"):
        ScavengerHuntParams(reward_found=(80.0, 60.0))
    with pytest.raises(capframe.ConfigError, match="valid keys"):
        ScavengerHuntTask(d_maxx=3)


# ------------------------------------------------------------------------------------------
# rewards of the checks
# ------------------------------------------------------------------------------------------


def test_inform_is_60_when_the_object_is_there_and_20_when_not():
    task = task_with(ALL, layout=(0, 1, 0, 2))  # red ball and breadsticks in room 0
    assert settle_room(task, INFORM) == [60.0, 20.0, 60.0, 20.0]
    assert task.found == 0b0101


def test_accepting_a_right_answer_is_80_there_and_30_not_there():
    task = task_with(ALL, layout=(0, 1, 0, 2), answer_accuracy=1.0)
    assert settle_room(task, ACCEPT) == [0.0, 80.0, 0.0, 30.0, 0.0, 80.0, 0.0, 30.0]
    assert task.found == 0b0101


def test_rejecting_is_40_there_and_10_not_there_whatever_the_answer():
    for accuracy in (0.0, 1.0):
        task = task_with(ALL, layout=(0, 1, 0, 2), answer_accuracy=accuracy)
        assert settle_room(task, REJECT) == [0.0, 40.0, 0.0, 10.0, 0.0, 40.0, 0.0, 10.0]
        assert task.found == 0b0101


def test_accepting_a_wrong_answer_earns_nothing():
    task = task_with(ALL, layout=(0, 1, 0, 2), answer_accuracy=0.0)
    assert settle_room(task, ACCEPT) == [0.0] * 8
    # a wrong "yes" (chickpeas, speaker) makes the robot believe it found them; a wrong "no"
    # (red ball, breadsticks) leaves them unfound
    assert task.found == 0b1010


def test_ask_stores_the_answer_in_the_state_and_observation():
    task = task_with(ALL, layout=(0, 1, 1, 1), answer_accuracy=1.0)
    obs, r, *_ = task.step(ASK)
    assert r == 0.0 and obs[3] == sh.YES and task.answer == sh.YES
    task.step(ACCEPT)
    obs, *_ = task.step(ASK)
    assert obs[3] == sh.NO and obs[2] == CHICK


# ------------------------------------------------------------------------------------------
# driving and the person's distance
# ------------------------------------------------------------------------------------------


def drive_out(task):
    """Settle room 0 and return the next drive's rewards as a function."""
    settle_room(task, INFORM)
    assert task.target == sh.SETTLED


def test_drive_rewards_with_a_fast_person():
    task = task_with(ALL)
    drive_out(task)
    assert task.step(FAST)[1] == -1.0
    assert task.step(FAST)[1] == -1.0
    assert task.distance == 0.0 and task.place == 2


def test_drive_slow_within_d_max_is_minus_2():
    task = task_with(0)
    drive_out(task)
    assert task.step(SLOW)[1] == -2.0 and task.distance == 0.0


def test_a_person_without_fast_falls_beyond_d_max_at_a_fast_drive():
    task = task_with(0)
    drive_out(task)
    obs, r, *_ = task.step(FAST)
    assert r == -20.0 and task.distance == 5.0 and obs[4] == 5.0
    obs, r, *_ = task.step(FAST)          # 10 m behind
    assert r == -20.0 and task.distance == 10.0
    task.step(INFORM)                     # catches up 5 m at each step in the room
    assert task.distance == 5.0
    for _ in range(3):
        task.step(INFORM)
    assert task.distance == 0.0
    task.step(FAST)
    assert task.step(SLOW)[1] == -10.0    # a slow drive keeps the 5 m > d_max gap
    assert task.distance == 5.0


def test_d_max_is_inclusive():
    task = task_with(0, lag_m=4.0)
    drive_out(task)
    assert task.step(FAST)[1] == -1.0     # 4 m <= d_max
    task = task_with(0, lag_m=4.5)
    drive_out(task)
    assert task.step(FAST)[1] == -20.0    # 4.5 m > d_max


# ------------------------------------------------------------------------------------------
# the tour, validity and the state index
# ------------------------------------------------------------------------------------------


def test_the_tour_visits_six_rooms_and_ends_after_the_last_ones_checks():
    task = task_with(ALL, layout=(4, 5, 3, 2))
    total, steps, rooms = 0.0, 0, []
    while True:
        rooms.append(task.place // 2)
        for _ in range(4):
            _, r, te, tr, _ = task.step(INFORM)
            total, steps = total + r, steps + 1
        if te:
            break
        assert not tr
        for _ in range(2):
            _, r, te, tr, _ = task.step(FAST)
            total, steps = total + r, steps + 1
            assert not te
    assert rooms == [0, 1, 2, 3, 4, 5]
    assert steps == 24 + 10 == 34
    assert total == 4 * 60 + 20 * 20 - 10


def test_valid_actions_follow_the_check_sequence():
    task = task_with(ALL)
    _, info = task.reset(seed=1)
    assert task.valid_actions(info["state_index"]) == (ASK, INFORM)
    assert list(info["action_mask"]) == [0, 0, 1, 1, 0, 0]
    _, _, _, _, info = task.step(ASK)
    assert task.valid_actions(info["state_index"]) == (ACCEPT, REJECT)
    for _ in range(3):
        task.step(ACCEPT)
        task.step(INFORM)
    _, _, _, _, info = task.step(ACCEPT)
    assert task.valid_actions(info["state_index"]) == (SLOW, FAST)
    _, _, _, _, info = task.step(SLOW)
    assert task.place == 1 and task.valid_actions(info["state_index"]) == (SLOW, FAST)


def test_invalid_actions_are_no_ops_with_reward_0():
    task = task_with(0)
    task.step(FAST)  # not valid before the room is settled
    for a in (SLOW, FAST, ACCEPT, REJECT):
        before = (task.place, task.target, task.answer, task.found)
        _, r, te, _, _ = task.step(a)
        assert r == 0.0 and not te and (task.place, task.target, task.answer,
                                          task.found) == before
    assert task.distance == 0.0  # the fast drive was a no-op: the person did not fall behind


def test_time_limit_truncates():
    task = task_with(ALL, max_steps=3)
    for _ in range(2):
        assert not task.step(SLOW)[3]
    _, _, te, tr, _ = task.step(SLOW)
    assert tr and not te


def test_state_index_round_trips_through_decode():
    task = task_with(ALL, layout=(0, 0, 1, 1), answer_accuracy=1.0, found_in_state=True)
    _, _, _, _, info = task.step(ASK)
    place, target, answer, dist, found = sh._decode(info["state_index"])
    assert (place, target, answer, dist, found) == (0, RED, sh.YES, 0, 0)
    task.step(ACCEPT)
    _, _, _, _, info = task.step(INFORM)
    assert sh._decode(info["state_index"]) == (0, BREAD, sh.NO_ANSWER, 0, 0b011)


# ------------------------------------------------------------------------------------------
# the layout distribution and the person's answers (statistics)
# ------------------------------------------------------------------------------------------


def test_layout_follows_the_distribution_and_decoys_appear_with_p_0_5():
    task = ScavengerHuntTask(capabilities=ALL)
    task.reset_index(seed=3)
    n = 4000
    counts = np.zeros((4, 6))
    decoys = {r: 0 for r in (0, 2, 4)}
    chances = dict(decoys)
    for _ in range(n):
        task.reset_index()
        for t, r in enumerate(task.layout):
            counts[t, r] += 1
        for r in decoys:
            if r != task.layout[RED]:
                chances[r] += 1
                decoys[r] += r in task.balls
        assert task.layout[RED] in task.balls
        assert task.balls <= {0, 2, 4}
    want = np.array(ScavengerHuntParams().distributions)
    for t in range(4):
        for r in range(6):
            assert abs(counts[t, r] / n - want[t, r]) <= tol(want[t, r], n) + 1e-12
    for r, k in decoys.items():
        assert abs(k / chances[r] - 0.5) < tol(0.5, chances[r])


def answer_rate(capabilities, target, present, balls=None, n=3000):
    """P("yes") of a person asked about ``target`` in room 0."""
    layout = [1, 1, 1, 1]
    if present:
        layout[target] = 0
    task = task_with(capabilities, layout=tuple(layout), balls=balls)
    yes = sum(task._answer(target, 0) == sh.YES for _ in range(n))
    return yes / n, n


@pytest.mark.parametrize("target,capability", [(RED, "color"), (CHICK, None),
                                               (BREAD, "sight"), (SPEAKER, "sound")])
def test_a_person_who_perceives_the_target_is_right_with_p_0_95(target, capability):
    caps = capability or "none"
    balls = {0} if target == RED else None  # a ball in the room: telling needs color
    p_yes, n = answer_rate(caps, target, present=True, balls=balls)
    assert abs(p_yes - 0.95) < tol(0.95, n)
    p_yes, n = answer_rate(caps, target, present=False, balls=balls)
    assert abs(p_yes - 0.05) < tol(0.05, n)


@pytest.mark.parametrize("target,capability", [(RED, "color"), (BREAD, "sight"),
                                               (SPEAKER, "sound")])
def test_a_person_without_the_capability_guesses_yes_with_p_0_5(target, capability):
    others = "+".join(c for c in ("fast", "color", "sight", "sound") if c != capability)
    balls = {0} if target == RED else None  # red ball there, or a decoy when absent
    for present in (True, False):
        p_yes, n = answer_rate(others, target, present=present, balls=balls)
        assert abs(p_yes - 0.5) < tol(0.5, n)


def test_without_color_a_room_without_any_ball_is_answered_reliably():
    p_yes, n = answer_rate("none", RED, present=False, balls=set())
    assert abs(p_yes - 0.05) < tol(0.05, n)


def test_random_capabilities_draw_all_sixteen_combinations():
    task = ScavengerHuntTask()
    task.reset(seed=0)
    seen = np.zeros(16)
    for _ in range(3200):
        _, info = task.reset()
        seen[info["combination"]] += 1
    assert np.all(np.abs(seen / 3200 - 1 / 16) < tol(1 / 16, 3200))


# ------------------------------------------------------------------------------------------
# gymnasium and the conformance kit
# ------------------------------------------------------------------------------------------


def test_gymnasium_make_and_the_fast_path_agree():
    env = gymnasium.make("capframe/ScavengerHunt-v0", capabilities="color+sound",
                         answer_accuracy=0.9)
    fast = ScavengerHuntTask(capabilities="color+sound",
                             params=ScavengerHuntParams(answer_accuracy=0.9))
    try:
        inner = env.unwrapped
        assert isinstance(inner, ScavengerHuntTask) and inner.params.answer_accuracy == 0.9
        obs, info = env.reset(seed=4)
        assert fast.reset_index(seed=4) == info["state_index"] == inner.discretize(obs)
        rng = np.random.default_rng(4)
        episodes = 0
        for _ in range(3000):
            mask = info["action_mask"]
            a = int(rng.choice(np.flatnonzero(mask))) if rng.random() < 0.9 else \
                int(rng.integers(6))
            obs, r, te, tr, info = env.step(a)
            s, r2, te2, tr2 = fast.step_index(a)
            assert env.observation_space.contains(obs)
            assert inner.discretize(obs) == s == info["state_index"]
            assert (r, te, tr) == (r2, te2, tr2)
            if te or tr:
                episodes += 1
                obs, info = env.reset()
                assert fast.reset_index() == info["state_index"]
        assert episodes >= 20
    finally:
        env.close()


def test_without_found_bits_the_state_index_is_16_times_smaller():
    small = ScavengerHuntTask(capabilities="sight")
    full = ScavengerHuntTask(capabilities="sight", found_in_state=True)
    assert small.n_discrete_states * 16 == full.n_discrete_states == 7920
    s, f = small.reset_index(seed=2), full.reset_index(seed=2)
    rng = np.random.default_rng(2)
    for _ in range(2000):
        a = int(rng.choice(full.valid_actions(f)))
        assert small.valid_actions(s) == full.valid_actions(f)
        assert small.decode(s)[:4] == full.decode(f)[:4] and small.decode(s)[4] == 0
        assert small.discretize(small.observation()) == s
        (s, r, te, tr), (f, r2, te2, tr2) = small.step_index(a), full.step_index(a)
        assert (r, te, tr) == (r2, te2, tr2)
        if te or tr:
            s, f = small.reset_index(), full.reset_index()


def test_readme_example_runs(capsys):
    text = (ROOT / "docs" / "results" / "scavenger-hunt.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.DOTALL).group(1)
    exec(compile(code, "hunt.md", "exec"), {})  # noqa: S102 (our own README example)
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("room 0 target=red_ball")
    reward, mask = lines[-1].split(" ", 1)
    assert float(reward) in (60.0, 20.0) and mask == "[0 0 1 1 0 0]"


def test_render_names_room_target_and_layout():
    task = task_with(ALL, layout=(2, 3, 4, 5))
    text = task.render()
    assert "room 0" in text and "target=red_ball" in text and "speaker@5" in text


@pytest.mark.filterwarnings("ignore:.*Box observation space:UserWarning")
def test_conformance_kit_passes():
    spec = capframe.get_registry().get("task", "scavenger-hunt")
    assert spec.gym_id == "capframe/ScavengerHunt-v0"
    report = check_task(spec, n_steps=1000)
    compiled = importlib.util.find_spec("numba") is not None  # its compiled path is checked
    assert len(report) == 8 + compiled
    assert compiled == any("lock-step" in line for line in report)


# ------------------------------------------------------------------------------------------
# each capability changes what the optimal (pre-trained) policy does
# ------------------------------------------------------------------------------------------

WITHOUT = {"fast": 14, "color": 13, "sight": 11, "sound": 7}


@pytest.fixture(scope="module")
def pretrained():
    """Policies for the all-capable person and for each one-capability-less person (gamma = 1,
    as in configs/scavenger-hunt.toml), and what they do on their own greedy tours."""
    out = {}
    for c in (ALL, *WITHOUT.values()):
        task = ScavengerHuntTask(capabilities=c)
        task.reset_index(seed=20 + c)
        lr = TabularQ(task.n_discrete_states, 6, TabularQParams(alpha=0.1, gamma=1.0))
        pretrain_policy(task, lr, PretrainParams(episodes=6000), 6000, random.Random(c))
        out[c] = (lr, greedy_return(ScavengerHuntTask(capabilities=c), lr, 200, seed=7),
                  _decisions(lr, c))
    return out


def _decisions(policy, c, episodes=100):
    """Fractions of fast drives and of asks per target (the red ball only in rooms with a
    ball) along greedy tours."""
    task = ScavengerHuntTask(capabilities=c)
    s = task.reset_index(seed=99)
    counts = {k: [0, 0] for k in ("fast", *range(4))}
    for _ in range(episodes):
        while True:
            a = policy.greedy_action(s, task.valid_actions(s))
            place, target, _, _, _ = task.decode(s)
            if a in (SLOW, FAST):
                counts["fast"][0] += a == FAST
                counts["fast"][1] += 1
            elif a in (ASK, INFORM) and (target != RED or place // 2 in task.balls):
                counts[target][0] += a == ASK
                counts[target][1] += 1
            s, _, te, tr = task.step_index(a)
            if te or tr:
                s = task.reset_index()
                break
    return {k: n / max(1, total) for k, (n, total) in counts.items()}


@pytest.mark.parametrize("capability", ["color", "sight", "sound"])
def test_each_perceptual_capability_raises_the_optimal_return(pretrained, capability):
    assert pretrained[ALL][1] > pretrained[WITHOUT[capability]][1] + 10.0


def test_fast_raises_the_optimal_return(pretrained):
    """Paired: the all-capable policy with a fast person, once free and once without
    drive_fast, on the same seeds (drives draw no random numbers, so the layouts and answers
    are the same): each fast drive is worth one more (-1 instead of -2)."""
    policy = pretrained[ALL][0]
    free = greedy_return(ScavengerHuntTask(capabilities=ALL), policy, 100, seed=3)
    slow = greedy_return(ScavengerHuntTask(capabilities=ALL), policy, 100, seed=3,
                         enabled=[SLOW, ASK, INFORM, ACCEPT, REJECT])
    assert 5.0 < free - slow <= 10.0  # 10 drives a tour, most of them fast


@pytest.mark.parametrize("capability,target", [("color", RED), ("sight", BREAD),
                                               ("sound", SPEAKER)])
def test_each_perceptual_capability_turns_asking_into_informing(pretrained, capability,
                                                                target):
    with_cap = pretrained[ALL][2][target]
    without = pretrained[WITHOUT[capability]][2][target]
    assert with_cap > 0.7 and without < 0.25, (with_cap, without)
    # the other targets are still asked about
    others = [t for t in (CHICK, BREAD, SPEAKER) if t != target]
    assert all(pretrained[WITHOUT[capability]][2][t] > 0.6 for t in others)


def test_fast_turns_fast_drives_into_slow_ones(pretrained):
    # a fast drive is worth only 1 more than a slow one, less than the noise of constant-alpha
    # Q-values in some states
    assert pretrained[ALL][2]["fast"] > 0.6
    assert pretrained[WITHOUT["fast"]][2]["fast"] < 0.05


# ------------------------------------------------------------------------------------------
# the experiment, small (default suite) and at full scale (slow)
# ------------------------------------------------------------------------------------------

ROOT = Path(__file__).resolve().parents[2]


def read_csv(path: Path) -> list[list[str]]:
    with open(path, newline="") as f:
        return list(csv.reader(f))[1:]


def test_quick_config_runs_end_to_end(tmp_path):
    """The quick config, shrunk further: Fig. 9's persons, every agent, the convergence table
    in summary.json and the plots."""
    cfg = load_config(ROOT / "configs" / "scavenger-hunt-quick.toml", overrides={
        "pretrain.episodes": 300, "pretrain.random_episodes": 1200, "experiment.trials": 2,
        "experiment.episodes": 8})
    assert cfg.experiment.combinations == ("color+sound", "fast+color+sight", "color+sight",
                                           "none")
    summary = run_experiment(cfg, tmp_path / "q", workers=1, log=lambda m: None)
    rows = read_csv(tmp_path / "q" / "returns.csv")
    assert {r[2] for r in rows} == set(cfg.experiment.combinations)
    assert len(rows) == 3 * 2 * 4 * 8
    conv = summary["agents"]["rlc"]["estimates"]["by_combination"]
    assert list(conv) == ["none", "color+sight", "fast+color+sight", "color+sound"]
    assert all(e["runs"] == 2 and 0.0 <= e["right_at_end"] <= 1.0 for e in conv.values())
    for png in ("estimates.png", "returns.png", "convergence.png"):
        assert (tmp_path / "q" / png).stat().st_size > 10_000
    # the prior (0.8 each) is where every run starts
    est = read_csv(tmp_path / "q" / "estimates.csv")
    prior = [float(r[5]) for r in est if r[3] == "0"]
    assert len(prior) == 2 * 2 * 4 * 4  # rlc and rlc-kexp x 2 trials x 4 persons x 4 caps
    assert prior == pytest.approx([0.8] * len(prior))


def test_quick_config_is_valid_and_small():
    cfg = load_config(ROOT / "configs" / "scavenger-hunt-quick.toml")
    full = load_config(ROOT / "configs" / "scavenger-hunt.toml")
    assert cfg.task.name == full.task.name == "scavenger-hunt"
    assert cfg.pretrain.episodes < full.pretrain.episodes
    assert full.experiment.trials >= 30 and full.experiment.combinations == ()
    assert set(full.experiment.plot_combinations) == {"color+sound", "fast+color+sight",
                                                      "color+sight"}
    assert full.task.params == ScavengerHuntParams()


@pytest.mark.slow
def test_full_scale_run(tmp_path):
    """configs/scavenger-hunt-paper.toml: 16 persons x 30 trials (about 6 minutes on 2
    cores). What docs/results/scavenger-hunt.md reports of the paper's estimator: rlc-kexp >
    rlc > rl in early episodes; absent capabilities end right in most runs (color, which
    matters in three rooms only, least often); present perceptual capabilities are kept in
    most runs."""
    cfg = load_config(ROOT / "configs" / "scavenger-hunt-paper.toml")
    summary = run_experiment(cfg, tmp_path / "full", workers=2, plots=False,
                             log=lambda m: None)
    early = {a: summary["agents"][a]["early_mean"][0] for a in ("rl", "rlc", "rlc-kexp")}
    assert early["rlc-kexp"] > early["rlc"] > early["rl"], early
    by_cap = summary["agents"]["rlc"]["estimates"]["final_correct_by_capability"]
    for cap in ("fast", "sight", "sound"):
        assert by_cap[f"{cap}=0"] > 0.85, by_cap
    assert by_cap["color=0"] > 0.6, by_cap
    for cap in ("color", "sight", "sound"):
        assert by_cap[f"{cap}=1"] > 0.85, by_cap
