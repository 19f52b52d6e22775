"""The navigation task (paper §V-A) against the paper's numbers and the module's own map.

Deterministic checks set the noise and the probabilities to 0 or 1; the statistical checks
use a seeded task and binomial / normal tolerances of 4 standard errors.
"""

from __future__ import annotations

import math
import random
from collections import deque

import gymnasium
import numpy as np
import pytest

import capframe
from capframe.agent import PretrainParams, greedy_return, pretrain_policy
from capframe.testing import check_task
from capframe_plugins.learners.tabular_q import TabularQ, TabularQParams
from capframe_plugins.tasks import navigation as nav
from capframe_plugins.tasks.navigation import NavigationParams, NavigationTask

SN, SE, SS, SW, FN, FE, FS, FW, OPEN = range(9)
NONE, FAST, OPEN_C, BOTH = 0, 1, 2, 3  # combination indices for ("fast", "open")


def det_task(capabilities, **overrides) -> NavigationTask:
    """A deterministic task: no noise, doors closed, no slow steps, no refusals."""
    kw = dict(distance_noise=0.0, door_open_p=0.0, slow_step_p=0.0, refuse_p=0.0)
    kw.update(overrides)
    task = NavigationTask(capabilities=capabilities, params=NavigationParams(**kw))
    task.reset(seed=0)
    return task


def pos(obs) -> tuple[int, int]:
    return int(obs[0]), int(obs[1])


def run(task, actions):
    """Step ``actions``; return the list of (obs, reward, terminated, truncated)."""
    out = []
    for a in actions:
        obs, r, te, tr, _ = task.step(a)
        out.append((obs, r, te, tr))
    return out


def tol(p: float, n: int, k: float = 4.0) -> float:
    return k * math.sqrt(p * (1 - p) / n)


# ------------------------------------------------------------------------------------------
# spaces, constants and defaults
# ------------------------------------------------------------------------------------------


def test_defaults_are_the_papers_numbers():
    p = NavigationParams()
    assert p.distance_noise == 0.05
    assert p.door_open_p == 0.1
    assert p.slow_step_p == 0.05
    assert p.refuse_p == 0.05
    assert (p.step_reward, p.goal_reward, p.distance_penalty) == (-1.0, 50.0, -50.0)


def test_map_is_7_by_6_with_documented_start_goal_and_doors():
    assert (nav.WIDTH, nav.HEIGHT) == (7, 6)
    assert len(nav.MAP) == 6 and all(len(row) == 7 for row in nav.MAP)
    assert nav.START == (0, 5) and nav.GOAL == (6, 0)
    assert nav.DOORS == ((2, 5), (4, 0))

    def cell(x, y):
        return nav.MAP[nav.HEIGHT - 1 - y][x]

    assert cell(*nav.START) == "S" and cell(*nav.GOAL) == "G"
    assert [cell(*d) for d in nav.DOORS] == ["D", "D"]
    walls = sorted((x, y) for x in range(7) for y in range(6) if cell(x, y) == "#")
    assert walls == sorted([(2, y) for y in range(1, 5)] + [(4, y) for y in range(1, 5)])


def test_spaces_actions_and_capabilities():
    task = NavigationTask()
    assert task.action_space.n == 9
    assert task.capability_names == ("fast", "open")
    assert task.action_names == (
        "slow_north", "slow_east", "slow_south", "slow_west",
        "fast_north", "fast_east", "fast_south", "fast_west", "open_door")
    assert task.action_names[task.OPEN_DOOR] == "open_door"
    assert not task.has_action_validity  # the robot may ask anywhere (the paper's)
    assert task.n_discrete_states == 7 * 6 * 3 * 4 == 504
    box = task.observation_space
    assert box.shape == (5,) and box.dtype == np.float32
    assert box.low[0] == 0 and box.high[0] == 6  # x in 0..6
    assert box.low[1] == 0 and box.high[1] == 5  # y in 0..5


