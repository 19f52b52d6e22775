r"""The robot navigation task of the paper (§V-A): lead a person to a goal on a 7x6 map.

The paper's map is a figure that did not survive into the text, so this map is designed to
keep the paper's ingredients (fixed start and goal, two doors that give shortcuts) and to make
*each* capability change the optimal policy and its return, also in the presence of the other::

      x: 0 1 2 3 4 5 6
    y=5  S . D . . . .        S start (0, 5)      G goal (6, 0)
    y=4  . . # . # . .        # wall              D door (2, 5) and (4, 0)
    y=3  . . # . # . .
    y=2  . . # . # . .
    y=1  . . # . # . .
    y=0  . . . . D . G

* Two walls make a serpentine: without doors the only way is down, through the gap at
  (2, 0), up, through the gap at (4, 5) and down again, 21 units.
* Each door alone is a shortcut of 11 units (plus one ``open_door`` request): through
  (2, 5) along the top, or down the left and through (4, 0). ``open`` therefore decides the
  route, and a person without it makes the robot take the serpentine.
* Both routes have straight runs of 5 units and more, where ``fast`` moves (2 units)
  nearly halve the number of steps. A person without ``fast`` tolerates one fast move (the
  distance becomes 1, which does not exceed 1) but a second in a row costs -50.

Optimal returns (pre-trained greedy policy, doors closed at start): docs/results/navigation.md.

Dynamics (paper numbers as defaults, see :class:`NavigationParams`):

* Actions: ``{slow,fast}_{north,east,south,west}`` and ``open_door``. Slow moves go 1 unit,
  fast moves 2; a move stops early at a wall, a closed door or the map edge.
  ``C(fast_*) = {fast}``, ``C(open_door) = {open}``, slow moves need nothing.
* ``open_door`` asks the person to open every closed door 4-adjacent to the robot; a person
  with ``open`` does so, except that they refuse with P = 0.05; a person without ``open``
  never does. The robot stays where it is.
* The person follows the robot's trail. ``distance`` counts trail units between them. A
  person with ``fast`` catches up every step, except with P = 0.05 when they make a slow
  step; a slow step covers 1 unit: ``distance = max(0, distance + moved - 1)``.
* Rewards: -1 every step; +50 on reaching the goal (which ends the episode, ``terminated``);
  -50 whenever the distance exceeds 1, after which the robot waits for the person (distance
  back to 0; waiting takes no extra step). Time limit ``max_steps`` (``truncated``).
* Each door is open at the start of an episode with P = 0.1.
* Observation: ``[x, y, perceived distance, door 1 open, door 2 open]`` (float32), the
  perceived distance being the true one plus Gaussian noise (mu = 0, sigma = 0.05). The
  noise is drawn by inversion, ``sigma * Phi^-1(u)`` with one uniform ``u`` per step, so
  the discrete fast path can round it by comparing ``u`` with precomputed quantiles
  instead of computing the normal deviate (same stream, same distribution, exact).
* Cues (:meth:`NavigationTask.cues`, what a camera sees of the person; the paper has none,
  so this is our model): ``fast`` is the person's gait, seen whenever they walk (the robot
  moved, or they were behind): ``1`` for a fast step (they caught up), ``0`` for a slow
  one, so a capable person shows ``0`` on their 5% slow steps. ``open`` is the person
  reaching for the door, seen only when ``open_door`` is asked next to a closed door: ``1``
  if they opened it, ``0`` if not (a refusal of a capable person too). Everything else is
  ``NaN`` (not seen). Recording the cue costs one or two attribute writes per step.
* Discretisation (:meth:`NavigationTask.discretize`) for tabular learners: cell (42) x
  rounded perceived distance clipped to 0..2 (3) x door states (4) = 504 states.
* State features (:meth:`NavigationTask.state_features`) for network learners: each state
  index decoded into one-hot codes of x (7), y (6) and the distance bucket (3) plus the two
  door bits, 18 inputs. The paper gives no representation; one-hot parts let a small network
  tell cells apart next to the walls (a raw ``x``/``y`` pair is a poor input for a map
  whose values jump across a wall), while sharing what rows, columns and doors have in
  common, which a one-hot code of the whole index (504 inputs) cannot.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import attrs
import gymnasium as gym
import numpy as np

import capframe
from capframe.interfaces import Task
from capframe.interfaces.task import params_with_overrides
from capframe.plugins import register_gym_id
from capframe.registry import ComponentSpec
from capframe.validators import non_negative, positive, unit_interval

WIDTH, HEIGHT = 7, 6
MAP = (  # top row first, as drawn above
    "S.D....",
    "..#.#..",
    "..#.#..",
    "..#.#..",
    "..#.#..",
    "....D.G",
)
START = (0, 5)
GOAL = (6, 0)
DOORS = ((2, 5), (4, 0))
N_DIST = 3  # perceived distance buckets 0, 1, >=2
OPEN_DOOR = 8  # the action index of open_door (after the eight moves)

_DIRS = ((0, 1), (1, 0), (0, -1), (-1, 0))  # north, east, south, west
_NAN = float("nan")
_GAIT_CUE = (_NAN, 0.0, 1.0)  # the cue of _gait: 0 did not walk, 1 slow step, 2 fast step


def _cell(x: int, y: int) -> str:
    return MAP[HEIGHT - 1 - y][x]


def _pos_index(x: int, y: int) -> int:
    return y * WIDTH + x


@attrs.frozen
class NavigationParams:
    """Parameters of the navigation task; defaults are the paper's (§V-A)."""

    max_steps: int = attrs.field(default=100, validator=positive)
    """Time limit per episode (``truncated`` when reached). Not given in the paper."""
    distance_noise: float = attrs.field(default=0.05, validator=non_negative)
    """Standard deviation of the Gaussian noise on the perceived distance."""
    door_open_p: float = attrs.field(default=0.1, validator=unit_interval)
    """Probability that each door is open at the start of an episode."""
    slow_step_p: float = attrs.field(default=0.05, validator=unit_interval)
    """Probability that a person with ``fast`` makes a slow step anyway."""
    refuse_p: float = attrs.field(default=0.05, validator=unit_interval)
    """Probability that a person with ``open`` refuses to open a door."""
    step_reward: float = -1.0
    """Reward of every step."""
    goal_reward: float = 50.0
    """Added on reaching the goal."""
    distance_penalty: float = -50.0
    """Added when the distance to the person exceeds 1 unit."""


