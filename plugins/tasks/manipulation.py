r"""The collaborative manipulation task of the paper (§VI-A): tidy a 3x3 board together.

Nine slots, nine objects: two red, four orange, three blue. The robot places objects from
outside onto the board, swaps objects itself, or asks the person to swap. The paper gives the
ingredients (counts, actions, capabilities, P = 0.7 / 0.3, rewards); everything it leaves open
is decided here and marked *(capframe)*.

Board and layouts
-----------------
Slots are numbered row by row, ``0 1 2 / 3 4 5 / 6 7 8``; a slot holds ``0`` (empty), ``1``
(red), ``2`` (orange) or ``3`` (blue). Objects not on the board wait outside; which ones is
fixed by the board (the counts are 2 / 4 / 3), so the board is the whole state.

* **Start**: the number of empty slots ``e`` is drawn uniformly from ``{0, 1, 2}`` (paper: "at
  most two empty slots"), then a uniformly random ``9 - e`` of the nine objects go to uniformly
  random slots *(capframe: the paper says only "randomly")*. A start that already is a goal is
  drawn again.
* **Grouping** *(capframe: the paper says "objects of the same color are next to each other")*:
  ``phi(board)`` is, summed over the three colours, the size of the largest 4-connected group
  (slots sharing an edge) of that colour on the board. ``phi <= 9``, and ``phi == 9`` exactly when
  all nine objects are on the board and each colour forms one 4-connected region: the **goal**.
  This accepts every layout of the kind Fig. 4 shows (each colour one contiguous block, any
  shape, anywhere: rows, L shapes, a 2x2 orange square ...) and rejects any layout with a colour
  split in two, including colours touching only at a corner (diagonal contact is not
  "next to"). ``tests/plugins/test_manipulation.py`` checks this predicate against an
  independent enumeration of all 1260 full layouts.
* **Improving the grouping** means a move that raises ``phi``; **worsening** one that lowers it.

Actions, ``C(a)`` and the slot planner
--------------------------------------
``place_{red,orange,blue}`` (``C = {}``), ``swap_{red_orange,red_blue,orange_blue}`` by the robot
(``C = {}``), ``ask_swap_red_orange`` (``C = {swap, color}``), ``ask_swap_red_blue`` and
``ask_swap_orange_blue`` (``C = {swap}``). The RL agent picks type and colours; the planner picks
the slots *(capframe)*:

* ``place_X``: if an ``X`` object is outside and a slot is empty, the robot puts it into the
  empty slot that gives the highest ``phi``; ties are broken uniformly at random.
* ``swap_X_Y``: among all pairs (slot holding ``X``, slot holding ``Y``) the robot swaps the pair
  that gives the highest ``phi`` (possibly lower than now: it must swap), ties at random.
* ``ask_swap_X_Y``: the person chooses the pair (the person model below).

An action that finds nothing to do (no ``X`` outside, no empty slot, a colour missing from the
board, a person who does not swap) leaves the layout as it was.

``C(a)`` holds what a person needs for the request to *help the robot*, not everything the
request can involve *(capframe: the paper says only that the reaction to a request "is also
affected by" ``color``)*. Criterion: ``c`` is in ``C(a)`` when a person lacking ``c`` (having the
other capability) answers ``a`` by raising ``phi`` less often than by wasting the step (no
change, -10) or lowering ``phi``. Exact over the 5,400 states (boards holding both colours;
P(raise) vs P(unchanged or lower)):

* ``ask_swap_red_orange``: both 0.50 vs 0.25; ``swap`` only 0.19 vs 0.63; ``color`` only 0 vs 1.
* ``ask_swap_red_blue``: both 0.43 vs 0.24; ``swap`` only 0.57 vs 0.20; ``color`` only 0 vs 1.
* ``ask_swap_orange_blue``: both 0.60 vs 0.25; ``swap`` only 0.57 vs 0.20; ``color`` only 0 vs 1.

So ``C(ask_swap_red_orange) = {swap, color}`` (without ``color`` the person takes any two warm
objects, two of one colour 7 times in 15 on a full board) and ``C(ask_swap_red_blue) =
C(ask_swap_orange_blue) = {swap}``: blue is told apart, and a warm-blue exchange that raises
the grouping as the person sees it (red and orange merged) mostly raises the true one; taking
an orange for a red even gives the person more pairs to choose from. The pre-trained policies
agree: the one for a person with only ``swap`` asks almost only for swaps with blue
(docs/results/manipulation.md). ``tests/plugins/test_manipulation.py`` derives ``C(a)`` by
this criterion from the person model and compares. With ``{swap, color}`` for all three the
mask would take from a person with only ``swap`` exactly the requests that help them once
``color`` drops below ``d``, and ``color`` could not be estimated apart from ``swap`` (every
action depending on one would depend on both). The robot's own actions need nothing from the person, so the mask
can never disable them.

The person
----------
Turns alternate: each step is the robot's action, then the person's turn. The person only
rearranges objects already on the board and acts only on a request *(capframe: the paper gives no
unrequested behaviour; a person who moved things unasked would make the robot's placements
pointless to plan)*; after the robot's own actions the person's turn passes.

* Without ``swap`` the person never swaps: a request changes nothing.
* With ``swap`` the person exchanges one object of each requested colour *as they perceive
  colours*: without ``color`` red and orange look the same (one "warm" colour), so for
  ``ask_swap_red_blue`` and ``ask_swap_orange_blue`` any warm object may be taken, and for
  ``ask_swap_red_orange`` any two warm objects (two of one colour: nothing changes).
* Which pair: with P = 0.7 the person *tries to improve* the grouping, with P = 0.3 to worsen it
  (paper). The person judges by their own perception (``phi`` with red and orange merged when
  they lack ``color``). Trying to improve, they take the candidate pair that raises their
  ``phi`` most (as well as the robot's planner would; ties at random); trying to worsen, a
  uniformly random pair that lowers it. If there is no pair of the intended kind they take a
  uniformly random pair that keeps ``phi``, and failing that one of the other kind *(capframe:
  how good the improving move is, and the fallbacks)*. So whenever both an improving and a
  worsening swap exist, the person improves with exactly P = 0.7.

Rewards and episodes
--------------------
-1 a robot placement, -0.1 a request, -5 a robot swap; an extra -10 when the step (the robot's
action and the person's turn) leaves the layout unchanged; +80 on reaching a goal layout, which
ends the episode (``terminated``). Time limit ``max_steps`` = 50 *(capframe)*: from every
board the robot alone reaches a goal within 4 of its own actions, so the limit never binds a
sensible policy, and it keeps a lost episode's cost bounded (50 x -15 at worst).

State index
-----------
A board has at most two empty slots at every step (there are never more than at the start), so
41580 boards are possible. The rules above never refer to positions except through adjacency,
so they are invariant under the eight symmetries of the square (rotations, reflections; ties are
broken uniformly, so the planner is equivariant too). The tabular state index is the board *up to
symmetry*: **5,400 states** (x 9 actions), an exact quotient of the MDP. The gymnasium
observation is the real board (``MultiDiscrete([4] * 9)``).
"""