def test_action_requirements():
    task = NavigationTask()
    assert task.action_requirements[:4] == ((),) * 4
    assert task.action_requirements[4:8] == (("fast",),) * 4
    assert task.action_requirements[8] == ("open",)
    m = task.requirement_matrix
    assert m.shape == (9, 2)
    assert not m[:4].any()
    assert m[4:8, 0].all() and not m[4:8, 1].any()
    assert m[8].tolist() == [False, True]


def test_reset_starts_at_start_with_doors_closed_and_distance_zero():
    task = det_task("fast+open")
    obs, info = task.reset(seed=3)
    assert obs.tolist() == [0.0, 5.0, 0.0, 0.0, 0.0]
    assert info["combination"] == BOTH
    assert info["state_index"] == task.discretize(obs) == ((5 * 7 + 0) * 3 + 0) * 4 + 0


def test_params_validated():
    with pytest.raises(ValueError, match="door_open_p"):
        NavigationParams(door_open_p=1.5)
    with pytest.raises(ValueError, match="distance_noise"):
        NavigationParams(distance_noise=-0.1)
    with pytest.raises(ValueError, match="max_steps"):
        NavigationParams(max_steps=0)


# ------------------------------------------------------------------------------------------
# moves
# ------------------------------------------------------------------------------------------


def test_slow_move_goes_one_unit_and_costs_one():
    task = det_task("none")
    obs, r, te, tr, _ = task.step(SS)
    assert pos(obs) == (0, 4)
    assert r == -1.0 and not te and not tr
    assert obs[2] == 0.0  # a slow person keeps up with slow moves
    obs, *_ = task.step(SE)
    assert pos(obs) == (1, 4)


def test_fast_move_goes_two_units():
    task = det_task("fast")
    obs, r, te, tr, _ = task.step(FS)
    assert pos(obs) == (0, 3)
    assert r == -1.0 and obs[2] == 0.0
    obs, r, *_ = task.step(FS)
    assert pos(obs) == (0, 1) and r == -1.0
    obs, r, *_ = task.step(FS)  # only one unit left to the map edge
    assert pos(obs) == (0, 0) and r == -1.0


def test_moves_stop_at_map_edge():
    task = det_task("fast")
    for a in (SN, SW, FN, FW):
        obs, r, *_ = task.step(a)
        assert pos(obs) == (0, 5) and r == -1.0


def test_moves_stop_at_walls():
    task = det_task("fast")
    run(task, [SE, SS])  # (1, 4), wall at (2, 4)
    assert (task.x, task.y) == (1, 4)
    for a in (SE, FE):
        obs, *_ = task.step(a)
        assert pos(obs) == (1, 4)


def test_moves_stop_at_closed_door_and_pass_open_door():
    closed = det_task("fast")
    obs, *_ = closed.step(FE)  # (1, 5), then the closed door at (2, 5)
    assert pos(obs) == (1, 5)
    obs, *_ = closed.step(SE)
    assert pos(obs) == (1, 5)

    opened = det_task("fast", door_open_p=1.0)
    obs, _ = opened.reset(seed=0)
    assert obs[3] == 1.0 and obs[4] == 1.0
    obs, *_ = opened.step(FE)
    assert pos(obs) == (2, 5)  # standing in the open doorway
    obs, *_ = opened.step(FE)
    assert pos(obs) == (4, 5)


