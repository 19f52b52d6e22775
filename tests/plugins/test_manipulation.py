"""The manipulation task (paper §VI-A) against the paper's numbers and the module's own rules.

Boards are written as strings of 9 characters, row by row: ``.`` empty, ``R`` red, ``O``
orange, ``B`` blue. Deterministic checks set ``improve_p`` to 0 or 1 where the person's coin
matters; statistical checks use seeded tasks and a tolerance of 4 binomial standard errors,
``4 * sqrt(p (1 - p) / n)`` (a false failure about once in 16,000 runs).
"""

from __future__ import annotations

import importlib.util

import itertools
import json
import math
import random
from collections import Counter
from math import factorial
from pathlib import Path

import attrs
import gymnasium
import numpy as np
import pytest
from capframe_plugins.learners.tabular_q import TabularQ, TabularQParams
from capframe_plugins.tasks import manipulation as m
from capframe_plugins.tasks.manipulation import ManipulationParams, ManipulationTask

import capframe
from capframe.agent import PretrainParams, pretrain_policy
from capframe.config import load_config
from capframe.experiment import run_experiment
from capframe.testing import check_task

REPO = Path(__file__).resolve().parents[2]
(PLACE_R, PLACE_O, PLACE_B, SWAP_RO, SWAP_RB, SWAP_OB, ASK_RO, ASK_RB, ASK_OB) = range(9)
NONE, COLOR, SWAP, BOTH = 0, 1, 2, 3  # combination indices for ("color", "swap")
CH = {".": 0, "R": 1, "O": 2, "B": 3}


def B(text: str) -> list[int]:
    """A board from 9 characters (spaces and slashes ignored)."""
    cells = [CH[c] for c in text if c not in " /"]
    assert len(cells) == 9
    return cells


def task_at(board: str, caps="color+swap", **params) -> ManipulationTask:
    task = ManipulationTask(capabilities=caps, params=ManipulationParams(**params))
    task.reset_index(seed=0)
    task.set_board(B(board))
    return task


def tol(p: float, n: int, k: float = 4.0) -> float:
    return k * math.sqrt(p * (1 - p) / n)


# ------------------------------------------------------------------------------------------
# an independent goal predicate: each colour one 4-connected region, all nine on the board
# ------------------------------------------------------------------------------------------


def connected(cells: set[tuple[int, int]]) -> bool:
    """Whether grid cells form one 4-connected region (union-find, not the module's search)."""
    parent = {c: c for c in cells}

    def find(c):
        while parent[c] != c:
            parent[c] = parent[parent[c]]
            c = parent[c]
        return c

    for (r, c) in cells:
        for n in ((r + 1, c), (r, c + 1)):
            if n in cells:
                parent[find((r, c))] = find(n)
    return len({find(c) for c in cells}) <= 1