from __future__ import annotations

import functools
from typing import ClassVar

import attrs
import gymnasium as gym
import numpy as np

import capframe
from capframe.interfaces import Task
from capframe.interfaces.task import params_with_overrides
from capframe.plugins import register_gym_id
from capframe.registry import ComponentSpec
from capframe.validators import positive, unit_interval

EMPTY, RED, ORANGE, BLUE = 0, 1, 2, 3
COLOURS = ("empty", "red", "orange", "blue")
COUNTS = (0, 2, 4, 3)  # objects per colour (index = colour)
N_SLOTS = 9
MAX_EMPTY = 2
PAIRS = ((RED, ORANGE), (RED, BLUE), (ORANGE, BLUE))
P4 = tuple(4 ** i for i in range(N_SLOTS))

#: the 4-neighbours of each slot of the 3x3 board (row-major)
NEIGHBOURS = tuple(
    tuple(r * 3 + c for r, c in ((i // 3 - 1, i % 3), (i // 3 + 1, i % 3),
                                 (i // 3, i % 3 - 1), (i // 3, i % 3 + 1))
          if 0 <= r < 3 and 0 <= c < 3)
    for i in range(N_SLOTS))


def _symmetries() -> tuple[tuple[int, ...], ...]:
    """The 8 symmetries of the square as slot permutations: ``new[perm[i]] = old[i]``."""
    def rot(i):  # 90 degrees clockwise: (r, c) -> (c, 2 - r)
        return (i % 3) * 3 + 2 - i // 3

    def flip(i):  # mirror left-right
        return (i // 3) * 3 + 2 - i % 3

    perms = []
    for f in (False, True):
        for k in range(4):
            perm = []
            for i in range(N_SLOTS):
                j = flip(i) if f else i
                for _ in range(k):
                    j = rot(j)
                perm.append(j)
            perms.append(tuple(perm))
    return tuple(perms)


SYMMETRIES = _symmetries()


def grouping(board) -> int:
    """``phi``: summed over colours, the size of the largest 4-connected group of that colour."""
    seen = [False] * N_SLOTS
    best = [0, 0, 0, 0]
    for i in range(N_SLOTS):
        c = board[i]
        if c == EMPTY or seen[i]:
            continue
        seen[i] = True
        stack, size = [i], 0
        while stack:
            j = stack.pop()
            size += 1
            for n in NEIGHBOURS[j]:
                if not seen[n] and board[n] == c:
                    seen[n] = True
                    stack.append(n)
        best[c] = max(best[c], size)
    return best[1] + best[2] + best[3]


def is_goal(board) -> bool:
    """All nine objects on the board and each colour one 4-connected region."""
    return grouping(board) == N_SLOTS


def encode(board) -> int:
    """Base-4 code of a board (slot ``i`` is digit ``i``)."""
    return sum(int(c) * P4[i] for i, c in enumerate(board))


def decode(code: int) -> list[int]:
    return [(code >> (2 * i)) & 3 for i in range(N_SLOTS)]


def _warm(board) -> list[int]:
    """The board as a person without ``color`` sees it: red looks orange."""
    return [ORANGE if c == RED else c for c in board]


def _largest_groups(boards: np.ndarray) -> np.ndarray:
    """``phi`` of many boards at once (rows of ``boards``), by min-label propagation over the
    4-neighbours: after 8 rounds (the longest path in a 3x3 grid) each slot's label is the
    smallest slot of its group."""
    n = len(boards)
    labels = np.broadcast_to(np.arange(N_SLOTS), (n, N_SLOTS)).copy()
    for _ in range(N_SLOTS - 1):
        for i in range(N_SLOTS):
            for j in NEIGHBOURS[i]:
                same = (boards[:, i] == boards[:, j]) & (boards[:, i] != EMPTY)
                labels[:, i] = np.where(same, np.minimum(labels[:, i], labels[:, j]),
                                        labels[:, i])
    size = (labels[:, :, None] == labels[:, None, :]).sum(axis=2)
    total = np.zeros(n, dtype=np.int64)
    for c in (RED, ORANGE, BLUE):
        total += np.where(boards == c, size, 0).max(axis=1)
    return total


@functools.lru_cache(maxsize=1)
def tables():
    """Module-level lookup tables, built once per process (vectorised, about a second),
    as lists indexed by board code (``-1`` where the code is not a board of this task):
    ``phi``, ``phi`` as a person without ``color`` sees it (red merged into orange) and the
    state index (the board's class under the 8 symmetries). Returns
    ``(phi, phi_warm, index, n_states, canonical)``; ``canonical[k]`` is the smallest code of
    class ``k``."""
    codes = np.arange(4 ** N_SLOTS, dtype=np.int64)
    digits = (codes[:, None] >> (2 * np.arange(N_SLOTS))) & 3
    counts = np.stack([(digits == c).sum(axis=1) for c in range(4)], axis=1)
    ok = (counts[:, EMPTY] <= MAX_EMPTY) & np.all(counts[:, 1:] <= np.array(COUNTS[1:]), axis=1)
    codes, boards = codes[ok], digits[ok]
    weights = np.array(P4, dtype=np.int64)
    images = np.stack([boards[:, np.argsort(perm)] @ weights for perm in SYMMETRIES], axis=1)
    canon = images.min(axis=1)
    classes, number = np.unique(canon, return_inverse=True)
    phi = np.full(4 ** N_SLOTS, -1, dtype=np.int64)
    warm = phi.copy()
    index = phi.copy()
    phi[codes] = _largest_groups(boards)
    warm[codes] = _largest_groups(np.where(boards == RED, ORANGE, boards))
    index[codes] = number
    return phi.tolist(), warm.tolist(), index.tolist(), len(classes), tuple(classes.tolist())


N_STATES = 5400  # tables()[3]; asserted in the tests


@attrs.frozen
class ManipulationParams:
    """Parameters of the manipulation task; defaults are the paper's numbers (§VI-A)."""

    max_steps: int = attrs.field(default=50, validator=positive)
    """Time limit per episode (``truncated``). Not given in the paper; see the module doc."""
    improve_p: float = attrs.field(default=0.7, validator=unit_interval)
    """Probability that the person's swap tries to improve the grouping (else to worsen it)."""
    place_reward: float = -1.0
    """Reward of a robot placement."""
    ask_reward: float = -0.1
    """Reward of asking the person to swap."""
    swap_reward: float = -5.0
    """Reward of a robot swap."""
    no_change_penalty: float = -10.0
    """Added when the step leaves the layout unchanged."""
    goal_reward: float = 80.0
    """Added on reaching a goal layout (ends the episode)."""


class ManipulationTask(Task):
    """Tidy a 3x3 board with a person; see the module docstring for every rule."""

    metadata: ClassVar[dict] = {"render_modes": ["ansi"]}
    capability_names = ("color", "swap")
    action_names = (
        "place_red", "place_orange", "place_blue",
        "swap_red_orange", "swap_red_blue", "swap_orange_blue",
        "ask_swap_red_orange", "ask_swap_red_blue", "ask_swap_orange_blue",
    )
    action_requirements = ((),) * 6 + (("swap", "color"), ("swap",), ("swap",))
    n_discrete_states = N_STATES

    def __init__(self, capabilities=None, params: ManipulationParams | None = None,
                 render_mode: str | None = None, **kwargs):
        self.params = params_with_overrides(ManipulationParams, params, kwargs,
                                            "ManipulationTask")
        super().__init__(capabilities)
        self.render_mode = render_mode
        self.observation_space = gym.spaces.MultiDiscrete([4] * N_SLOTS)
        self.board = [EMPTY] * N_SLOTS
        self.code = 0
        self.outside = [0, 0, 0, 0]
        self.t = 0
        self._color = self._swap = False

    # -- helpers ------------------------------------------------------------------------
    def set_board(self, board) -> int:
        """Put the board into a given layout (tests, demos); returns the state index."""
        board = [int(c) for c in board]
        index = tables()[2]
        ok = len(board) == N_SLOTS and all(0 <= c < 4 for c in board)
        code = encode(board) if ok else 0
        if not ok or index[code] < 0:
            raise ValueError(
                f"invalid board {board}: need {N_SLOTS} slots of 0 (empty), 1 (red), "
                "2 (orange), 3 (blue), at most 2 red, 4 orange, 3 blue and 2 empty slots")
        self.board = board
        self.code = code
        self.outside = [COUNTS[c] - board.count(c) for c in range(4)]
        self.outside[EMPTY] = 0
        return index[code]

    def _pick(self, options):
        return options[0] if len(options) == 1 else options[int(self._rng.random() * len(options))]

    # -- core dynamics ------------------------------------------------------------------
    def reset_index(self, *, seed: int | None = None) -> int:
        rng = self._begin_episode(seed)
        self._color = self.person_has("color")
        self._swap = self.person_has("swap")
        objects = [RED] * 2 + [ORANGE] * 4 + [BLUE] * 3
        while True:
            empty = int(rng.random() * (MAX_EMPTY + 1))
            rng.shuffle(objects)
            board = objects[: N_SLOTS - empty] + [EMPTY] * empty
            rng.shuffle(board)
            if grouping(board) < N_SLOTS:
                break
        self.t = 0
        return self.set_board(board)

    def step_index(self, action: int) -> tuple[int, float, bool, bool]:
        p = self.params
        phi, warm, index, _, _ = tables()
        board, code = self.board, self.code
        new = code
        if action < 3:  # place_X: the robot's planner chooses the empty slot
            reward = p.place_reward
            colour = action + 1
            if self.outside[colour]:
                slots = [i for i in range(N_SLOTS) if board[i] == EMPTY]
                if slots:
                    best, top = [], -1
                    for i in slots:
                        v = phi[code + colour * P4[i]]
                        if v > top:
                            best, top = [i], v
                        elif v == top:
                            best.append(i)
                    i = self._pick(best)
                    board[i] = colour
                    self.outside[colour] -= 1
                    new = code + colour * P4[i]
        else:
            x, y = PAIRS[(action - 3) % 3]
            if action < 6:  # swap_X_Y by the robot: the planner's best pair
                reward = p.swap_reward
                xs = [i for i in range(N_SLOTS) if board[i] == x]
                ys = [j for j in range(N_SLOTS) if board[j] == y]
                best, top = [], -1
                d = y - x
                for i in xs:
                    for j in ys:
                        c2 = code + d * (P4[i] - P4[j])
                        v = phi[c2]
                        if v > top:
                            best, top = [(i, j, c2)], v
                        elif v == top:
                            best.append((i, j, c2))
                if best:
                    i, j, new = self._pick(best)
                    board[i], board[j] = y, x
            else:  # ask_swap_X_Y: the person's turn
                reward = p.ask_reward
                if self._swap:
                    pick = self._person_pair(x, y, phi if self._color else warm)
                    if pick is not None:
                        i, j, new = pick
                        board[i], board[j] = board[j], board[i]
        self.code = new
        self.t += 1
        if new == code:
            reward += p.no_change_penalty
        terminated = phi[new] == N_SLOTS
        if terminated:
            reward += p.goal_reward
        truncated = not terminated and self.t >= p.max_steps
        return index[new], reward, terminated, truncated

    def _person_pair(self, x: int, y: int, judge):
        """The pair a person with ``swap`` exchanges when asked to swap ``x`` and ``y``:
        ``(i, j, new code)`` or None when there is no candidate. ``judge`` is ``phi`` as the
        person perceives it."""
        board, code = self.board, self.code
        if self._color:
            xs = [i for i in range(N_SLOTS) if board[i] == x]
            ys = [j for j in range(N_SLOTS) if board[j] == y]
            pairs = [(i, j) for i in xs for j in ys]
        else:  # red and orange look alike: "warm"
            warm_slots = [i for i in range(N_SLOTS) if board[i] in (RED, ORANGE)]
            if y == ORANGE:  # red_orange: any two warm objects
                pairs = [(i, j) for k, i in enumerate(warm_slots) for j in warm_slots[k + 1:]]
            else:  # red_blue or orange_blue: any warm object with a blue one
                blues = [j for j in range(N_SLOTS) if board[j] == BLUE]
                pairs = [(i, j) for i in warm_slots for j in blues]
        if not pairs:
            return None
        now = judge[code]
        best, top, same, worse = [], now, [], []
        for i, j in pairs:
            c2 = code + (board[j] - board[i]) * (P4[i] - P4[j])
            v = judge[c2]
            if v > top:
                best, top = [(i, j, c2)], v
            elif v == top and v > now:
                best.append((i, j, c2))
            elif v == now:
                same.append((i, j, c2))
            elif v < now:
                worse.append((i, j, c2))
        if self._rng.random() < self.params.improve_p:
            order = (best, same, worse)
        else:
            order = (worse, same, best)
        for group in order:
            if group:
                return self._pick(group)
        raise AssertionError("unreachable: pairs is not empty")

    def compiled_steps(self):
        """The compiled lock-step path (:mod:`capframe_plugins.tasks.manipulation_kernel`),
        or None without numba."""
        from capframe.lockstep.compiled import optional_kernel

        return optional_kernel("capframe_plugins.tasks.manipulation_kernel", self)

    # -- gymnasium side -----------------------------------------------------------------
    def observation(self) -> np.ndarray:
        return np.array(self.board, dtype=np.int64)

    def discretize(self, observation) -> int:
        cells = [int(v) for v in np.asarray(observation).ravel()]
        index = tables()[2]
        ok = len(cells) == N_SLOTS and all(0 <= c < 4 for c in cells)
        if not ok or index[encode(cells)] < 0:
            raise ValueError(
                f"not a board of this task: {cells} (need 9 slots of 0..3 with at most 2 red, "
                "4 orange, 3 blue objects and at most 2 empty slots)")
        return index[encode(cells)]

    def render(self):
        sym = ".ROB"
        rows = [" ".join(sym[c] for c in self.board[r * 3:r * 3 + 3]) for r in range(3)]
        out = " ".join(f"{COLOURS[c]}={self.outside[c]}" for c in (RED, ORANGE, BLUE))
        return "\n".join(rows) + f"\noutside: {out} t={self.t}\n"


def _factory(params: ManipulationParams, capabilities=None) -> ManipulationTask:
    return ManipulationTask(capabilities=capabilities, params=params)


SPEC = ComponentSpec(
    name="manipulation", kind="task", factory=_factory, params=ManipulationParams,
    gym_id="capframe/Manipulation-v0",
    description="paper §VI-A: tidy a 3x3 board with a person (color, swap)")
"""The component, with its gymnasium id (declared here only)."""
register_gym_id(SPEC)  # gymnasium.make(SPEC.gym_id) works once this module is imported


@capframe.hookimpl
def capframe_register_tasks():
    return [SPEC]