def test_move_table_matches_a_unit_by_unit_walk():
    """Every (cell, doors, move) of the precomputed table against an independent walk."""
    task = NavigationTask(capabilities="fast",
                          params=NavigationParams(slow_step_p=0.0, distance_noise=0.0))
    task.reset_index(seed=0)
    free = {(x, y): nav.MAP[nav.HEIGHT - 1 - y][x] != "#" for x in range(7) for y in range(6)}
    dirs = [(0, 1), (1, 0), (0, -1), (-1, 0)]
    for x0 in range(7):
        for y0 in range(6):
            for bits in range(4):
                open_doors = {d for i, d in enumerate(nav.DOORS) if bits >> i & 1}
                for a in range(8):
                    dx, dy = dirs[a % 4]
                    x, y, moved = x0, y0, 0
                    for _ in range(2 if a >= 4 else 1):
                        nx, ny = x + dx, y + dy
                        if (nx, ny) not in free or not free[(nx, ny)]:
                            break
                        if (nx, ny) in nav.DOORS and (nx, ny) not in open_doors:
                            break
                        x, y, moved = nx, ny, moved + 1
                    task.cell, task.door_bits, task.distance, task.t = y0 * 7 + x0, bits, 0, 0
                    task.step_index(a)
                    assert (task.x, task.y) == (x, y), (x0, y0, bits, a)


# ------------------------------------------------------------------------------------------
# the person's distance and the -50 penalty
# ------------------------------------------------------------------------------------------


def test_person_without_fast_two_fast_moves_in_a_row_cost_minus_51():
    task = det_task("none")
    obs, r, *_ = task.step(FS)
    assert pos(obs) == (0, 3)
    assert r == -1.0 and obs[2] == 1.0  # distance 1 does not exceed 1
    obs, r, te, tr, _ = task.step(FS)
    assert pos(obs) == (0, 1)
    assert r == -51.0 and not te and not tr
    assert obs[2] == 0.0  # the robot waited for the person


def test_person_without_fast_one_fast_move_is_tolerated():
    task = det_task("open")
    obs, r, *_ = task.step(FS)
    assert r == -1.0 and obs[2] == 1.0
    obs, r, *_ = task.step(SS)  # a slow move keeps the distance at 1
    assert r == -1.0 and obs[2] == 1.0
    obs, r, *_ = task.step(SW)  # a blocked move (0 units) lets the person catch up
    assert pos(obs) == (0, 2)
    assert r == -1.0 and obs[2] == 0.0


def test_person_without_fast_penalised_for_fast_move_at_distance_one():
    task = det_task("none")
    task.step(FS)
    task.step(SS)  # distance still 1
    obs, r, *_ = task.step(FN)
    assert r == -51.0


def test_fast_person_never_penalised_when_slow_step_p_is_zero():
    task = NavigationTask(capabilities="fast+open",
                          params=NavigationParams(slow_step_p=0.0, door_open_p=0.5))
    task.reset(seed=11)
    rng = np.random.default_rng(11)
    rewards = []
    for _ in range(3000):
        obs, r, te, tr, _ = task.step(int(rng.integers(9)))
        rewards.append(r)
        assert abs(obs[2]) < 0.5
        if te or tr:
            task.reset()
    assert set(rewards) <= {-1.0, 49.0}
    assert 49.0 in rewards


def test_fast_person_who_always_steps_slowly_is_penalised_like_a_slow_one():
    task = det_task("fast", slow_step_p=1.0)
    _, r1, *_ = task.step(FS)
    _, r2, *_ = task.step(FS)
    assert (r1, r2) == (-1.0, -51.0)


# ------------------------------------------------------------------------------------------
# doors
# ------------------------------------------------------------------------------------------


def test_open_door_opens_adjacent_door_for_person_with_open():
    task = det_task("open")
    task.step(SE)  # (1, 5), next to the door at (2, 5)
    obs, r, te, tr, _ = task.step(OPEN)
    assert pos(obs) == (1, 5)  # the robot stays
    assert r == -1.0 and not te and not tr
    assert obs[3] == 1.0 and obs[4] == 0.0
    obs, *_ = task.step(SE)
    assert pos(obs) == (2, 5)


def test_open_door_opens_the_bottom_door():
    task = det_task("fast+open")
    run(task, [FS, FS, SS, FE, SE])  # (0,3) (0,1) (0,0) (2,0) (3,0)
    assert (task.x, task.y) == (3, 0)
    obs, *_ = task.step(OPEN)
    assert obs[3] == 0.0 and obs[4] == 1.0
    obs, *_ = task.step(FE)
    assert pos(obs) == (5, 0)