class NavigationTask(Task):
    """Lead a person from start to goal; see the module docstring for the map and rules."""

    metadata = {"render_modes": ["ansi"]}
    capability_names = ("fast", "open")
    action_names = (
        "slow_north", "slow_east", "slow_south", "slow_west",
        "fast_north", "fast_east", "fast_south", "fast_west",
        "open_door",
    )
    action_requirements = ((),) * 4 + (("fast",),) * 4 + (("open",),)
    n_discrete_states = WIDTH * HEIGHT * N_DIST * 4
    OPEN_DOOR = OPEN_DOOR
    has_cues = True

    def __init__(self, capabilities=None, params: NavigationParams | None = None,
                 render_mode: str | None = None, **kwargs):
        self.params = params_with_overrides(NavigationParams, params, kwargs, "NavigationTask")
        super().__init__(capabilities)
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(
            # the noise is sigma * Phi^-1(u) with u clamped to [1e-300, 1 - 1e-16]: |noise|
            # stays below 38 sigma, and the true distance is 0 or 1 after every step
            low=np.array([0, 0, -40 * self.params.distance_noise, 0, 0], dtype=np.float32),
            high=np.array([WIDTH - 1, HEIGHT - 1, 1 + 40 * self.params.distance_noise, 1, 1],
                          dtype=np.float32),
            dtype=np.float32,
        )
        # Precomputed move table: (cell, door bits, action) -> (cell, units moved); the
        # inner loop is then a list lookup, not per-step numpy calls.
        free = [[_cell(x, y) != "#" for y in range(HEIGHT)] for x in range(WIDTH)]
        door_at = {d: i for i, d in enumerate(DOORS)}
        self._moves = []
        for cell in range(WIDTH * HEIGHT):
            cx, cy = cell % WIDTH, cell // WIDTH
            per_doors = []
            for bits in range(4):
                row = []
                for action in range(8):
                    dx, dy = _DIRS[action & 3]
                    x, y, moved = cx, cy, 0
                    for _ in range(2 if action >= 4 else 1):
                        nx, ny = x + dx, y + dy
                        if not (0 <= nx < WIDTH and 0 <= ny < HEIGHT) or not free[nx][ny]:
                            break
                        door = door_at.get((nx, ny))
                        if door is not None and not bits >> door & 1:
                            break
                        x, y, moved = nx, ny, moved + 1
                    row.append((y * WIDTH + x, moved))
                per_doors.append(row)
            self._moves.append(per_doors)
        # door bits opened by open_door at each cell (4-adjacent doors)
        self._adjacent = [
            sum(1 << i for i, (dx, dy) in enumerate(DOORS)
                if abs(dx - c % WIDTH) + abs(dy - c // WIDTH) == 1)
            for c in range(WIDTH * HEIGHT)
        ]
        self._door_at = door_at
        self._goal = GOAL[1] * WIDTH + GOAL[0]
        self.cell = START[1] * WIDTH + START[0]
        self.door_bits = 0
        self.distance = 0
        self._u = 0.5  # the uniform behind the current perceived-distance noise
        sigma = self.params.distance_noise
        # noise < -k+0.5 or >= k-0.5 moves the rounded distance by k: u-quantiles per k
        self._normal = NormalDist(0.0, sigma) if sigma > 0 else None
        if sigma > 0:
            self._shift = [(self._normal.cdf(k - 0.5), k) for k in range(1, N_DIST + 1)]
        else:
            self._shift = []
        self.t = 0

    @property
    def x(self) -> int:
        return self.cell % WIDTH

    @property
    def y(self) -> int:
        return self.cell // WIDTH

    @property
    def doors(self) -> tuple[bool, bool]:
        return (bool(self.door_bits & 1), bool(self.door_bits & 2))

    # -- core dynamics ------------------------------------------------------------------
    @property
    def perceived(self) -> float:
        """The perceived distance: true distance plus ``sigma * Phi^-1(u)``."""
        if self._normal is None:
            return float(self.distance)
        u = min(max(self._u, 1e-300), 1.0 - 1e-16)
        return self.distance + self._normal.inv_cdf(u)

    def _bucket(self) -> int:
        """Rounded perceived distance (half up) clipped to 0..N_DIST-1, from ``u`` alone:
        the noise is >= k - 0.5 iff ``u >= Phi((k - 0.5) / sigma)``, and < -(k - 0.5) iff
        ``u < 1 - Phi((k - 0.5) / sigma)``."""
        u = self._u
        shift = 0
        for q, k in self._shift:  # increasing k; stops at the first band u is inside
            if u >= q:
                shift = k
            elif u < 1.0 - q:
                shift = -k
            else:
                break
        d = self.distance + shift
        return 0 if d < 0 else (N_DIST - 1 if d >= N_DIST else d)

    def _state_index(self) -> int:
        return (self.cell * N_DIST + self._bucket()) * 4 + self.door_bits

    def _perceive(self) -> None:
        self._u = self._rng.random()

    def reset_index(self, *, seed: int | None = None) -> int:
        rng = self._begin_episode(seed)
        p = self.params
        self.cell = START[1] * WIDTH + START[0]
        self.door_bits = (rng.random() < p.door_open_p) | ((rng.random() < p.door_open_p) << 1)
        self.distance = 0
        self.t = 0
        self._fast = self.person_has("fast")
        self._open = self.person_has("open")
        self._gait, self._asked_at, self._opened = 0, -1, False
        self._perceive()
        return self._state_index()

    def step_index(self, action: int) -> tuple[int, float, bool, bool]:
        p = self.params
        rng = self._rng
        reward = p.step_reward
        if action == OPEN_DOOR:
            moved = 0
            closed = self._adjacent[self.cell] & ~self.door_bits
            if closed:
                opened = self._open and rng.random() >= p.refuse_p
                if opened:
                    self.door_bits |= closed
                self._asked_at, self._opened = self.t + 1, opened  # cue: asked at a door
        else:
            self.cell, moved = self._moves[self.cell][self.door_bits][action]
        # the person follows the trail
        walked = moved or self.distance  # the person walks (a cue) unless both stand still
        if self._fast and rng.random() >= p.slow_step_p:
            self.distance = 0
            self._gait = 2 if walked else 0
        else:
            d = self.distance + moved - 1
            self.distance = d if d > 0 else 0
            self._gait = 1 if walked else 0
        if self.distance > 1:
            reward += p.distance_penalty
            self.distance = 0  # the robot waits until the person has caught up
        self.t += 1
        terminated = self.cell == self._goal
        if terminated:
            reward += p.goal_reward
        truncated = not terminated and self.t >= p.max_steps
        self._u = u = rng.random()
        d = self.distance
        shift = self._shift
        if d > 2 or (shift and (u >= shift[0][0] or u < 1.0 - shift[0][0])):
            d = self._bucket()  # |noise| >= 0.5 moves the rounding (never at sigma = 0.05)
        return (self.cell * 3 + d) * 4 + self.door_bits, reward, terminated, truncated

    def cues(self) -> tuple[float, float]:
        """What a camera on the robot sees of the person at the last transition, as
        ``(fast, open)`` (see the module docstring): the gait when the person walked, the
        reaching for the door when asked at a closed one, NaN otherwise. A tuple: cheaper to
        build at every evidence step than an array, and read the same by the sources."""
        return (_GAIT_CUE[self._gait],
                (1.0 if self._opened else 0.0) if self._asked_at == self.t else _NAN)

    def state_features(self) -> np.ndarray:
        """``(504, 18)`` float32: one-hot x, one-hot y, one-hot distance bucket, door bits."""
        n = self.n_discrete_states
        idx = np.arange(n)
        doors, rest = idx % 4, idx // 4
        dist, cell = rest % N_DIST, rest // N_DIST
        x, y = cell % WIDTH, cell // WIDTH
        out = np.zeros((n, WIDTH + HEIGHT + N_DIST + 2), dtype=np.float32)
        out[idx, x] = 1.0
        out[idx, WIDTH + y] = 1.0
        out[idx, WIDTH + HEIGHT + dist] = 1.0
        out[:, -2] = doors & 1
        out[:, -1] = doors >> 1
        return out

    def transition_model(self):
        """The MDP over the 504 state indices for the current person (a fixed combination):
        a :class:`capframe.planning.TabularModel` built from the same move table and rules
        as :meth:`step_index`. The perceived distance is taken to be the true one: the
        noise moves the rounded distance only when ``|noise| >= 0.5``, which at the
        default sigma = 0.05 has probability 1.5e-23 per step (the model's ``note`` gives
        it for the task's sigma). The time limit is not part of the model."""
        from capframe.planning import TabularModel

        if self.random_capabilities:
            raise ValueError("transition_model needs a fixed person: build the task with "
                             "capabilities=<a combination>, not None")
        p = self.params
        fast, can_open = self.person_has("fast"), self.person_has("open")
        n = self.n_discrete_states
        probs = np.zeros((n, 9, n))
        rewards = np.zeros((n, 9))
        for s in range(n):
            bits, d, cell = s % 4, (s // 4) % N_DIST, s // (4 * N_DIST)
            for a in range(9):
                if a == OPEN_DOOR:
                    cell2, moved = cell, 0
                    closed = self._adjacent[cell] & ~bits
                    doors = ([(1.0 - p.refuse_p, bits | closed), (p.refuse_p, bits)]
                             if closed and can_open else [(1.0, bits)])
                else:
                    cell2, moved = self._moves[cell][bits][a]
                    doors = [(1.0, bits)]
                behind = max(0, d + moved - 1)
                person = ([(1.0 - p.slow_step_p, 0), (p.slow_step_p, behind)] if fast
                          else [(1.0, behind)])
                for pd, bits2 in doors:
                    for pp, d2 in person:
                        r = p.step_reward
                        if d2 > 1:
                            r += p.distance_penalty
                            d2 = 0
                        if cell2 == self._goal:
                            r += p.goal_reward
                        else:
                            probs[s, a, (cell2 * N_DIST + d2) * 4 + bits2] += pd * pp
                        rewards[s, a] += pd * pp * r
        sigma = p.distance_noise
        miss = math.erfc(0.5 / (sigma * math.sqrt(2.0))) if sigma > 0 else 0.0
        return TabularModel(probs, rewards, note=f"perceived distance taken as the true one; "
                                                 f"P(|noise| >= 0.5) = {miss:.2g} per step")

    def vector_steps(self, combinations):
        """The lock-step path (:mod:`capframe_plugins.tasks.navigation_vector`)."""
        from capframe_plugins.tasks.navigation_vector import NavigationSteps

        return NavigationSteps(self, combinations)

    def compiled_steps(self):
        """The compiled lock-step path (:mod:`capframe_plugins.tasks.navigation_kernel`),
        or None without numba."""
        from capframe.lockstep.compiled import optional_kernel

        return optional_kernel("capframe_plugins.tasks.navigation_kernel", self)

    # -- gymnasium side -----------------------------------------------------------------
    def observation(self) -> np.ndarray:
        return np.array([self.x, self.y, self.perceived, self.doors[0], self.doors[1]],
                        dtype=np.float32)

    def discretize(self, observation) -> int:
        x, y, dist, d1, d2 = (float(v) for v in observation)
        d = int(dist + 0.5)
        d = min(max(d, 0), N_DIST - 1)
        return ((int(y) * WIDTH + int(x)) * N_DIST + d) * 4 + int(d1 > 0.5) + 2 * int(d2 > 0.5)

    def render(self):
        rows = []
        for y in range(HEIGHT - 1, -1, -1):
            row = []
            for x in range(WIDTH):
                c = _cell(x, y)
                if (x, y) == (self.x, self.y):
                    c = "R"
                elif (x, y) in self._door_at:
                    c = "_" if self.door_bits >> self._door_at[(x, y)] & 1 else "D"
                elif c == "S":
                    c = "."
                row.append(c)
            rows.append(" ".join(row))
        return "\n".join(rows) + f"\ndistance={self.distance} t={self.t}\n"


def _factory(params: NavigationParams, capabilities=None) -> NavigationTask:
    return NavigationTask(capabilities=capabilities, params=params)


SPEC = ComponentSpec(
    name="navigation", kind="task", factory=_factory, params=NavigationParams,
    gym_id="capframe/Navigation-v0",
    description="paper §V-A: lead a person over a 7x6 map with two doors (fast, open)")
"""The component, with its gymnasium id (declared here only)."""
register_gym_id(SPEC)  # gymnasium.make(SPEC.gym_id) works once this module is imported


@capframe.hookimpl
def capframe_register_tasks():
    return [SPEC]
