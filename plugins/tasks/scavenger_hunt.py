r"""The Scavenger Hunt game of the paper (§VI-A), simulated: the robot leads a person through
six rooms and, in every room, decides with them whether each of four targets is there.

The paper ran it on a real TIAGo with a real person; its text gives the rooms, targets,
capabilities, actions, the state variables and the reward list, but not the building, the
object distribution, the person's error rates or ``C(a)``. What is the paper's and what is
ours:

Paper (kept exactly): six rooms; targets ``red_ball`` (a blue or orange decoy ball may stand
where it may be: telling it apart needs ``color``), ``chickpeas`` (anyone sees them),
``breadsticks`` (far from the room centre: needs ``sight``), ``speaker`` (hidden, playing:
needs ``sound``); capabilities ``fast``, ``color``, ``sight``, ``sound`` (16 combinations);
actions ``drive_slow``, ``drive_fast``, ``ask``, ``inform``, ``accept``, ``reject``; the
layout drawn each episode from a distribution the robot knows (here: learns in pre-training),
the places unknown to it; the rewards, default 0, with ``d`` the person's distance and
``d_max = 4``:

=================================================  ======  ======  ======
                                                   accept  inform  reject
=================================================  ======  ======  ======
object in the room, its location correctly given     80      60      40
object not in the room, no false positive            30      20      10
=================================================  ======  ======  ======

``drive_fast`` -1 and ``drive_slow`` -2 when ``d <= d_max`` after the drive, -20 and -10
when ``d > d_max``.

Ours (decisions where the paper is silent; every number is a :class:`ScavengerHuntParams`
field):

* **Tour.** The rooms lie on a fixed tour 0 -> 1 -> ... -> 5 with one corridor waypoint
  between consecutive rooms; ``place`` 0..10 (even: room ``place // 2``, odd: the corridor
  after it). A drive moves to the next waypoint (one step at either speed: the paper's
  speed advantage is in the rewards, -1 against -2). The *current navigation goal* is the
  next room on the tour, a function of the place: it is in the observation but adds nothing
  to the state index.
* **Checks.** In every room the robot settles each of the four targets in turn (the state's
  *target*): ``ask`` (the person answers Yes/No, reward 0; the *latest answer* is then in the
  state), then ``accept`` (trust it) or ``reject`` (scan the area itself); or ``inform`` (scan
  at once and tell the person). The robot's own scan is always right (its vision and sound
  detection; the paper's text gives no error rate). Accepting a wrong answer earns 0; a wrong
  "yes" also makes the robot believe it found the object. Every target is checked in every
  room, found or not: with checks only for objects not yet found, missing an object would
  *add* later checks worth 10-30 each, and a return-maximising robot would learn to miss
  objects on purpose. The *objects found so far* (four bits, what the robot believes; in the
  observation, in the tabular index only with ``found_in_state``) tell when an object
  cannot be in the room. Driving on is valid only once the room's four
  targets are settled; the episode ends (``terminated``) when the last room's are.
* **Action validity** (``has_action_validity``): with a target and no answer, ``ask`` and
  ``inform``; with an answer, ``accept`` and ``reject``; otherwise (room settled, corridor)
  ``drive_slow`` and ``drive_fast``. Learners choose only valid actions. An invalid action
  given to ``step`` anyway (gymnasium users, random agents) is a no-op: reward 0, one step of
  time passes; ``max_steps`` truncates.
* **Layout.** Each target is in exactly one room, drawn independently from its row of the
  distribution (defaults below; ours). Each room where the red ball may be but is not holds a
  decoy (blue or orange) with ``decoy_p`` = 0.5.
* **Person.** A person with ``fast`` keeps up at both speeds (``d`` stays 0). A person
  without it falls ``lag_m`` = 5 m behind per fast drive (> ``d_max``: one fast drive already
  costs -20), keeps the gap during a slow drive (the robot's slow speed is their pace: the
  drive after a fast one costs -10) and closes ``catch_up_m`` = 5 m at every step the
  robot stands in a room (checks, no-ops). Answers: a person who can perceive the target
  answers correctly with ``answer_accuracy`` = 0.95; one who cannot guesses "yes" with
  ``guess_yes_p`` = 0.5, whatever the truth (the answer carries no information).
  Perceiving needs ``color`` for the red ball *when a ball (red or decoy) is in the room*
  (in a room without any ball everyone sees there is none), nothing for chickpeas,
  ``sight`` for breadsticks and ``sound`` for the speaker. The paper's person answers on a
  smartphone, so the answer does not depend on the distance.
* **C(a).** ``C(drive_fast) = {fast}``; all other actions need nothing. ``ask``/``accept``
  serve all four targets, and ``C(a)`` is per action, not per state: requiring ``color``,
  ``sight`` or ``sound`` for them would stop the robot from trusting a person without
  ``sound`` about the chickpeas too. The perceptual capabilities are still *estimated*
  (their policies differ at the checks, see below), they just gate no action.

Why each capability changes the optimal policy (tested on pre-trained policies): with a
person who perceives the target, asking and accepting earns 0.95 x 80 = 76 (object there) or
0.95 x 30 = 28.5 (not there), more than informing (60 / 20) even one step later (undiscounted,
gamma = 1 as in the configs: with gamma = 0.95 the delay of asking costs more than it gains
and the optimal robot informs most of the time, see docs/results/scavenger-hunt.md); with one who
guesses, the answer is worthless and informing wins (60 q + 20 (1 - q) against at most
0.5 max(80 q, 10 + 30 q) + 0.5 max(30 - 30 q, 10 + 30 q), q = P(object in this room | state)).
A person with ``fast`` makes ``drive_fast`` worth one more than ``drive_slow``; without it
``drive_fast`` costs 18 more.

State index (tabular learners): ``place`` (11) x ``target`` (4 targets + "settled", 5) x
``answer`` (none/yes/no, 3) x distance bucket (0 m, up to ``d_max``, beyond; 3) = 495
indices, 107 of them reachable (seen in 10^6 random valid steps with random persons: checks
happen only in rooms, corridors only drive, and with 5 m steps the middle distance bucket
needs other ``lag_m`` / ``catch_up_m``). The found bits are in the observation (the paper's
state) but by default not in the index (``found_in_state``): they never change which check
is best (asking a person who perceives the target wins whether or not the object can be
here, informing wins otherwise), only the values, and multiplying the states by 16 left the
online learner, which must find out per state whether asking this person pays, adapting 16
times more slowly: within 100 episodes the estimate then only mirrored the initial policy
(docs/results/scavenger-hunt.md has the measurements). ``found_in_state = true`` gives the 7,920-index
encoding (1,520 reachable). Pre-training the 17 policies takes a few minutes on two cores
either way. The distance is reported exactly (the paper's Bluetooth estimate has no stated
noise).

Observation (float32): ``[place, navigation goal (next room, 6 after the last), target
(4 = settled), answer (0 none, 1 yes, 2 no), distance in m, found_red_ball, found_chickpeas,
found_breadsticks, found_speaker]``.
"""