def test_open_door_never_works_without_open():
    for caps in ("none", "fast"):
        task = det_task(caps)
        task.step(SE)
        for _ in range(100):
            obs, r, *_ = task.step(OPEN)
            assert obs[3] == 0.0 and r == -1.0
        obs, *_ = task.step(SE)
        assert pos(obs) == (1, 5)


def test_open_door_far_from_a_door_does_nothing():
    task = det_task("open")
    for _ in range(5):
        obs, *_ = task.step(OPEN)  # (0, 5) is two units from (2, 5)
        assert obs[3] == 0.0 and obs[4] == 0.0 and pos(obs) == (0, 5)


def test_person_who_always_refuses_never_opens():
    task = det_task("open", refuse_p=1.0)
    task.step(SE)
    for _ in range(50):
        obs, *_ = task.step(OPEN)
        assert obs[3] == 0.0


# ------------------------------------------------------------------------------------------
# goal and time limit
# ------------------------------------------------------------------------------------------

TOP_ROUTE_FAST = [SE, OPEN, FE, FE, SE, FS, FS, SS]  # 8 steps through the top door


def test_goal_gives_plus_50_and_terminates():
    task = det_task("fast+open")
    out = run(task, TOP_ROUTE_FAST)
    for obs, r, te, tr in out[:-1]:
        assert r == -1.0 and not te and not tr
    obs, r, te, tr = out[-1]
    assert pos(obs) == (6, 0)
    assert r == 49.0
    assert te is True and tr is False
    assert sum(o[1] for o in out) == 50 - 8


def test_time_limit_truncates_not_terminates():
    task = det_task("none", max_steps=5)
    for i in range(4):
        _, r, te, tr, _ = task.step(SN)
        assert (te, tr) == (False, False), i
    _, r, te, tr, _ = task.step(SN)
    assert r == -1.0
    assert te is False and tr is True
    obs, _ = task.reset()
    assert pos(obs) == (0, 5)
    assert task.step(SN)[3] is False  # the counter restarts


def test_goal_on_the_last_allowed_step_is_terminated_not_truncated():
    task = det_task("fast+open", max_steps=len(TOP_ROUTE_FAST))
    obs, r, te, tr = run(task, TOP_ROUTE_FAST)[-1]
    assert r == 49.0 and te is True and tr is False


def test_render_ansi_shows_robot():
    task = det_task("none")
    text = task.render()
    first = text.splitlines()[0].split()
    assert first[0] == "R" and first[2] == "D"


# ------------------------------------------------------------------------------------------
# shortest paths: an independent BFS over (cell, door state)
# ------------------------------------------------------------------------------------------


def _grid():
    cells = {}
    for row, line in enumerate(nav.MAP):
        y = nav.HEIGHT - 1 - row
        for x, ch in enumerate(line):
            cells[(x, y)] = ch
    return cells


def bfs(initial_doors: int, can_open: bool):
    """Shortest path in slow unit moves (+ ``open_door`` requests if ``can_open``).

    Returns (units moved, action list) of a shortest path in number of actions."""
    cells = _grid()
    start = (next(c for c, ch in cells.items() if ch == "S"), initial_doors)
    goal = next(c for c, ch in cells.items() if ch == "G")
    doors = [c for c, ch in sorted(cells.items(), key=lambda kv: nav.DOORS.index(kv[0])
                                   if kv[0] in nav.DOORS else 99) if ch == "D"]
    assert tuple(doors) == nav.DOORS
    moves = {SN: (0, 1), SE: (1, 0), SS: (0, -1), SW: (-1, 0)}
    prev = {start: None}
    q = deque([start])
    while q:
        state = q.popleft()
        (x, y), bits = state
        if (x, y) == goal:
            path = []
            while prev[state] is not None:
                state, a = prev[state]
                path.append(a)
            path.reverse()
            return sum(1 for a in path if a != OPEN), path
        succ = []
        for a, (dx, dy) in moves.items():
            n = (x + dx, y + dy)
            ch = cells.get(n)
            if ch is None or ch == "#":
                continue
            if ch == "D" and not bits >> doors.index(n) & 1:
                continue
            succ.append(((n, bits), a))
        if can_open:
            nb = bits
            for i, (dx_, dy_) in enumerate(doors):
                if abs(dx_ - x) + abs(dy_ - y) == 1:
                    nb |= 1 << i
            if nb != bits:
                succ.append((((x, y), nb), OPEN))
        for s2, a in succ:
            if s2 not in prev:
                prev[s2] = (state, a)
                q.append(s2)
    return None