def grouped(board: list[int]) -> bool:
    if 0 in board:
        return False
    return all(connected({(i // 3, i % 3) for i in range(9) if board[i] == col})
               for col in (1, 2, 3))


def all_full_boards():
    """Every arrangement of 2 red, 4 orange, 3 blue on 9 slots (9! / (2! 4! 3!) = 1260)."""
    out = set()
    for reds in itertools.combinations(range(9), 2):
        rest = [i for i in range(9) if i not in reds]
        for blues in itertools.combinations(rest, 3):
            board = [2] * 9
            for i in reds:
                board[i] = 1
            for i in blues:
                board[i] = 3
            out.add(tuple(board))
    return sorted(out)


# ------------------------------------------------------------------------------------------
# constants, spaces, parameters
# ------------------------------------------------------------------------------------------


def test_defaults_are_the_papers_numbers():
    p = ManipulationParams()
    assert (p.place_reward, p.ask_reward, p.swap_reward) == (-1.0, -0.1, -5.0)
    assert (p.no_change_penalty, p.goal_reward) == (-10.0, 80.0)
    assert p.improve_p == 0.7
    assert m.COUNTS[1:] == (2, 4, 3) and sum(m.COUNTS) == m.N_SLOTS == 9
    assert m.MAX_EMPTY == 2


def test_actions_capabilities_and_requirements():
    task = ManipulationTask()
    assert task.capability_names == ("color", "swap")
    assert task.action_names == (
        "place_red", "place_orange", "place_blue",
        "swap_red_orange", "swap_red_blue", "swap_orange_blue",
        "ask_swap_red_orange", "ask_swap_red_blue", "ask_swap_orange_blue")
    assert task.action_space.n == 9
    mat = task.requirement_matrix
    assert mat.shape == (9, 2)
    assert [set(np.array(task.capability_names)[row]) for row in mat] == [
        set(r) for r in task.action_requirements]
    assert task.observation_space == gymnasium.spaces.MultiDiscrete([4] * 9)


def test_params_validated():
    with pytest.raises(ValueError, match="improve_p"):
        ManipulationParams(improve_p=1.2)
    with pytest.raises(ValueError, match="max_steps"):
        ManipulationParams(max_steps=0)


def test_gymnasium_make_rejects_unknown_params():
    with pytest.raises(capframe.ConfigError, match="improve"):
        ManipulationTask(capabilities="none", improve=0.5)


def test_bad_boards_are_refused_with_a_clear_message():
    task = ManipulationTask(capabilities="none")
    task.reset_index(seed=0)
    for bad in ([1] * 9, [0] * 9, [1, 2, 3], [4] * 9, B("RRO OOO BB.") + [0]):
        with pytest.raises(ValueError, match="at most 2 red, 4 orange, 3 blue"):
            task.set_board(bad)
    with pytest.raises(ValueError, match="not a board of this task"):
        task.discretize(np.array([3] * 9))


def test_state_space_size():
    """41,580 boards (2/4/3 objects, at most two empty slots), 5,400 up to symmetry."""
    boards = 0
    for empty in range(3):
        for missing in itertools.combinations_with_replacement((1, 2, 3), empty):
            n = list(m.COUNTS)
            for c in missing:
                n[c] -= 1
            boards += factorial(9) // (factorial(empty) * factorial(n[1]) * factorial(n[2])
                                       * factorial(n[3]))
    _phi, _, index, n_states, canonical = m.tables()
    assert boards == 41580 == sum(1 for v in index if v >= 0)
    assert n_states == m.N_STATES == ManipulationTask.n_discrete_states == 5400
    assert len(canonical) == n_states and list(canonical) == sorted(canonical)
    # every class has 1 to 8 members, and the classes sum to the boards (Burnside aside)
    sizes = Counter(v for v in index if v >= 0)
    assert set(sizes.values()) <= {1, 2, 4, 8} and sum(sizes.values()) == boards


def test_state_index_is_invariant_under_the_eight_symmetries():
    rng = random.Random(0)
    index = m.tables()[2]
    perms = m.SYMMETRIES
    assert len(set(perms)) == 8 and all(sorted(p) == list(range(9)) for p in perms)
    boards = [c for c in range(4 ** 9) if index[c] >= 0]
    for code in rng.sample(boards, 500):
        board = m.decode(code)
        images = set()
        for perm in perms:
            img = [0] * 9
            for i, c in enumerate(board):
                img[perm[i]] = c
            images.add(m.encode(img))
            assert index[m.encode(img)] == index[code]
            assert m.grouping(img) == m.grouping(board)
        assert len(images) in (1, 2, 4, 8)


def test_transitions_are_equivariant_so_the_symmetry_reduced_index_is_exact():
    """From a board and from its mirror image / rotation every action leads to the same
    distribution over next state indices (and the same rewards): the quotient by the 8
    symmetries loses nothing. Frequencies agree within 4 binomial standard errors of their
    difference."""
    n = 600
    for board, caps in (("RB. OOR OBO", "color+swap"), ("ROB OOB ROB", "swap"),
                        ("BRO ROB OBO", "color+swap")):
        b = B(board)
        for perm in (m.SYMMETRIES[1], m.SYMMETRIES[5]):  # a rotation, a reflection
            img = [0] * 9
            for i, c in enumerate(b):
                img[perm[i]] = c
            for a in range(9):
                counts = []
                for start, seed in ((b, 1), (img, 2)):
                    task = task_at(board, caps=caps)
                    task._rng.seed(seed)
                    out = Counter()
                    for _ in range(n):
                        task.set_board(start)
                        task.t = 0
                        out[task.step_index(a)[:2]] += 1
                    counts.append(out)
                assert set(counts[0]) == set(counts[1]), (board, a)
                for key in counts[0]:
                    p = (counts[0][key] + counts[1][key]) / (2 * n)
                    diff = abs(counts[0][key] - counts[1][key]) / n
                    assert diff <= 4 * math.sqrt(2 * p * (1 - p) / n) + 1e-9, (board, a, key)


# ------------------------------------------------------------------------------------------
# the goal predicate (Fig. 4)
# ------------------------------------------------------------------------------------------

FIG4_STYLE = [  # every colour one contiguous block, in rows, columns, L shapes, squares
    "RRO OOO BBB",
    "ROB ROB OOB",
    "OOB OOB RRB",
    "BBB OOR OOR",
    "RRB OOB OOB",
    "ORR OBB OOB",
    "OOO ORR BBB",
    "BOO BOO BRR",
]
NOT_GROUPED = [
    "ROR OOO BBB",   # the reds apart
    "ROO ORO BBB",   # reds touching only at a corner
    "RRO OBO BOB",   # blue split
    "RRB OOO BOB",   # blue split by an orange
    "RBO OBR OBO",   # everything mixed
    "RRO OOO BB.",   # grouped, but one blue still outside
    "RR. OOO BBB",   # one orange outside
]


@pytest.mark.parametrize("board", FIG4_STYLE)
def test_fig4_style_layouts_are_goals(board):
    assert grouped(B(board))
    assert m.is_goal(B(board)) and m.grouping(B(board)) == 9


@pytest.mark.parametrize("board", NOT_GROUPED)
def test_layouts_not_grouped_are_not_goals(board):
    assert not grouped(B(board))
    assert not m.is_goal(B(board))


def test_goal_predicate_agrees_with_an_independent_check_on_all_1260_full_boards():
    """Every full layout the definition "each colour one 4-connected region" accepts (the set
    that contains every example of Fig. 4) is a goal, and no other."""
    boards = all_full_boards()
    assert len(boards) == 1260
    goals = [b for b in boards if grouped(list(b))]
    assert all(m.is_goal(b) for b in goals)
    assert not any(m.is_goal(b) for b in boards if not grouped(list(b)))
    phi = m.tables()[0]
    assert sum(phi[m.encode(b)] == 9 for b in boards) == len(goals)
    assert 0 < len(goals) < 1260
    # closed under the symmetries of the board
    for b in goals:
        for perm in m.SYMMETRIES:
            img = [0] * 9
            for i, c in enumerate(b):
                img[perm[i]] = c
            assert m.is_goal(img)


def test_grouping_counts_the_largest_group_of_each_colour():
    assert m.grouping(B("ROR OOO BBB")) == 1 + 4 + 3
    assert m.grouping(B("RBO OBR OBO")) == 1 + 2 + 3  # blue: the middle column
    assert m.grouping(B("RR. OOO BB.")) == 2 + 3 + 2
    assert m.grouping(B("ROO ORO BBB")) == 1 + 3 + 3  # the orange at slot 3 is cut off


# ------------------------------------------------------------------------------------------
# the start
# ------------------------------------------------------------------------------------------


def test_start_has_the_papers_objects_at_most_two_empty_slots_and_is_no_goal():
    task = ManipulationTask(capabilities="none")
    task.reset(seed=1)
    n = 3000
    empties = Counter()
    for _ in range(n):
        obs, info = task.reset()
        board = obs.tolist()
        e = board.count(0)
        assert e <= 2
        empties[e] += 1
        for col in (1, 2, 3):  # on the board + outside = the paper's counts
            assert board.count(col) + task.outside[col] == m.COUNTS[col]
        assert sum(task.outside) == e
        assert not m.is_goal(board)
        assert info["state_index"] == task.discretize(obs)
    # e uniform over {0, 1, 2}, except that full starts which are goals are drawn again
    # (a small fraction), so each share is close to 1/3
    for e in (0, 1, 2):
        assert abs(empties[e] / n - 1 / 3) < tol(1 / 3, n) + 0.02, empties


# ------------------------------------------------------------------------------------------
# robot actions, the planner and the rewards
# ------------------------------------------------------------------------------------------


def test_place_costs_one_and_the_planner_puts_it_next_to_its_colour():
    task = task_at("R.O OOO BB.", caps="none")  # a red and a blue outside
    _s, r, te, tr = task.step_index(PLACE_R)
    assert r == -1.0 and not te and not tr
    assert task.board == B("RRO OOO BB.")  # slot 1 (next to the red), not slot 8
    assert task.outside[1] == 0 and task.outside[3] == 1


def test_placing_the_last_object_into_a_goal_gives_plus_80():
    task = task_at("RRO OOO BB.", caps="none")
    _s, r, te, tr = task.step_index(PLACE_B)
    assert r == -1.0 + 80.0 and te and not tr
    assert task.board == B("RRO OOO BBB")


def test_place_without_such_an_object_outside_changes_nothing_and_costs_11():
    task = task_at("R.O OOO BBB", caps="color+swap")  # only a red is outside
    for a in (PLACE_O, PLACE_B):
        before = list(task.board)
        _s, r, te, _tr = task.step_index(a)
        assert r == -1.0 - 10.0 and task.board == before and not te


def test_place_on_a_full_board_changes_nothing():
    task = task_at("ROR OOO BBB", caps="none")
    _s, r, *_ = task.step_index(PLACE_R)
    assert r == -11.0 and task.board == B("ROR OOO BBB")


def test_robot_swap_costs_five_and_the_planner_takes_the_best_pair():
    task = task_at("ROR OOO BBB", caps="none")
    _s, r, te, _tr = task.step_index(SWAP_RO)
    assert task.board in (B("RRO OOO BBB"), B("ROO ROO BBB"))  # a red joins the other
    assert r == -5.0 + 80.0 and te


def test_robot_swap_that_is_not_yet_a_goal_costs_exactly_five():
    task = task_at("RBO OOR OBB", caps="none")
    before = m.grouping(task.board)
    _s, r, te, _tr = task.step_index(SWAP_RB)
    assert r == -5.0 and not te
    assert m.grouping(task.board) > before


def test_robot_swap_of_a_colour_missing_from_the_board_costs_15():
    task = task_at("..O OOO BBB", caps="none")  # both reds outside
    _s, r, _te, _tr = task.step_index(SWAP_RB)
    assert r == -15.0 and task.board == B("..O OOO BBB")


def test_the_no_change_penalty_is_exactly_ten():
    base = ManipulationParams()
    task = task_at("RRO OOO BB.", caps="none")
    _, r, *_ = task.step_index(ASK_RO)
    assert r == base.ask_reward + base.no_change_penalty == pytest.approx(-10.1)


def test_time_limit_truncates_at_50_steps():
    task = task_at("ROR OOO BBB", caps="none")
    assert task.params.max_steps == 50
    for t in range(49):
        _, r, te, tr = task.step_index(PLACE_R)  # a no-op on a full board
        assert (r, te, tr) == (-11.0, False, False), t
    _, r, te, tr = task.step_index(PLACE_R)
    assert tr and not te


def test_the_robot_alone_solves_every_board_well_within_the_time_limit():
    """Shortest paths over the planner's moves (place_X, swap_X_Y, any of the tied best slots),
    by Bellman-Ford over the 5,400 symmetry classes: every board reaches a goal in at most 4
    robot actions, far below ``max_steps`` (the module docstring's justification)."""
    phi, _, index, n, canonical = m.tables()

    def successors(code):
        b = m.decode(code)
        out = set()
        for col in (1, 2, 3):
            if b.count(col) < m.COUNTS[col] and 0 in b:
                cands = [code + col * m.P4[i] for i in range(9) if b[i] == 0]
                top = max(phi[c] for c in cands)
                out |= {index[c] for c in cands if phi[c] == top}
        for x, y in m.PAIRS:
            cands = [code + (y - x) * (m.P4[i] - m.P4[j])
                     for i in range(9) for j in range(9) if b[i] == x and b[j] == y]
            if cands:
                top = max(phi[c] for c in cands)
                out |= {index[c] for c in cands if phi[c] == top}
        return out

    succ = [successors(c) for c in canonical]
    inf = 10 ** 9
    dist = [0 if phi[c] == 9 else inf for c in canonical]
    changed = True
    while changed:
        changed = False
        for k in range(n):
            if dist[k]:
                d = 1 + min((dist[j] for j in succ[k]), default=inf)
                if d < dist[k]:
                    dist[k], changed = d, True
    assert max(dist) == 4 < ManipulationParams().max_steps
    assert sum(d == 0 for d in dist) == len({index[m.encode(b)] for b in all_full_boards()
                                             if grouped(list(b))})


# ------------------------------------------------------------------------------------------
# the person
# ------------------------------------------------------------------------------------------


def random_boards(n: int, seed: int):
    index = m.tables()[2]
    codes = [c for c in range(4 ** 9) if index[c] >= 0]
    return [m.decode(c) for c in random.Random(seed).sample(codes, n)]


@pytest.mark.parametrize("caps", ["none", "color"])
def test_a_person_without_swap_never_swaps(caps):
    task = ManipulationTask(capabilities=caps)
    task.reset_index(seed=2)
    for board in random_boards(400, seed=2):
        for a in (ASK_RO, ASK_RB, ASK_OB):
            task.set_board(board)
            task.t = 0
            _, r, te, _ = task.step_index(a)
            assert task.board == board
            assert r == pytest.approx(-10.1) and not te


def test_a_person_with_color_swaps_exactly_the_requested_colours():
    task = ManipulationTask(capabilities="color+swap")
    task.reset_index(seed=3)
    pairs = {ASK_RO: {1, 2}, ASK_RB: {1, 3}, ASK_OB: {2, 3}}
    for board in random_boards(300, seed=3):
        for a, colours in pairs.items():
            task.set_board(board)
            task.step_index(a)
            moved = [i for i in range(9) if task.board[i] != board[i]]
            if all(any(c == col for c in board) for col in colours):
                assert len(moved) == 2  # the request is always carried out
                assert {board[i] for i in moved} == colours
            else:
                assert moved == []


def test_without_color_red_and_orange_are_confused_also_when_asked():
    """Asked to swap red with orange, a person without ``color`` takes any two warm objects:
    with all six on the board all 15 pairs look alike, 7 of them (one red pair, six orange
    pairs) hold one colour and change nothing: P(no change) = 7/15. With ``color`` never."""
    board = "ROR OOB OBB"
    n = 3000
    for caps, expected in (("swap", 7 / 15), ("color+swap", 0.0)):
        task = task_at(board, caps=caps)
        task._rng.seed(5)
        unchanged = 0
        for _ in range(n):
            task.set_board(B(board))
            task.step_index(ASK_RO)
            unchanged += task.board == B(board)
        if expected == 0.0:
            assert unchanged == 0
        else:
            assert abs(unchanged / n - expected) < tol(expected, n), unchanged / n


def test_without_color_an_orange_may_be_taken_for_the_red():
    """Asked to swap red with blue, a person without ``color`` sometimes moves an orange; one
    with ``color`` never does."""
    board = "RBO OOO RBB"  # swapping the top blue with any warm object looks the same
    for caps, oranges_moved in (("swap", True), ("color+swap", False)):
        task = task_at(board, caps=caps)
        seen = set()
        for _ in range(400):
            task.set_board(B(board))
            task.step_index(ASK_RB)
            seen.update(B(board)[i] for i in range(9) if task.board[i] != B(board)[i])
        assert (2 in seen) == oranges_moved, seen
        assert 3 in seen


def _kinds(task, board, action):
    """Which of improving / worsening swaps exist for a request on a board."""
    task.set_board(board)
    x, y = m.PAIRS[action - ASK_RO]
    phi0 = m.grouping(board)
    up = down = False
    for i in range(9):
        for j in range(9):
            if board[i] == x and board[j] == y:
                b2 = list(board)
                b2[i], b2[j] = y, x
                up |= m.grouping(b2) > phi0
                down |= m.grouping(b2) < phi0
    return up, down


def test_the_person_improves_the_grouping_with_p_0_7_and_worsens_it_with_0_3():
    """Over requests where both an improving and a worsening swap exist, a person with both
    capabilities raises ``phi`` with P = 0.7 and lowers it with P = 0.3."""
    task = ManipulationTask(capabilities="color+swap")
    task.reset_index(seed=4)
    cases = []
    for board in random_boards(2000, seed=4):
        for a in (ASK_RO, ASK_RB, ASK_OB):
            if all(_kinds(task, board, a)):
                cases.append((board, a))
    assert len(cases) > 500
    up = down = 0
    n = 0
    for _ in range(4):
        for board, a in cases:
            task.set_board(board)
            phi0 = m.grouping(board)
            task.step_index(a)
            phi1 = m.grouping(task.board)
            up += phi1 > phi0
            down += phi1 < phi0
            n += 1
    assert up + down == n  # never a neutral swap when both kinds exist
    assert abs(up / n - 0.7) < tol(0.7, n), up / n
    assert abs(down / n - 0.3) < tol(0.3, n), down / n


def test_improving_is_the_best_swap_and_improve_p_is_honoured():
    board = "ROR OOO BBB"
    task = task_at(board, improve_p=1.0)
    for _ in range(50):
        task.set_board(B(board))
        _, r, te, _ = task.step_index(ASK_RO)
        assert te and r == pytest.approx(-0.1 + 80.0)
    task = task_at(board, improve_p=0.0)
    for _ in range(50):
        task.set_board(B(board))
        _, r, te, _ = task.step_index(ASK_RO)
        assert not te and r == pytest.approx(-0.1)
        assert m.grouping(task.board) < m.grouping(B(board))


def answers(caps: str, action: int, boards) -> tuple[float, float]:
    """Fractions of a person's answers to ``action`` over ``boards`` that raise ``phi``, and
    that leave the layout unchanged or lower ``phi``."""
    phi = m.tables()[0]
    task = ManipulationTask(capabilities=caps)
    task.reset_index(seed=6)
    up = bad = 0
    for board in boards:
        task.set_board(board)
        before = task.code
        task.step_index(action)
        up += phi[task.code] > phi[before]
        bad += task.code == before or phi[task.code] < phi[before]
    return up / len(boards), bad / len(boards)


def test_each_request_requires_exactly_the_capabilities_its_help_depends_on():
    """``C(a)`` derived from the person model (module docstring): ``c`` is in ``C(a)`` when a
    person lacking ``c`` (having the other capability) answers ``a`` by raising ``phi`` less
    often than by wasting the step or lowering ``phi``. Each answer counts -1, 0 or +1, so the
    difference of the two fractions has a standard error of at most 1/sqrt(n); every decision
    must be clear of 0 by 4 of them."""
    task = ManipulationTask()
    names = task.capability_names
    n = 1000
    boards = random_boards(n, seed=6)
    margin = 4 / math.sqrt(n)
    for a in (ASK_RO, ASK_RB, ASK_OB):
        up, bad = answers("+".join(names), a, boards)
        assert up - bad > margin, (task.action_names[a], up, bad)  # it helps everyone able
        derived = set()
        for c in names:
            up, bad = answers("+".join(x for x in names if x != c) or "none", a, boards)
            assert abs(up - bad) > margin, (task.action_names[a], c, up, bad)
            if up < bad:
                derived.add(c)
        assert set(task.action_requirements[a]) == derived, task.action_names[a]


def test_the_robots_own_actions_need_nothing_from_the_person():
    """The six robot actions have the same outcome for every person (same random draws), so
    their ``C(a)`` is empty."""
    combos = ("none", "color", "swap", "color+swap")
    tasks = {c: ManipulationTask(capabilities=c) for c in combos}
    for board in random_boards(200, seed=7):
        for a in range(6):
            outcomes = set()
            for task in tasks.values():
                task.reset_index(seed=7)
                task.set_board(board)
                outcomes.add((task.step_index(a), tuple(task.board)))
            assert len(outcomes) == 1, (board, a)
            assert tasks["none"].action_requirements[a] == ()


# ------------------------------------------------------------------------------------------
# gymnasium, the fast path and the conformance kit
# ------------------------------------------------------------------------------------------


def test_gymnasium_make_and_the_env_checker():
    from gymnasium.utils.env_checker import check_env

    assert "capframe/Manipulation-v0" in gymnasium.registry
    env = gymnasium.make("capframe/Manipulation-v0", capabilities="swap", improve_p=0.5)
    try:
        inner = env.unwrapped
        assert isinstance(inner, ManipulationTask) and inner.params.improve_p == 0.5
        check_env(inner, skip_render_check=True)
        obs, info = env.reset(seed=5)
        assert info["combination"] == SWAP and env.observation_space.contains(obs)
        rng = np.random.default_rng(5)
        for _ in range(500):
            obs, _r, te, tr, info = env.step(int(rng.integers(9)))
            assert inner.discretize(obs) == info["state_index"]
            assert 0 <= info["state_index"] < 5400
            if te or tr:
                obs, info = env.reset()
    finally:
        env.close()


def test_step_and_step_index_agree_for_the_same_seed():
    env = ManipulationTask(capabilities="color+swap")
    fast = ManipulationTask(capabilities="color+swap")
    obs, info = env.reset(seed=42)
    assert fast.reset_index(seed=42) == info["state_index"]
    rng = np.random.default_rng(42)
    episodes = 0
    for _ in range(2000):
        a = int(rng.integers(9))
        obs, r, te, tr, info = env.step(a)
        s, r2, te2, tr2 = fast.step_index(a)
        assert env.discretize(obs) == s == info["state_index"] and (r, te, tr) == (r2, te2, tr2)
        if te or tr:
            episodes += 1
            env.reset()
            fast.reset_index()
    assert episodes >= 20


def test_render_ansi():
    task = task_at("RR. OOO BBO", caps="none")
    text = task.render()
    assert text.splitlines()[:3] == ["R R .", "O O O", "B B O"]
    assert "red=0 orange=0 blue=1" in text


def test_check_task_on_registered_manipulation():
    spec = capframe.get_registry().get("task", "manipulation")
    assert spec.gym_id == "capframe/Manipulation-v0"
    report = check_task(spec, n_steps=1000)
    compiled = importlib.util.find_spec("numba") is not None  # its compiled path is checked
    assert len(report) == 8 + compiled
    assert compiled == any("lock-step" in line for line in report)


# ------------------------------------------------------------------------------------------
# each capability changes the optimal policy
# ------------------------------------------------------------------------------------------


class FixedStart(ManipulationTask):
    """Every episode starts from one board (for small, fast pre-training)."""

    start = B("ROR OOO BBB")

    def reset_index(self, *, seed=None):
        super().reset_index(seed=seed)
        self.t = 0
        return self.set_board(self.start)


def optimal_first_action(board: str, combination: int, episodes: int = 2000, seed: int = 10
                         ) -> str:
    """The greedy first action after Q-learning (the paper's alpha, gamma) from one board."""
    task = FixedStart(capabilities=combination)
    task.start = B(board)
    task.reset_index(seed=seed + combination)
    lr = TabularQ(task.n_discrete_states, 9, TabularQParams(alpha=0.1, gamma=0.95))
    pretrain_policy(task, lr, PretrainParams(episodes=episodes), episodes,
                    random.Random(seed * 4 + combination))
    return task.action_names[lr.greedy_action(task.reset_index())]


@pytest.fixture(scope="module")
def first_actions():
    """Greedy first action per combination from a board two robot swaps from a goal, where
    requests save more than their risk costs. (One swap from a goal, "ROR OOO BBB", asking and
    swapping are worth nearly the same, since a failed request costs a discounted step: such
    short pre-runs chose either, depending on the seed.)"""
    board = "BRO ROB OBO"
    return {c: optimal_first_action(board, c) for c in (NONE, COLOR, SWAP, BOTH)}


def test_swap_changes_the_optimal_policy(first_actions):
    """With ``swap`` the robot asks; without it (with or without ``color``) it swaps itself."""
    assert first_actions[BOTH].startswith("ask_swap_")
    assert first_actions[SWAP].startswith("ask_swap_")
    assert first_actions[COLOR].startswith("swap_")
    assert first_actions[NONE].startswith("swap_")


def test_color_changes_the_optimal_policy(first_actions):
    """With both capabilities the robot asks for the red-orange swap; a person with ``swap``
    alone would confuse red and orange, so the robot asks only for swaps with blue."""
    assert first_actions[BOTH] == "ask_swap_red_orange"
    assert first_actions[SWAP] in ("ask_swap_red_blue", "ask_swap_orange_blue")


# ------------------------------------------------------------------------------------------
# a small experiment end to end (the quick config, smaller)
# ------------------------------------------------------------------------------------------


def test_quick_experiment_end_to_end(tmp_path):
    cfg = load_config(REPO / "configs" / "manipulation-quick.toml", overrides={
        "experiment.trials": 1, "experiment.episodes": 40, "pretrain.episodes": 800})
    assert cfg.agent.epsilon == 0.6 and cfg.agent.advice == 0.7 and cfg.agent.prior == 0.8
    assert (cfg.learner.params.alpha, cfg.learner.params.gamma) == (0.1, 0.95)
    summary = run_experiment(cfg, tmp_path / "run", plots=False, workers=1, log=lambda s: None)
    assert set(summary["agents"]) == {"rl", "rlc", "rlc-kexp"}
    rows = (tmp_path / "run" / "returns.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 * 4 * 40
    for row in rows[1:]:
        g = float(row.split(",")[-1])
        # at worst 50 robot swaps that change nothing; at best one request that finishes
        assert 50 * -15.0 <= g <= 80.0 - 0.1
    est = (tmp_path / "run" / "estimates.csv").read_text().splitlines()
    assert est[0].split(",") == ["agent", "trial", "combination", "step", "capability",
                                 "probability"]
    caps = {line.split(",")[4] for line in est[1:]}
    assert caps == {"color", "swap"}
    on_disk = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert on_disk["agents"]["rlc"]["early_mean"][0] == summary["agents"]["rlc"][
        "early_mean"][0]


def test_both_configs_are_the_papers_parameters():
    for name in ("manipulation.toml", "manipulation-paper.toml", "manipulation-quick.toml"):
        cfg = load_config(REPO / "configs" / name)
        assert cfg.task.name == "manipulation"
        assert (cfg.learner.params.alpha, cfg.learner.params.gamma) == (0.1, 0.95)
        assert (cfg.agent.epsilon, cfg.agent.advice, cfg.agent.prior) == (0.6, 0.7, 0.8)
        assert cfg.agent.batch_length == 10 and cfg.agent.threshold == 0.5
        assert cfg.experiment.plot_combinations == ("none", "swap")
    full = load_config(REPO / "configs" / "manipulation.toml")
    assert full.experiment.trials == 30 and full.experiment.agents == ("rl", "rlc", "rlc-kexp")
    paper = load_config(REPO / "configs" / "manipulation-paper.toml")
    # the paper's estimator at the same scale: only the estimator differs
    assert (paper.experiment, paper.task, paper.learner, paper.pretrain) == (
        full.experiment, full.task, full.learner, full.pretrain)
    assert [c.name for c in full.evidence] == ["outcome", "policy"]
    assert [(c.name, c.params.variant, c.params.repeats) for c in paper.evidence] == [
        ("policy", "paper", "every")]
    assert (paper.agent.probe, paper.capability_model.params.change_rate) == (0.0, 0.0)
    assert attrs.evolve(paper.agent, probe=full.agent.probe) == full.agent


def test_the_robust_config_is_the_paper_config_plus_the_robust_estimator():
    """configs/manipulation-robust.toml differs from the paper-scale config only by the three
    settings of configs/navigation-robust.toml and the all-capable start."""
    full = load_config(REPO / "configs" / "manipulation-paper.toml")
    robust = load_config(REPO / "configs" / "manipulation-robust.toml")
    nav = load_config(REPO / "configs" / "navigation-robust.toml")
    assert robust.agent.evidence_min_visits == nav.agent.evidence_min_visits > 0
    assert robust.capability_model.params == nav.capability_model.params
    assert robust.evidence[0].params == nav.evidence[0].params
    assert robust.evidence[0].params.variant == "masked-combination"
    assert attrs.evolve(robust.agent, evidence_min_visits=0) == full.agent
    assert robust.experiment.init == "all-capable" and full.experiment.init == "random"
    # the robust config kept the first release's 20 trials; the paper config now has 30
    assert attrs.evolve(robust.experiment, init="random", trials=30) == full.experiment
    assert (robust.task, robust.learner, robust.pretrain) == (
        full.task, full.learner, full.pretrain)


@pytest.mark.slow
def test_full_scale_manipulation(tmp_path):
    """configs/manipulation-paper.toml (about 5 minutes on 2 cores): each capability changes the
    pre-trained policies (asks only in the policies with ``swap``), their returns are ordered
    by capability, and in early episodes RLC k-exp beats RLC and RL (paper Fig. 8)."""
    cfg = load_config(REPO / "configs" / "manipulation-paper.toml")
    summary = run_experiment(cfg, tmp_path / "full", plots=False, log=lambda s: None)
    g = summary["bank_greedy_returns"]
    assert g["color+swap"]["color+swap"] > g["swap"]["swap"] > g["none"]["none"]
    assert g["color+swap"]["color+swap"] > g["color"]["color"]
    bank = np.load(tmp_path / "full" / "bank.npz", allow_pickle=False)
    asks = {c: float(np.mean(bank[f"combination{c}.q"].argmax(axis=1) >= ASK_RO))
            for c in range(4)}
    assert asks[NONE] == asks[COLOR] == 0.0 and asks[SWAP] > 0.1 and asks[BOTH] > 0.1
    # C(a) as the policies see it: the policy for a person with only swap (almost) never
    # asks for what needs color, and asks for the other requests as often as with color
    greedy = {c: bank[f"combination{c}.q"].argmax(axis=1) for c in (SWAP, BOTH)}
    requirements = ManipulationTask().action_requirements
    for a in (ASK_RO, ASK_RB, ASK_OB):
        ratio = np.sum(greedy[SWAP] == a) / np.sum(greedy[BOTH] == a)
        assert (ratio < 0.1) if "color" in requirements[a] else (ratio > 0.5), (a, ratio)
    early = {a: summary["agents"][a]["early_mean"][0] for a in ("rl", "rlc", "rlc-kexp")}
    assert early["rlc-kexp"] > early["rlc"] and early["rlc-kexp"] > early["rl"], early