from __future__ import annotations

import attrs
import gymnasium as gym
import numpy as np

import capframe
from capframe.interfaces import Task
from capframe.interfaces.task import params_with_overrides
from capframe.plugins import register_gym_id
from capframe.registry import ComponentSpec
from capframe.validators import non_negative, positive, unit_interval

N_ROOMS = 6
N_PLACES = 2 * N_ROOMS - 1  # rooms and the corridor waypoints between them
TARGETS = ("red_ball", "chickpeas", "breadsticks", "speaker")
NEEDS = ("color", None, "sight", "sound")  # capability a person needs to perceive each target
SETTLED = len(TARGETS)  # "target" value once the room's four targets are settled
NO_ANSWER, YES, NO = 0, 1, 2
N_DIST = 3  # distance buckets: 0, (0, d_max], > d_max

DRIVE_SLOW, DRIVE_FAST, ASK, INFORM, ACCEPT, REJECT = range(6)


def _distribution(instance, attribute, value):
    if len(value) != N_ROOMS or any(not 0.0 <= p <= 1.0 for p in value) \
            or abs(sum(value) - 1.0) > 1e-9:
        raise ValueError(f"{attribute.name} must be {N_ROOMS} probabilities (one per room, "
                         f"each in [0, 1]) that sum to 1, got {value!r}")


def _dist_field(default):
    return attrs.field(default=default, converter=lambda v: tuple(float(p) for p in v),
                       validator=_distribution)