@pytest.mark.parametrize("doors,units", [(0, 21), (1, 11), (2, 11), (3, 11)])
def test_bfs_shortest_path_lengths(doors, units):
    found = bfs(doors, can_open=False)
    assert found is not None
    assert found[0] == units


def test_bfs_with_opening_is_11_units_plus_one_request():
    units, path = bfs(0, can_open=True)
    assert units == 11 and len(path) == 12 and path.count(OPEN) == 1


def _force_doors(task, bits):
    task.door_bits = bits
    task._u = 0.5  # the uniform behind the distance noise: 0.5 is zero noise


@pytest.mark.parametrize("doors,can_open,caps", [
    (0, False, "none"), (1, False, "none"), (2, False, "none"), (0, True, "open")])
def test_bfs_path_replayed_in_the_task_reaches_goal_exactly(doors, can_open, caps):
    units, path = bfs(doors, can_open)
    task = det_task(caps)
    _force_doors(task, doors)
    total = 0.0
    for i, a in enumerate(path):
        _, r, te, tr = task.step_index(a)
        total += r
        assert te == (i == len(path) - 1), (i, a)
        assert not tr
    assert (task.x, task.y) == nav.GOAL
    assert total == 50 - len(path)


def test_no_shorter_route_exists_in_the_task():
    """A BFS over the *task's* slow moves from the closed-door start agrees with the map BFS:
    the task has no shortcut the map does not show."""
    task = det_task("none")
    start = task.cell
    seen = {start: 0}
    q = deque([start])
    while q:
        c = q.popleft()
        for a in (SN, SE, SS, SW):
            task.cell, task.distance, task.t = c, 0, 0
            task.step_index(a)
            if task.cell not in seen:
                seen[task.cell] = seen[c] + 1
                q.append(task.cell)
    assert seen[nav.GOAL[1] * 7 + nav.GOAL[0]] == 21
    assert len(seen) == 42 - 8 - 2  # every free cell but the two closed doors


# ------------------------------------------------------------------------------------------
# statistics of the stochastic features
# ------------------------------------------------------------------------------------------


def test_doors_open_at_start_with_p_0_1():
    task = NavigationTask(capabilities="none")
    n = 6000
    counts = np.zeros(2)
    both = 0
    task.reset(seed=2024)
    for _ in range(n):
        obs, _ = task.reset()
        counts += obs[3:5]
        both += obs[3] * obs[4]
    freq = counts / n
    assert np.all(np.abs(freq - 0.1) < tol(0.1, n)), freq
    assert abs(both / n - 0.01) < tol(0.01, n)  # independent doors


def test_refusal_rate_is_0_05():
    task = NavigationTask(capabilities="open", params=NavigationParams(door_open_p=0.0))
    task.reset_index(seed=7)
    n = 5000
    refused = 0
    for _ in range(n):
        task.reset_index()
        task.step_index(SE)
        task.step_index(OPEN)
        refused += not task.doors[0]
    assert abs(refused / n - 0.05) < tol(0.05, n), refused / n


