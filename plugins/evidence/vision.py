r"""Vision evidence: a detector looks at the person and scores each capability; a declared
detector model turns the scores into log-likelihoods over the ``2**k`` combinations, which
the session adds to the same posterior as the policy evidence (the paper's §I suggests
computer vision as a further source for its Bayesian estimate; the rest is our model).

Pipeline, for each evidence pair of a batch::

    extra (the task's cue, or a camera frame) --detector--> scores s (k floats, NaN: unseen)
    L[c] = sum_pairs sum_{j: s_j seen} log P(s_j | c_j)          (c_j: bit j of combination c)

**What the detector sees.** ``batch.extras[i]`` is the task's
:meth:`~capframe.interfaces.Task.cues` of the transition that followed action ``a_i`` (the
source sets ``uses_extras``, so the agent asks for it). With no ``detector`` callable the
source uses a :class:`SimulatedDetector` on the cue vector: a cue ``>= 0.5`` (capability
displayed) gives a score drawn from the "present" class of the declared model, a cue
``< 0.5`` one from the "absent" class, NaN stays NaN. Its noise comes from
``context.rng`` (seeded by the experiment per trial, combination and agent). A real
detector is any callable ``frame -> k scores`` (see :class:`VisionEvidence`), e.g. a small
torch model, and :func:`calibrate` fits the detector model from labelled frames.

**Detector models** (:class:`VisionParams`; each per-capability field takes one value for all
capabilities or one per capability):

* ``gaussian`` (default): ``s_j | c_j = 1 ~ N(mean_present, sd_present)``,
  ``s_j | c_j = 0 ~ N(mean_absent, sd_absent)``: a calibrated score distribution.
* ``binary``: the detector fires when ``s_j >= threshold``; ``P(fire | c_j = 1) =
  sensitivity``, ``P(no fire | c_j = 0) = specificity``.

Either class likelihood is mixed with the other class with weight ``lapse`` (default 0.05):
``P(s | c_j = 1) = (1 - lapse) p_present(s) + lapse p_absent(s)``. Like the policy
evidence's mixture, this bounds what one frame can do (``|log ratio| <= log((1 -
lapse) / lapse)``), so one confident false detection never rules a combination out; it
also covers behaviour that hides a capability (navigation's capable person takes a slow
step with P = 0.05, and refuses a door with P = 0.05, so the default equals those rates).

Decisions where the paper is silent, all ours:

* **Batch, not per step.** The source scores the same batches of ``l`` non-exploratory pairs
  as the policy evidence (Alg. 1), so both move the posterior at the same steps and a
  contribution record can set them side by side. Exploratory steps are not seen (the
  session drops them before any source looks); a robot that wants every frame scores it
  itself: ``session.add_evidence(src.log_likelihood_of_scores(src.score_extras([frame])),
  "vision")``, which moves the posterior exactly as the same frames in a batch would.
* **Capabilities independent given the combination**: one score per capability, each
  depending on its own bit only, so ``L`` is a sum over capabilities.
* **Unseen is not evidence**: NaN scores (nothing seen) add nothing, to every combination.
* Weighting (tempering) and switching the source off are the session's fusion controls,
  the same for every source (``weight`` and ``enabled`` in each ``[[evidence]]`` table).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import attrs
import numpy as np

import capframe
from capframe.errors import ConfigError
from capframe.interfaces import EvidenceBatch, EvidenceSource
from capframe.registry import ComponentSpec
from capframe.validators import non_negative, one_of

MODELS = ("gaussian", "binary")


def _floats(value) -> tuple[float, ...]:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return (float(value),)
    return tuple(float(v) for v in value)


def _each(check: Callable[[float], bool], what: str):
    def validate(instance, attribute, value):
        if len(value) == 0:
            raise ValueError(f"{attribute.name}: give one value, or one per capability")
        bad = [v for v in value if not check(v)]
        if bad:
            raise ValueError(f"{attribute.name} must be {what}, got {bad[0]!r}")
    return validate


_finite = _each(math.isfinite, "finite")
_positive = _each(lambda v: math.isfinite(v) and v > 0, "positive and finite")
_probability = _each(lambda v: 0.0 < v < 1.0, "a probability in (0, 1)")


def _lapse(instance, attribute, value):
    if not 0.0 <= value < 0.5:
        raise ValueError(f"lapse must lie in [0, 0.5) (0: trust every score fully), got {value!r}")


@attrs.frozen
class VisionParams:
    """The declared detector model (one value for all capabilities, or one per capability)."""

    model: str = attrs.field(default="gaussian", validator=one_of(MODELS))
    """``gaussian`` (a calibrated score distribution per class) or ``binary`` (a detector
    that fires or not, with a sensitivity and specificity)."""
    mean_present: float | tuple[float, ...] = attrs.field(default=1.0, converter=_floats,
                                                          validator=_finite)
    """gaussian: mean score when the person has the capability."""
    mean_absent: float | tuple[float, ...] = attrs.field(default=0.0, converter=_floats,
                                                         validator=_finite)
    """gaussian: mean score when the person lacks it."""
    sd_present: float | tuple[float, ...] = attrs.field(default=0.5, converter=_floats,
                                                        validator=_positive)
    """gaussian: standard deviation of the score when present."""
    sd_absent: float | tuple[float, ...] = attrs.field(default=0.5, converter=_floats,
                                                       validator=_positive)
    """gaussian: standard deviation of the score when absent."""
    sensitivity: float | tuple[float, ...] = attrs.field(default=0.9, converter=_floats,
                                                         validator=_probability)
    """binary: P(fires | capability present)."""
    specificity: float | tuple[float, ...] = attrs.field(default=0.9, converter=_floats,
                                                         validator=_probability)
    """binary: P(does not fire | capability absent)."""
    threshold: float = attrs.field(default=0.5, validator=lambda i, a, v: _finite(i, a, [v]))
    """binary: a score ``>= threshold`` counts as firing."""
    lapse: float = attrs.field(default=0.05, validator=_lapse)
    """Mixture weight of the other class in each class likelihood (bounds one frame's
    effect; see the module docstring)."""
    seed: int = attrs.field(default=0, validator=non_negative)
    """Seed of the simulated detector's noise when the context brings no ``rng`` (outside
    an experiment, which seeds one per trial)."""

    def per_capability(self, k: int, names: Sequence[str] = ()) -> dict[str, np.ndarray]:
        """Each per-capability field as a length-``k`` array (one value is broadcast)."""
        out = {}
        fields = (("mean_present", "mean_absent", "sd_present", "sd_absent")
                  if self.model == "gaussian" else ("sensitivity", "specificity"))
        for f in fields:
            v = getattr(self, f)
            if len(v) not in (1, k):
                raise ConfigError(
                    f"vision evidence: {f} has {len(v)} values; give one, or one per capability "
                    f"({k}: {', '.join(names) or 'in bit order'})")
            out[f] = np.broadcast_to(np.asarray(v, dtype=np.float64), (k,)).copy()
        return out


class DetectorModel:
    """``log P(score_j | c_j = 1)`` and ``log P(score_j | c_j = 0)`` for a score matrix."""

    def __init__(self, params: VisionParams, k: int, names: Sequence[str] = ()):
        self.params = params
        self.k = k
        self.values = v = params.per_capability(k, names)
        with np.errstate(divide="ignore"):  # lapse 0: log 0 = -inf drops that term
            self._keep, self._mix = math.log1p(-params.lapse), np.log(params.lapse)
        if params.model == "gaussian":  # log N(s; m, sd) = -0.5 ((s - m) / sd)^2 + c
            self._gauss = [(v[f"mean_{c}"], 1.0 / v[f"sd_{c}"],
                            -np.log(v[f"sd_{c}"]) - 0.5 * math.log(2.0 * math.pi))
                           for c in ("present", "absent")]
        else:  # log P(fire | class), log P(quiet | class)
            sens, spec = v["sensitivity"], v["specificity"]
            self._fire = (np.log(sens), np.log1p(-spec))
            self._quiet = (np.log1p(-sens), np.log(spec))

    def class_log_likelihoods(self, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(log P(s | present), log P(s | absent))``, each shaped like ``scores``
        ``(n, k)``, with 0 where a score is NaN (unseen)."""
        s = np.asarray(scores, dtype=np.float64)
        seen = ~np.isnan(s)
        s = np.where(seen, s, 0.0)
        if self.params.model == "gaussian":  # log densities: no underflow far in a tail
            (m1, r1, c1), (m0, r0, c0) = self._gauss
            z1, z0 = (s - m1) * r1, (s - m0) * r0
            g1, g0 = c1 - 0.5 * z1 * z1, c0 - 0.5 * z0 * z0
        else:
            fire = s >= self.params.threshold
            g1 = np.where(fire, self._fire[0], self._quiet[0])
            g0 = np.where(fire, self._fire[1], self._quiet[1])
        keep, mix = self._keep, self._mix
        l1 = np.logaddexp(keep + g1, mix + g0)
        l0 = np.logaddexp(keep + g0, mix + g1)
        return np.where(seen, l1, 0.0), np.where(seen, l0, 0.0)

    def sample(self, displayed: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Scores of a detector that follows this model, for displayed (True) / not (False)."""
        v = self.values
        displayed = np.asarray(displayed, dtype=bool)
        if self.params.model == "gaussian":
            mean = np.where(displayed, v["mean_present"], v["mean_absent"])
            sd = np.where(displayed, v["sd_present"], v["sd_absent"])
            return mean + sd * rng.standard_normal(displayed.shape)
        p_fire = np.where(displayed, v["sensitivity"], 1.0 - v["specificity"])
        return (rng.random(displayed.shape) < p_fire).astype(np.float64)


class SimulatedDetector:
    """A detector on the task's cue vectors that behaves exactly as the declared model says
    (a well-calibrated detector): cue ``>= 0.5`` draws a "present" score, ``< 0.5`` an
    "absent" one, NaN stays NaN."""

    def __init__(self, model: DetectorModel, rng: np.random.Generator):
        self.model = model
        self.rng = rng

    def batch(self, cues: np.ndarray) -> np.ndarray:
        cues = np.asarray(cues, dtype=np.float64)
        if cues.ndim != 2 or cues.shape[1] != self.model.k:
            raise ConfigError(f"the simulated detector reads the task's cue vectors, one value "
                              f"per capability ({self.model.k}); got cues of shape "
                              f"{cues.shape[1:]} (a task that shows frames needs a detector "
                              "callable: VisionEvidence(params, detector=...))")
        seen = ~np.isnan(cues)
        if not seen.any():
            return cues
        scores = self.model.sample(np.where(seen, cues, 0.0) >= 0.5, self.rng)
        return np.where(seen, scores, np.nan)

    def __call__(self, cue) -> np.ndarray:
        return self.batch(np.asarray(cue, dtype=np.float64)[None, :])[0]


class VisionEvidence(EvidenceSource):
    """Scores a batch's extras with a detector and the declared detector model.

    ``detector``: ``None`` (the simulated detector on the task's cue vectors) or any callable
    ``extra -> k scores`` (a frame to per-capability scores; NaN for not seen). With
    ``batched=True`` it is called once per batch on the stacked extras and returns
    ``(n, k)`` (cheaper for a torch model). A third-party package registers its own
    detector by returning ``VisionEvidence(params, detector=...)`` from its factory.
    """

    name = "vision"
    uses_extras = True

    def __init__(self, params: VisionParams | None = None,
                 detector: Callable[[Any], Any] | None = None, batched: bool = False):
        self.params = params or VisionParams()
        self.detector = detector
        self.batched = batched
        self.last_scores: np.ndarray | None = None
        """The scores of the last batch's seen pairs, ``(n, k)`` (for inspection)."""

    def bind(self, context) -> None:
        super().bind(context)
        space = context.capability_space
        task = context.task
        if self.detector is None and task is not None and not getattr(task, "has_cues", False):
            raise ConfigError(
                f"the 'vision' evidence source sees the person through the task's cues, but "
                f"task {type(task).__name__} shows none (Task.has_cues is False); a task shows "
                "them by overriding Task.cues() (see docs/plugins.md)")
        self.model = DetectorModel(self.params, space.k, space.names)
        self._bits = space.bits
        if self.detector is None:
            rng = context.rng if context.rng is not None else \
                np.random.default_rng(self.params.seed)
            self._detect, self._batched = SimulatedDetector(self.model, rng).batch, True
        else:
            self._detect, self._batched = self.detector, self.batched

    def score_extras(self, extras: Sequence) -> np.ndarray:
        """``(n, k)`` scores of the extras that are not None (nothing seen)."""
        seen = [e for e in extras if e is not None]
        k = self.model.k
        if not seen:
            return np.empty((0, k))
        if self._batched:  # np.array stacks equal-shaped cues (tuples or arrays) at once
            scores = np.asarray(self._detect(np.array(seen)), dtype=np.float64)
        else:
            scores = np.array([np.asarray(self._detect(e), dtype=np.float64).reshape(-1)
                               for e in seen])
        if scores.shape != (len(seen), k):
            raise ConfigError(f"vision detector returned scores of shape {scores.shape} for "
                              f"{len(seen)} extras; expected ({len(seen)}, {k}): one score "
                              "per capability (NaN for not seen)")
        return scores

    def log_likelihood_of_scores(self, scores: np.ndarray) -> np.ndarray:
        """``L`` over combinations for an ``(n, k)`` score matrix."""
        l1, l0 = self.model.class_log_likelihoods(scores)
        s1, s0 = l1.sum(axis=0), l0.sum(axis=0)
        return self._bits @ s1 + (1.0 - self._bits) @ s0

    def per_capability_log_ratio(self, scores: np.ndarray) -> np.ndarray:
        """``sum log P(s | c_j = 1) / P(s | c_j = 0)`` per capability (what moved which)."""
        l1, l0 = self.model.class_log_likelihoods(scores)
        return (l1 - l0).sum(axis=0)

    def log_likelihood(self, batch: EvidenceBatch) -> np.ndarray:
        scores = self.score_extras(batch.extras)
        self.last_scores = scores
        if len(scores) == 0:
            return np.zeros(len(self._bits))
        return self.log_likelihood_of_scores(scores)


# ------------------------------------------------------------------------------------------
# calibration from labelled frames
# ------------------------------------------------------------------------------------------


def calibrate(detector: Callable[[Any], Any], frames: Sequence, labels, *,
              model: str = "gaussian", threshold: float = 0.5, lapse: float = 0.05,
              batched: bool = False, names: Sequence[str] = ()) -> VisionParams:
    """Fit the detector model of ``detector`` from labelled frames.

    ``labels``: ``(n, k)``, 1 where the person in the frame has capability ``j``, 0 where
    not, NaN where unknown. ``gaussian``: the mean and standard deviation (ddof 1) of the
    seen scores per capability and class, each needing at least 2 frames. ``binary``:
    sensitivity and specificity of ``score >= threshold``, with add-one smoothing (so they
    stay inside (0, 1)), each class needing at least 1 frame. Raises :class:`ConfigError`
    naming the capability and class that has too few frames.
    """
    if model not in MODELS:
        raise ConfigError(f"calibrate: model {model!r} unknown; choose from {list(MODELS)}")
    labels = np.asarray(labels, dtype=np.float64)
    frames = list(frames)
    if labels.ndim != 2 or len(labels) != len(frames):
        raise ConfigError(f"calibrate: labels must be (n_frames, k) with n_frames = "
                          f"{len(frames)}, got shape {labels.shape}")
    k = labels.shape[1]
    bad = ~np.isnan(labels) & (labels != 0) & (labels != 1)
    if bad.any():
        raise ConfigError("calibrate: labels must be 0, 1 or NaN (unknown), got "
                          f"{labels[bad][0]!r}")
    if batched:
        scores = np.asarray(detector(np.stack([np.asarray(f) for f in frames])), dtype=float)
    else:
        scores = np.array([np.asarray(detector(f), dtype=float).reshape(-1) for f in frames])
    if scores.shape != labels.shape:
        raise ConfigError(f"calibrate: the detector gave scores of shape {scores.shape}, "
                          f"labels are {labels.shape}")
    names = tuple(names) or tuple(f"capability {j}" for j in range(k))
    need = 2 if model == "gaussian" else 1
    fitted: dict[str, list[float]] = {}
    for j in range(k):
        known = ~np.isnan(labels[:, j]) & ~np.isnan(scores[:, j])
        pos = scores[known & (labels[:, j] == 1), j]
        neg = scores[known & (labels[:, j] == 0), j]
        for cls, vals in (("present", pos), ("absent", neg)):
            if len(vals) < need:
                raise ConfigError(f"calibrate: {names[j]!r} has {len(vals)} labelled frame(s) "
                                  f"with the capability {cls} and a seen score; the {model} "
                                  f"model needs at least {need} per class")
        if model == "gaussian":
            for key, v in (("mean_present", pos.mean()), ("mean_absent", neg.mean()),
                           ("sd_present", max(pos.std(ddof=1), 1e-6)),
                           ("sd_absent", max(neg.std(ddof=1), 1e-6))):
                fitted.setdefault(key, []).append(float(v))
        else:
            sens = ((pos >= threshold).sum() + 1) / (len(pos) + 2)
            spec = ((neg < threshold).sum() + 1) / (len(neg) + 2)
            fitted.setdefault("sensitivity", []).append(float(sens))
            fitted.setdefault("specificity", []).append(float(spec))
    return VisionParams(model=model, threshold=threshold, lapse=lapse,
                        **{key: tuple(v) for key, v in fitted.items()})


@capframe.hookimpl
def capframe_register_evidence_sources():
    return [ComponentSpec(name="vision", kind="evidence", factory=VisionEvidence, params=VisionParams,
                          description="a detector's per-capability scores of the person, "
                                      "through a declared detector model")]