@attrs.frozen
class ScavengerHuntParams:
    """Parameters of the Scavenger Hunt; rewards and ``d_max`` are the paper's (§VI-A), the
    rest ours (the module docstring gives the reasons)."""

    max_steps: int = attrs.field(default=100, validator=positive)
    """Time limit per episode (``truncated``); a tour of valid actions takes 34 to 58."""
    d_max: float = attrs.field(default=4.0, validator=positive)
    """Desired maximum human-robot distance (m)."""
    lag_m: float = attrs.field(default=5.0, validator=non_negative)
    """Metres a person without ``fast`` falls behind per fast drive."""
    catch_up_m: float = attrs.field(default=5.0, validator=non_negative)
    """Metres such a person closes at every step the robot does not drive."""
    answer_accuracy: float = attrs.field(default=0.95, validator=unit_interval)
    """P(correct answer) for a person who can perceive the target."""
    guess_yes_p: float = attrs.field(default=0.5, validator=unit_interval)
    """P("yes") for a person who cannot perceive it, whatever the truth."""
    decoy_p: float = attrs.field(default=0.5, validator=unit_interval)
    """P(a decoy ball) in each room where the red ball may be but is not."""
    red_ball_rooms: tuple[float, ...] = _dist_field((0.4, 0.0, 0.3, 0.0, 0.3, 0.0))
    """P(red ball in room r), r = 0..5."""
    chickpeas_rooms: tuple[float, ...] = _dist_field((1 / 6,) * 6)
    """P(chickpeas in room r): anywhere."""
    breadsticks_rooms: tuple[float, ...] = _dist_field((0.1, 0.3, 0.1, 0.3, 0.1, 0.1))
    """P(breadsticks in room r)."""
    speaker_rooms: tuple[float, ...] = _dist_field((0.0, 0.0, 0.2, 0.2, 0.3, 0.3))
    """P(speaker in room r)."""
    found_in_state: bool = False
    """Whether the found bits are part of the discrete state index (7,920 states instead of
    495). They are in the observation either way (the paper's state); they change values,
    not the best check, and in the index they make online learning slower (each state is
    visited less often; docs/results/scavenger-hunt.md)."""
    reward_drive_fast: float = -1.0
    """``drive_fast`` with ``d <= d_max`` after it."""
    reward_drive_slow: float = -2.0
    """``drive_slow`` with ``d <= d_max`` after it."""
    reward_drive_fast_far: float = -20.0
    """``drive_fast`` with ``d > d_max``."""
    reward_drive_slow_far: float = -10.0
    """``drive_slow`` with ``d > d_max``."""
    reward_found: tuple[float, ...] = attrs.field(default=(80.0, 60.0, 40.0),
                                                  converter=tuple)
    """accept, inform, reject: the object is in the room and correctly located."""
    reward_absent: tuple[float, ...] = attrs.field(default=(30.0, 20.0, 10.0),
                                                   converter=tuple)
    """accept, inform, reject: the object is not in the room and no false positive."""

    def __attrs_post_init__(self):
        for name in ("reward_found", "reward_absent"):
            if len(getattr(self, name)) != 3:
                raise ValueError(f"{name} must be 3 rewards (accept, inform, reject), "
                                 f"got {getattr(self, name)!r}")

    @property
    def distributions(self) -> tuple[tuple[float, ...], ...]:
        """Rows per target (``TARGETS`` order), columns per room."""
        return (self.red_ball_rooms, self.chickpeas_rooms, self.breadsticks_rooms,
                self.speaker_rooms)


def _decode(state: int, n_found: int = 16) -> tuple[int, int, int, int, int]:
    """``(place, target, answer, distance bucket, found bits)`` of a state index (found bits
    0 when they are not in the state, ``n_found = 1``)."""
    state, found = divmod(state, n_found)
    state, dist = divmod(state, N_DIST)
    state, answer = divmod(state, 3)
    place, target = divmod(state, SETTLED + 1)
    return place, target, answer, dist, found