def test_slow_step_rate_of_a_fast_person_is_0_05():
    task = NavigationTask(capabilities="fast",
                          params=NavigationParams(door_open_p=0.0, distance_noise=0.0))
    task.reset(seed=8)
    n = 5000
    slow = 0
    for _ in range(n):
        task.reset()
        obs, r, *_ = task.step(FS)
        assert obs[2] in (0.0, 1.0) and r == -1.0
        slow += obs[2] == 1.0
    assert abs(slow / n - 0.05) < tol(0.05, n), slow / n


def test_perceived_distance_noise_is_gaussian_sigma_0_05():
    task = NavigationTask(capabilities="fast", params=NavigationParams(slow_step_p=0.0))
    task.reset(seed=9)
    samples = []
    for _ in range(2000):
        obs, _ = task.reset()
        samples.append(obs[2])
        for _ in range(4):
            obs, *_ = task.step(SN)  # blocked at the edge: the true distance stays 0
            samples.append(obs[2])
    x = np.asarray(samples, dtype=np.float64)
    n = len(x)
    assert abs(x.mean()) < 4 * 0.05 / math.sqrt(n)
    assert abs(x.std(ddof=1) - 0.05) < 4 * 0.05 / math.sqrt(2 * n)
    assert len(np.unique(x)) > n // 2  # really continuous noise
    # the noise never changes the distance bucket of the state index
    s = task.reset_index()
    assert (s // 4) % 3 == 0


def test_perceived_distance_noise_is_centred_on_the_true_distance():
    task = NavigationTask(capabilities="none", params=NavigationParams(door_open_p=0.0))
    task.reset(seed=10)
    xs = []
    for _ in range(2000):
        task.reset()
        obs, *_ = task.step(FS)  # true distance 1
        xs.append(obs[2])
    x = np.asarray(xs, dtype=np.float64)
    assert abs(x.mean() - 1.0) < 4 * 0.05 / math.sqrt(len(x))
    assert abs(x.std(ddof=1) - 0.05) < 4 * 0.05 / math.sqrt(2 * len(x))


def test_random_capabilities_draw_every_combination():
    task = NavigationTask(capabilities=None)
    task.reset(seed=1)
    seen = np.zeros(4)
    for _ in range(2000):
        _, info = task.reset()
        seen[info["combination"]] += 1
    assert np.all(np.abs(seen / 2000 - 0.25) < tol(0.25, 2000))


# ------------------------------------------------------------------------------------------
# gymnasium, the fast path and the conformance kit
# ------------------------------------------------------------------------------------------


def test_gymnasium_make_registered_id():
    assert "capframe/Navigation-v0" in gymnasium.registry
    env = gymnasium.make("capframe/Navigation-v0", capabilities="fast")
    try:
        inner = env.unwrapped
        assert isinstance(inner, NavigationTask)
        obs, info = env.reset(seed=5)
        assert info["combination"] == FAST and inner.combination == FAST
        assert env.observation_space.contains(obs)
        assert inner.discretize(obs) == info["state_index"]
        rng = np.random.default_rng(5)
        for _ in range(500):
            obs, r, te, tr, info = env.step(int(rng.integers(9)))
            assert inner.discretize(obs) == info["state_index"]
            assert 0 <= info["state_index"] < 504
            if te or tr:
                obs, info = env.reset()
                assert inner.discretize(obs) == info["state_index"]
    finally:
        env.close()


def test_gymnasium_make_passes_params():
    env = gymnasium.make("capframe/Navigation-v0", capabilities="none", door_open_p=1.0)
    obs, _ = env.reset(seed=0)
    assert obs[3] == 1.0 and obs[4] == 1.0
    assert env.unwrapped.params.door_open_p == 1.0
    assert env.unwrapped.params.refuse_p == 0.05


def test_step_and_step_index_agree_for_the_same_seed():
    env = gymnasium.make("capframe/Navigation-v0", capabilities="fast")
    fast_path = NavigationTask(capabilities="fast")
    obs, info = env.reset(seed=42)
    s = fast_path.reset_index(seed=42)
    assert env.unwrapped.discretize(obs) == s == info["state_index"]
    rng = np.random.default_rng(42)
    episodes = 0
    for _ in range(2000):
        a = int(rng.integers(9))
        obs, r, te, tr, info = env.step(a)
        s, r2, te2, tr2 = fast_path.step_index(a)
        assert env.unwrapped.discretize(obs) == s == info["state_index"]
        assert (r, te, tr) == (r2, te2, tr2)
        if te or tr:
            episodes += 1
            obs, _ = env.reset()
            s = fast_path.reset_index()
            assert env.unwrapped.discretize(obs) == s
    assert episodes >= 5


def test_step_rejects_invalid_action():
    task = det_task("none")
    with pytest.raises(ValueError, match="valid actions are 0..8"):
        task.step(9)


@pytest.mark.filterwarnings("ignore:.*Box observation space:UserWarning")
def test_check_task_on_registered_navigation():
    spec = capframe.get_registry().get("task", "navigation")
    assert spec.gym_id == "capframe/Navigation-v0"
    report = check_task(spec, n_steps=1000)
    assert len(report) == 10  # eight checks, the cue check and the lock-step path check
    assert any("lock-step" in line for line in report)
    assert any("discretize" in line for line in report)


# ------------------------------------------------------------------------------------------
# each capability changes the optimal policy and its return
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pretrained():
    """One tabular Q policy per combination (paper's Fig. 2b alpha/gamma), fixed seeds."""
    policies = {}
    for c in range(4):
        task = NavigationTask(capabilities=c)
        task.reset_index(seed=100 + c)
        lr = TabularQ(task.n_discrete_states, 9, TabularQParams(alpha=0.1, gamma=0.95))
        pretrain_policy(task, lr, PretrainParams(episodes=3000), 3000, random.Random(c))
        policies[c] = lr
    returns = {c: greedy_return(NavigationTask(capabilities=c), policies[c], 300, seed=999)
               for c in range(4)}
    return policies, returns


def test_each_capability_raises_the_optimal_return(pretrained):
    _, g = pretrained
    assert g[BOTH] > g[OPEN_C] + 1.0 > g[NONE] + 1.0
    assert g[BOTH] > g[FAST] + 1.0 > g[NONE] + 1.0
    # near the best routes with doors closed: 8 steps (42) with both, 20 steps (30) with
    # none; doors that happen to be open at the start (P = 0.1 each) shorten some episodes
    assert 40.0 < g[BOTH] < 43.0
    assert 28.0 < g[NONE] < 33.0


def _greedy_rollout(policy, caps):
    task = det_task(caps)
    s = task.reset_index(seed=0)
    actions, cells = [], [(task.x, task.y)]
    for _ in range(40):
        a = policy.greedy_action(s)
        actions.append(a)
        s, r, te, tr = task.step_index(a)
        cells.append((task.x, task.y))
        if te or tr:
            return actions, cells, te
    return actions, cells, False


def test_each_capability_changes_the_policy(pretrained):
    policies, _ = pretrained
    none_a, none_cells, none_done = _greedy_rollout(policies[NONE], "none")
    fast_a, _, fast_done = _greedy_rollout(policies[FAST], "fast")
    open_a, _, open_done = _greedy_rollout(policies[OPEN_C], "open")
    both_a, _, both_done = _greedy_rollout(policies[BOTH], "fast+open")
    assert none_done and fast_done and open_done and both_done
    assert none_a[:3] != both_a[:3]
    # without open: the serpentine through both gaps (open_door may still appear as a
    # one-step wait: for a person without open it only lets them catch up, like a bump)
    first_x3 = next(c for c in none_cells if c[0] >= 3)
    first_x5 = next(c for c in none_cells if c[0] >= 5)
    assert first_x3[1] == 0 and first_x5[1] == 5  # through (2, 0), then through (4, 5)
    # with open: a door is requested; each capability shortens the route
    assert OPEN in both_a and OPEN in open_a
    assert len(both_a) < len(open_a) < len(none_a)
    assert len(both_a) < len(fast_a) < len(none_a)
