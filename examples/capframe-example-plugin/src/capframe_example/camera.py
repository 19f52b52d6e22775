"""The ``grip-camera`` evidence source: a hand detector on the task's camera frames.

The detector fires when the centre of the frame is brighter than its border by more than
``threshold`` (a fist). Its declared model: ``P(fires | grip) = sensitivity``,
``P(no fire | no grip) = specificity``. For a batch, ``L[c]`` sums the log-probability of
each frame's outcome under combination ``c``'s ``grip`` bit; pairs without a frame add
nothing. The session weights it (``weight``) and can switch it off (``enabled``) like any
source.
"""

from __future__ import annotations

import attrs
import numpy as np

import capframe
from capframe.errors import ConfigError
from capframe.interfaces import EvidenceBatch, EvidenceSource
from capframe.registry import ComponentSpec
from capframe.validators import open_unit_interval


@attrs.frozen
class GripCameraParams:
    """The hand detector and its declared reliability."""

    sensitivity: float = attrs.field(default=0.8, validator=open_unit_interval)
    """P(the detector fires | the person can grip)."""
    specificity: float = attrs.field(default=0.8, validator=open_unit_interval)
    """P(the detector stays quiet | the person cannot grip)."""
    threshold: float = 0.5
    """Fires when centre minus border brightness exceeds this."""


def fist_score(frame: np.ndarray) -> float:
    """Centre (2x2) minus border brightness of a 6x6 frame."""
    f = np.asarray(frame, dtype=np.float64)
    centre = f[2:4, 2:4].mean()
    return float(centre - (f.sum() - f[2:4, 2:4].sum()) / (f.size - 4))


class GripCamera(EvidenceSource):
    name = "grip-camera"
    uses_extras = True  # the agent then hands us the task's cues as batch.extras

    def __init__(self, params: GripCameraParams | None = None):
        self.params = params or GripCameraParams()

    def bind(self, context) -> None:
        super().bind(context)
        names = context.capability_space.names
        if "grip" not in names:
            raise ConfigError(f"grip-camera evidence needs a task with a 'grip' capability; "
                              f"this task has {list(names)}")
        self._has_grip = context.capability_space.bits[:, names.index("grip")] == 1

    def log_likelihood(self, batch: EvidenceBatch) -> np.ndarray:
        p = self.params
        fired = [fist_score(f) > p.threshold for f in batch.extras if f is not None]
        n_fire, n_quiet = sum(fired), len(fired) - sum(fired)
        with_grip = n_fire * np.log(p.sensitivity) + n_quiet * np.log(1 - p.sensitivity)
        without = n_fire * np.log(1 - p.specificity) + n_quiet * np.log(p.specificity)
        return np.where(self._has_grip, with_grip, without)


def make_grip_camera(params):
    return GripCamera(params)


@capframe.hookimpl
def capframe_register_evidence_sources():
    return [ComponentSpec(name="grip-camera", kind="evidence", factory=make_grip_camera,
                          params=GripCameraParams,
                          description="example plugin: a hand detector on camera frames")]