class ScavengerHuntTask(Task):
    """Search six rooms for four targets with a person; see the module docstring."""

    metadata = {"render_modes": ["ansi"]}  # noqa: RUF012 (gymnasium's convention)
    capability_names = ("fast", "color", "sight", "sound")
    action_names = ("drive_slow", "drive_fast", "ask", "inform", "accept", "reject")
    action_requirements = ((), ("fast",), (), (), (), ())
    n_discrete_states = N_PLACES * (SETTLED + 1) * 3 * N_DIST  # x 16 with found_in_state
    has_action_validity = True

    def __init__(self, capabilities=None, params: ScavengerHuntParams | None = None,
                 render_mode: str | None = None, **kwargs):
        self.params = params_with_overrides(ScavengerHuntParams, params, kwargs,
                                            "ScavengerHuntTask")
        super().__init__(capabilities)
        self.render_mode = render_mode
        p = self.params
        self._n_found = 16 if p.found_in_state else 1
        self.n_discrete_states = N_PLACES * (SETTLED + 1) * 3 * N_DIST * self._n_found
        self.observation_space = gym.spaces.Box(
            low=np.zeros(9, dtype=np.float32),
            high=np.array([N_PLACES - 1, N_ROOMS, SETTLED, 2, p.max_steps * p.lag_m,
                           1, 1, 1, 1], dtype=np.float32),
            dtype=np.float32)
        # cumulative distributions for drawing the layout with one uniform per target
        self._cdf = [np.cumsum(row).tolist() for row in p.distributions]
        for c in self._cdf:
            c[-1] = 1.0
        self._ball_rooms = [r for r in range(N_ROOMS) if p.red_ball_rooms[r] > 0.0]
        drive, check, judge = (DRIVE_SLOW, DRIVE_FAST), (ASK, INFORM), (ACCEPT, REJECT)
        self._valid = []
        for s in range(self.n_discrete_states):
            place, target, answer, _, _ = self.decode(s)
            if place % 2 or target == SETTLED:
                self._valid.append(drive)
            else:
                self._valid.append(judge if answer else check)
        self.place = 0
        self.target = 0
        self.answer = NO_ANSWER
        self.distance = 0.0
        self.found = 0
        self.t = 0
        self.layout = (0, 0, 0, 0)
        self.balls = frozenset()
        self._has = {n: False for n in self.capability_names}
        self._fast = False

    # -- the layout and the person --------------------------------------------------------
    def _draw_layout(self, rng) -> None:
        layout = []
        for cdf in self._cdf:
            u = rng.random()
            layout.append(next(r for r, c in enumerate(cdf) if u < c))
        self.layout = tuple(layout)
        balls = {layout[0]}
        for r in self._ball_rooms:
            if r != layout[0] and rng.random() < self.params.decoy_p:
                balls.add(r)
        self.balls = frozenset(balls)
        """Rooms with a ball, red or decoy."""

    def perceives(self, target: int, room: int) -> bool:
        """Whether this episode's person can perceive ``target`` in ``room``."""
        need = NEEDS[target]
        if need is None or self._has[need]:
            return True
        return target == 0 and room not in self.balls  # no ball at all: plain to see

    def _answer(self, target: int, room: int) -> int:
        rng = self._rng
        present = self.layout[target] == room
        if self.perceives(target, room):
            correct = rng.random() < self.params.answer_accuracy
            return YES if present == correct else NO
        return YES if rng.random() < self.params.guess_yes_p else NO

    # -- the fast path --------------------------------------------------------------------
    def _state_index(self) -> int:
        d = self.distance
        bucket = 0 if d <= 0.0 else (1 if d <= self.params.d_max else 2)
        return (((self.place * (SETTLED + 1) + self.target) * 3 + self.answer) * N_DIST
                + bucket) * self._n_found + (self.found if self._n_found > 1 else 0)

    def reset_index(self, *, seed: int | None = None) -> int:
        rng = self._begin_episode(seed)
        self._has = {n: self.person_has(n) for n in self.capability_names}
        self._fast = self._has["fast"]
        self._draw_layout(rng)
        self.place, self.target, self.answer = 0, 0, NO_ANSWER
        self.distance, self.found, self.t = 0.0, 0, 0
        return self._state_index()

    def step_index(self, action: int) -> tuple[int, float, bool, bool]:
        p = self.params
        reward = 0.0
        terminated = False
        in_room = not self.place % 2 and self.target != SETTLED
        moved_fast = drove = False
        if not in_room:
            if action <= DRIVE_FAST and self.place < N_PLACES - 1:
                drove = True
                self.place += 1
                if not self.place % 2:  # arrived in a room: its four targets to settle
                    self.target, self.answer = 0, NO_ANSWER
                moved_fast = action == DRIVE_FAST
        elif self.answer == NO_ANSWER:
            if action == ASK:
                self.answer = self._answer(self.target, self.place // 2)
            elif action == INFORM:
                reward, terminated = self._settle(1, self.layout[self.target] ==
                                                  self.place // 2)
        elif action == ACCEPT:
            present = self.layout[self.target] == self.place // 2
            said_yes = self.answer == YES
            if said_yes:
                self.found |= 1 << self.target  # the robot believes it, right or wrong
            right = said_yes == present
            reward, terminated = self._settle(0, present, right)
        elif action == REJECT:
            reward, terminated = self._settle(2, self.layout[self.target] == self.place // 2)
        # the person: keeps up (fast), or falls behind at a fast drive and catches up
        if self._fast:
            self.distance = 0.0
        elif moved_fast:
            self.distance += p.lag_m
        elif not drove:  # a slow drive keeps the gap: the person's own pace
            self.distance = max(0.0, self.distance - p.catch_up_m)
        if drove:
            far = self.distance > p.d_max
            if action == DRIVE_FAST:
                reward = p.reward_drive_fast_far if far else p.reward_drive_fast
            else:
                reward = p.reward_drive_slow_far if far else p.reward_drive_slow
        self.t += 1
        truncated = not terminated and self.t >= p.max_steps
        return self._state_index(), reward, terminated, truncated

    def _settle(self, how: int, present: bool, right: bool = True) -> tuple[float, bool]:
        """Settle the current target by ``how`` (0 accept, 1 inform, 2 reject); the robot's
        own scan (inform, reject) is always right. Returns ``(reward, terminated)``."""
        p = self.params
        if right:
            reward = (p.reward_found if present else p.reward_absent)[how]
            if present:
                self.found |= 1 << self.target
        else:
            reward = 0.0
        self.target += 1
        self.answer = NO_ANSWER
        return reward, self.target == SETTLED and self.place == N_PLACES - 1

    def decode(self, state_index: int) -> tuple[int, int, int, int, int]:
        """``(place, target, answer, distance bucket, found bits)`` of a state index (found
        bits 0 unless ``found_in_state``)."""
        return _decode(state_index, self._n_found)

    def valid_actions(self, state_index: int):
        return self._valid[state_index]

    def compiled_steps(self):
        """The compiled lock-step path (:mod:`capframe_plugins.tasks.scavenger_hunt_kernel`),
        or None without numba."""
        from capframe.lockstep.compiled import optional_kernel

        return optional_kernel("capframe_plugins.tasks.scavenger_hunt_kernel", self)

    # -- gymnasium side ---------------------------------------------------------------------
    def observation(self) -> np.ndarray:
        f = self.found
        return np.array([self.place, min(self.place // 2 + 1, N_ROOMS), self.target, self.answer,
                         self.distance, f & 1, f >> 1 & 1, f >> 2 & 1, f >> 3 & 1],
                        dtype=np.float32)

    def discretize(self, observation) -> int:
        place, _goal, target, answer, dist, *found = (float(v) for v in observation)
        bucket = 0 if dist <= 0.0 else (1 if dist <= self.params.d_max else 2)
        bits = sum(int(b > 0.5) << j for j, b in enumerate(found))
        return (((int(place) * (SETTLED + 1) + int(target)) * 3 + int(answer)) * N_DIST
                + bucket) * self._n_found + (bits if self._n_found > 1 else 0)

    def render(self):
        room = f"room {self.place // 2}" if not self.place % 2 else \
            f"corridor {self.place // 2}->{self.place // 2 + 1}"
        target = TARGETS[self.target] if self.target < SETTLED else "-"
        answer = ("-", "yes", "no")[self.answer]
        found = [n for j, n in enumerate(TARGETS) if self.found >> j & 1]
        where = ", ".join(f"{n}@{r}" for n, r in zip(TARGETS, self.layout))
        return (f"{room} target={target} answer={answer} distance={self.distance:g} m "
                f"found={found} t={self.t}\nlayout: {where}; balls in {sorted(self.balls)}\n")


def _factory(params: ScavengerHuntParams, capabilities=None) -> ScavengerHuntTask:
    return ScavengerHuntTask(capabilities=capabilities, params=params)


SPEC = ComponentSpec(
    name="scavenger-hunt", kind="task", factory=_factory, params=ScavengerHuntParams,
    gym_id="capframe/ScavengerHunt-v0",
    description="paper §VI-A: search six rooms for four targets with a person "
                "(fast, color, sight, sound)")
"""The component, with its gymnasium id (declared here only)."""
register_gym_id(SPEC)  # gymnasium.make(SPEC.gym_id) works once this module is imported


@capframe.hookimpl
def capframe_register_tasks():
    return [SPEC]
