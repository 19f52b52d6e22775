"""The ``handover`` task: hand five cups to a person who may not be able to grip.

* Capability: ``grip`` (the person can hold a cup handed to them).
* Actions: ``place_on_table`` (needs nothing; the person picks the cup up later: +4) and
  ``hand_over`` (needs ``grip``; a person who can grip takes it with P = ``grip_p``: +10,
  otherwise the cup falls: -5 and the cup is tried again).
* State: cups delivered, 0..5 (the episode ends at 5; time limit ``max_steps``).
* Cues: a 6x6 camera frame of the person's hand after every step: a closed fist (the 2x2
  centre ``contrast`` brighter) if they can grip, an open hand otherwise, plus Gaussian pixel
  noise. The noise comes from a camera stream seeded at each reset from the task's
  generator, so asking for frames never changes the dynamics.
"""

from __future__ import annotations

import random

import attrs
import gymnasium as gym
import numpy as np

import capframe
from capframe.interfaces import Task
from capframe.registry import ComponentSpec
from capframe.validators import at_least_one, positive, unit_interval

CUPS = 5
SIZE = 6


@attrs.frozen
class HandoverParams:
    """Parameters of the hand-over task."""

    grip_p: float = attrs.field(default=0.9, validator=unit_interval)
    """Probability that a person who can grip takes the cup."""
    max_steps: int = attrs.field(default=20, validator=at_least_one)
    """Time limit per episode."""
    contrast: float = attrs.field(default=1.0, validator=positive)
    """How much brighter a fist's centre is in the camera frame."""
    pixel_noise: float = attrs.field(default=0.5, validator=positive)
    """Standard deviation of the camera's pixel noise."""


class HandoverTask(Task):
    """Hand cups to a person; see the module docstring."""

    capability_names = ("grip",)
    action_names = ("place_on_table", "hand_over")
    action_requirements = ((), ("grip",))
    n_discrete_states = CUPS + 1
    has_cues = True

    def __init__(self, capabilities=None, params: HandoverParams | None = None):
        self.params = params or HandoverParams()
        super().__init__(capabilities)
        self.observation_space = gym.spaces.Box(0, CUPS, shape=(1,), dtype=np.float32)
        self.cups, self.t = 0, 0
        self._camera = random.Random(0)

    def reset_index(self, *, seed=None):
        rng = self._begin_episode(seed)
        self._camera = random.Random(rng.getrandbits(64))
        self.cups, self.t = 0, 0
        return 0

    def step_index(self, action):
        p = self.params
        self.t += 1
        if action == 1:  # hand over
            taken = self.person_has("grip") and self._rng.random() < p.grip_p
            reward = 10.0 if taken else -5.0
            self.cups += taken
        else:
            reward = 4.0
            self.cups += 1
        terminated = self.cups >= CUPS
        return self.cups, reward, terminated, not terminated and self.t >= p.max_steps

    def observation(self):
        return np.array([self.cups], dtype=np.float32)

    def discretize(self, observation):
        return round(float(observation[0]))

    def cues(self) -> np.ndarray:
        """A camera frame of the person's hand (6x6 float32)."""
        noise = self.params.pixel_noise
        cam = self._camera
        frame = np.array([cam.gauss(0.0, noise) for _ in range(SIZE * SIZE)],
                         dtype=np.float32).reshape(SIZE, SIZE)
        if self.person_has("grip"):
            frame[2:4, 2:4] += self.params.contrast
        return frame


def make_handover(params, capabilities=None):
    return HandoverTask(capabilities, params)


@capframe.hookimpl
def capframe_register_tasks():
    return [ComponentSpec(name="handover", kind="task", factory=make_handover,
                          params=HandoverParams,
                          description="example plugin: hand cups to a person who may not grip")]
