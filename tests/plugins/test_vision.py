"""The vision evidence source: detector models, the simulated detector on task cues, the
navigation task's cues, and calibration of a real detector from labelled frames."""

from __future__ import annotations

import math

import numpy as np
import pytest
from capframe_plugins.evidence.vision import (
    SimulatedDetector,
    VisionEvidence,
    VisionParams,
    calibrate,
)
from capframe_plugins.models.joint import JointCapabilityModel
from capframe_plugins.tasks.navigation import NavigationParams, NavigationTask

from capframe.capabilities import CapabilitySpace
from capframe.config import config_from_mapping
from capframe.errors import ConfigError
from capframe.interfaces import EvidenceBatch, EvidenceContext
from capframe.session import Session

SPACE = CapabilitySpace(("fast", "open"))
NAV = NavigationParams()  # the paper's numbers: slow step and refusal both P = 0.05


def _source(params=None, detector=None, batched=False, rng=None, task=None):
    src = VisionEvidence(params or VisionParams(), detector=detector, batched=batched)
    src.bind(EvidenceContext(capability_space=SPACE, n_actions=9, task=task, rng=rng))
    return src


def _npdf(x, m, s):
    return math.exp(-0.5 * ((x - m) / s) ** 2) / (s * math.sqrt(2 * math.pi))


def _batch(extras):
    n = len(extras)
    return EvidenceBatch.of(list(range(n)), [0] * n, np.ones((n, 9), bool), extras=extras)


# ------------------------------------------------------------------------------------------
# detector models
# ------------------------------------------------------------------------------------------


def test_gaussian_model_by_hand():
    p = VisionParams(mean_present=(1.0, 2.0), mean_absent=(0.0, -1.0), sd_present=0.5,
                     sd_absent=(0.5, 1.5), lapse=0.05)
    src = _source(p)
    scores = np.array([[0.8, np.nan], [0.1, 0.3]])
    got = src.log_likelihood_of_scores(scores)
    lam = 0.05

    def lp(s, present, j):
        m1, s1 = (1.0, 0.5) if j == 0 else (2.0, 0.5)
        m0, s0 = (0.0, 0.5) if j == 0 else (-1.0, 1.5)
        a, b = _npdf(s, m1, s1), _npdf(s, m0, s0)
        return math.log((1 - lam) * a + lam * b) if present else \
            math.log((1 - lam) * b + lam * a)

    for c in range(4):
        fast, opn = bool(c & 1), bool(c & 2)
        want = lp(0.8, fast, 0) + lp(0.1, fast, 0) + lp(0.3, opn, 1)  # NaN adds nothing
        assert got[c] == pytest.approx(want, rel=1e-12)


def test_binary_model_by_hand():
    p = VisionParams(model="binary", sensitivity=0.9, specificity=(0.8, 0.6), threshold=0.5,
                     lapse=0.05)
    src = _source(p)
    got = src.per_capability_log_ratio(np.array([[0.7, 0.2], [0.9, np.nan]]))
    lam = 0.05
    fire = math.log(((1 - lam) * 0.9 + lam * 0.2) / ((1 - lam) * 0.2 + lam * 0.9))
    assert got[0] == pytest.approx(2 * fire, rel=1e-12)
    quiet = math.log(((1 - lam) * 0.1 + lam * 0.6) / ((1 - lam) * 0.6 + lam * 0.1))
    assert got[1] == pytest.approx(quiet, rel=1e-12)


def test_lapse_bounds_what_one_frame_can_do():
    src = _source(VisionParams(lapse=0.05))
    ratio = src.per_capability_log_ratio(np.array([[40.0, -40.0]]))
    bound = math.log(0.95 / 0.05)
    np.testing.assert_allclose(ratio, [bound, -bound], rtol=1e-9)
    # with no lapse the same frame is decisive beyond any bound; a score far in both tails
    # (where both densities underflow as floats) still gives finite log-likelihoods
    bare = _source(VisionParams(lapse=0.0))
    # log N(5; 1, 0.5) - log N(5; 0, 0.5) = 2 (5^2 - 4^2) = 18, over six times the bound
    assert bare.per_capability_log_ratio(np.array([[5.0, np.nan]]))[0] == pytest.approx(18.0)
    ll = bare.log_likelihood_of_scores(np.array([[1e4, 0.0]]))
    assert np.isfinite(ll).all() and ll[1] - ll[0] == pytest.approx(4 * 1e4 - 2,
                                                                    rel=1e-9)


def test_nothing_seen_is_no_evidence():
    src = _source()
    np.testing.assert_array_equal(src.log_likelihood(_batch([None, None])), np.zeros(4))
    np.testing.assert_array_equal(src.log_likelihood(_batch([np.full(2, np.nan)])),
                                  np.zeros(4))
    np.testing.assert_array_equal(src.log_likelihood(_batch([])), np.zeros(4))


@pytest.mark.parametrize("kwargs, match", [
    ({"model": "svm"}, "model"), ({"sd_present": 0.0}, "sd_present"),
    ({"sensitivity": 1.0}, "sensitivity"), ({"lapse": 0.5}, "lapse"),
    ({"mean_absent": ()}, "mean_absent"), ({"mean_present": math.inf}, "finite"),
])
def test_params_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        VisionParams(**kwargs)


def test_per_capability_lengths_are_checked_at_bind():
    with pytest.raises(ConfigError, match=r"mean_present has 3 values.*\(2: fast, open\)"):
        _source(VisionParams(mean_present=(1.0, 1.0, 1.0)))


def test_config_reports_bad_vision_keys():
    with pytest.raises(ConfigError) as exc:
        config_from_mapping({"task": {"name": "navigation"}, "evidence": [
            {"name": "vision", "sd_present": -1.0, "modle": "binary"}]})
    text = str(exc.value)
    assert "evidence[0].modle: unknown key" in text and "did you mean 'model'" in text


def test_config_accepts_lists_per_capability():
    cfg = config_from_mapping({"task": {"name": "navigation"}, "evidence": [
        {"name": "vision", "mean_present": [1.0, 2.0], "sd_absent": 0.3}]})
    assert cfg.evidence[0].params.mean_present == (1.0, 2.0)
    assert cfg.evidence[0].params.sd_absent == (0.3,)


def test_a_task_without_cues_is_refused_by_name():
    from capframe_plugins.tasks.navigation import NavigationTask as Nav

    class Blind(Nav):
        has_cues = False

    with pytest.raises(ConfigError, match="task Blind shows none"):
        _source(task=Blind())


def test_cues_of_the_wrong_length_are_refused_with_the_fix():
    src = _source()
    with pytest.raises(ConfigError, match=r"one value per capability \(2\); got cues of "
                                          r"shape \(3,\).*detector callable"):
        src.log_likelihood(_batch([(1.0, 0.0, 1.0)]))
    with pytest.raises(ConfigError, match="detector callable"):
        src.log_likelihood(_batch([np.zeros((6, 6))]))


def test_a_detector_with_the_wrong_output_shape_is_refused():
    src = _source(detector=lambda frame: np.zeros(3))
    with pytest.raises(ConfigError, match=r"shape \(1, 3\).*expected \(1, 2\)"):
        src.log_likelihood(_batch([np.zeros((4, 4))]))


# ------------------------------------------------------------------------------------------
# the simulated detector follows the declared model
# ------------------------------------------------------------------------------------------


def test_simulated_scores_follow_the_declared_model():
    p = VisionParams(mean_present=(1.0, 3.0), mean_absent=(0.0, -2.0), sd_present=0.5,
                     sd_absent=(0.5, 2.0))
    src = _source(p, rng=np.random.default_rng(7))
    det = SimulatedDetector(src.model, np.random.default_rng(7))
    n = 20_000
    shown = det.batch(np.tile([1.0, 1.0], (n, 1)))
    hidden = det.batch(np.tile([0.0, 0.0], (n, 1)))
    unseen = det.batch(np.tile([np.nan, 0.0], (n, 1)))
    for scores, means, sds in ((shown, (1.0, 3.0), (0.5, 0.5)),
                               (hidden, (0.0, -2.0), (0.5, 2.0))):
        for j in range(2):
            se = sds[j] / math.sqrt(n)
            assert abs(scores[:, j].mean() - means[j]) < 5 * se
            assert abs(scores[:, j].std() - sds[j]) < 0.03 * sds[j]
    assert np.isnan(unseen[:, 0]).all() and not np.isnan(unseen[:, 1]).any()
    b = SimulatedDetector(_source(VisionParams(model="binary", sensitivity=0.9,
                                               specificity=0.7)).model,
                          np.random.default_rng(3))
    fired_shown = b.batch(np.ones((n, 2))).mean(axis=0)
    fired_hidden = b.batch(np.zeros((n, 2))).mean(axis=0)
    se = math.sqrt(0.09 / n)
    assert np.all(np.abs(fired_shown - 0.9) < 5 * se)
    assert np.all(np.abs(fired_hidden - 0.3) < 5 * math.sqrt(0.21 / n))


def test_without_a_context_rng_the_seed_decides():
    cue = [_batch([np.array([1.0, 0.0])] * 10)]
    a = [_source(VisionParams(seed=4)).log_likelihood(b) for b in cue]
    b = [_source(VisionParams(seed=4)).log_likelihood(b) for b in cue]
    c = [_source(VisionParams(seed=5)).log_likelihood(b) for b in cue]
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


# ------------------------------------------------------------------------------------------
# navigation's cues
# ------------------------------------------------------------------------------------------


def _cue_rates(person: str, actions, steps=6000, seed=0):
    task = NavigationTask(capabilities=person)
    task.reset_index(seed=seed)
    seen = {0: [], 1: []}
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        a = int(rng.choice(actions))
        _, _, term, trunc = task.step_index(a)
        cue = task.cues()
        for j in (0, 1):
            if not np.isnan(cue[j]):
                seen[j].append(cue[j])
        if term or trunc:
            task.reset_index()
    return {j: np.array(v) for j, v in seen.items()}


def test_navigation_gait_cue():
    moves = list(range(8))
    fast = _cue_rates("fast", moves)[0]
    slow = _cue_rates("none", moves)[0]
    assert set(np.unique(fast)) <= {0.0, 1.0} and len(fast) > 1000
    assert (slow == 0.0).all() and len(slow) > 1000  # never a fast step without `fast`
    # a capable person still slips with P = 0.05 (the paper's slow-step probability)
    rate = 1.0 - fast.mean()
    assert abs(rate - NAV.slow_step_p) < 4 * math.sqrt(0.05 * 0.95 / len(fast))


def test_navigation_door_cue_only_when_asked_at_a_closed_door():
    task = NavigationTask(capabilities="open")
    task.reset_index(seed=0)
    task.door_bits = 0
    task.step_index(task.OPEN_DOOR)  # at the start (0, 5): no door adjacent
    assert np.isnan(task.cues()[1])
    # walk east to (1, 5), next to the door at (2, 5), and ask
    task.step_index(1)
    assert np.isnan(task.cues()[1])
    opened = []
    for trial in range(3000):
        task.reset_index(seed=trial)
        task.door_bits = 0
        task.step_index(1)
        task.step_index(task.OPEN_DOOR)
        opened.append(task.cues()[1])
        task.step_index(0)  # the next step shows nothing of the door
        assert np.isnan(task.cues()[1])
    rate = 1.0 - np.mean(opened)
    assert abs(rate - NAV.refuse_p) < 4 * math.sqrt(0.05 * 0.95 / 3000)
    never = NavigationTask(capabilities="none")
    never.reset_index(seed=0)
    never.door_bits = 0
    never.step_index(1)
    never.step_index(never.OPEN_DOOR)
    assert never.cues()[1] == 0.0 and never.door_bits == 0


def test_cues_do_not_change_the_dynamics():
    a, b = NavigationTask(capabilities="fast+open"), NavigationTask(capabilities="fast+open")
    a.reset_index(seed=9)
    b.reset_index(seed=9)
    rng = np.random.default_rng(0)
    for _ in range(2000):
        act = int(rng.integers(9))
        ra = a.step_index(act)
        a.cues()
        assert ra == b.step_index(act)
        if ra[2] or ra[3]:
            a.reset_index()
            b.reset_index()


@pytest.mark.parametrize("person", ["none", "fast", "open", "fast+open"])
def test_a_good_detector_on_navigation_finds_the_person(person):
    task = NavigationTask(capabilities=person)
    task.reset_index(seed=1)
    src = VisionEvidence(VisionParams())
    model = JointCapabilityModel(SPACE, SPACE.independent_log_prior(0.8))
    session = Session.from_task(task, model, [src], batch_length=10,
                                rng=np.random.default_rng(2))
    rng = np.random.default_rng(3)
    truth = SPACE.combination_index(person)
    for _ in range(400):  # random walk that asks for the door now and then
        a = int(rng.integers(9))
        _, _, term, trunc = task.step_index(a)
        session.observe(0, a, False, extra=task.cues())
        if term or trunc:
            task.reset_index()
    assert session.estimate == truth
    assert session.probabilities[truth] > 0.95


# ------------------------------------------------------------------------------------------
# a real detector: calibration from labelled frames the test makes
# ------------------------------------------------------------------------------------------


def _frames(labels, rng, contrast=1.0, noise=0.5):
    """8x8 frames: capability j lights up quadrant j (top-left, top-right)."""
    frames = []
    for lab in labels:
        f = rng.normal(0.0, noise, size=(8, 8))
        if lab[0]:
            f[:4, :4] += contrast
        if lab[1]:
            f[:4, 4:] += contrast
        frames.append(f.astype(np.float32))
    return frames


def quadrant_detector(frame):
    f = np.asarray(frame)
    return np.array([f[:4, :4].mean(), f[:4, 4:].mean()])


def test_calibration_fits_the_score_distributions():
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 2, size=(400, 2))
    p = calibrate(quadrant_detector, _frames(labels, rng), labels, names=SPACE.names)
    # a quadrant mean of 16 pixels with noise 0.5: sd 0.125 around 0 (absent) or 1 (present)
    np.testing.assert_allclose(p.mean_present, [1.0, 1.0], atol=0.03)
    np.testing.assert_allclose(p.mean_absent, [0.0, 0.0], atol=0.03)
    np.testing.assert_allclose(p.sd_present + p.sd_absent, [0.125] * 4, rtol=0.15)


def test_binary_calibration_counts_with_add_one_smoothing():
    scores = {0: [0.9, 0.2], 1: [0.8, 0.7], 2: [0.1, 0.9], 3: [0.3, 0.1]}
    labels = np.array([[1, 0], [1, np.nan], [0, 1], [0, 0]])
    p = calibrate(lambda i: scores[i], [0, 1, 2, 3], labels, model="binary", threshold=0.5)
    # fast: present frames 0, 1 both fire (2+1)/(2+2); absent 2, 3 both quiet (2+1)/(2+2)
    # open: present frame 2 fires (1+1)/(1+2); absent 0 and 3 quiet (2+1)/(2+2)
    np.testing.assert_allclose(p.sensitivity, [0.75, 2 / 3])
    np.testing.assert_allclose(p.specificity, [0.75, 0.75])


def test_calibration_errors_name_what_is_missing():
    labels = np.array([[1, 0], [1, 1], [0, 1], [0, 1]])
    with pytest.raises(ConfigError, match=r"'open' has 1 labelled frame\(s\) with the "
                                          r"capability absent"):
        calibrate(quadrant_detector, _frames(labels, np.random.default_rng(0)), labels,
                  names=("fast", "open"))
    with pytest.raises(ConfigError, match="labels must be 0, 1 or NaN"):
        calibrate(quadrant_detector, [np.zeros((8, 8))] * 2, [[2, 0], [0, 1]])
    with pytest.raises(ConfigError, match="labels must be"):
        calibrate(quadrant_detector, [np.zeros((8, 8))] * 3, [[1, 0], [0, 1]])
    with pytest.raises(ConfigError, match="model 'svm' unknown"):
        calibrate(quadrant_detector, [], np.zeros((0, 2)), model="svm")


def _fuse_frames(detector, params, person_bits, rng, n=30, batched=False):
    src = VisionEvidence(params, detector=detector, batched=batched)
    model = JointCapabilityModel(SPACE, SPACE.independent_log_prior(0.8))
    session = Session(SPACE, SPACE.requirement_matrix([()]), model, [src], batch_length=10)
    for f in _frames([person_bits] * n, rng, contrast=0.3, noise=1.0):
        session.observe(0, 0, False, extra=f)
    return session


@pytest.mark.parametrize("person", [(0, 0), (1, 0), (0, 1), (1, 1)])
def test_a_calibrated_detector_moves_the_posterior_to_the_person(person):
    rng = np.random.default_rng(1)
    labels = rng.integers(0, 2, size=(300, 2))
    # a weak detector: contrast 0.3 against noise 1 (per frame d' = 0.3 / 0.25 = 1.2)
    p = calibrate(quadrant_detector, _frames(labels, rng, contrast=0.3, noise=1.0), labels)
    session = _fuse_frames(quadrant_detector, p, person, rng)
    truth = person[0] | person[1] << 1
    assert session.estimate == truth
    assert session.probabilities[truth] > 0.9


def test_a_torch_detector_through_calibration():
    torch = pytest.importorskip("torch")

    class Quadrants(torch.nn.Module):
        """A fixed 8x8 -> 2 linear read-out (a template per capability; no weights to load)."""

        def __init__(self):
            super().__init__()
            self.read = torch.nn.Linear(64, 2, bias=False)
            w = torch.zeros(2, 8, 8)
            w[0, :4, :4] = 1 / 16
            w[1, :4, 4:] = 1 / 16
            with torch.no_grad():
                self.read.weight.copy_(w.reshape(2, 64))

        def forward(self, x):
            return self.read(x.reshape(x.shape[0], -1))

    net = Quadrants().eval()

    def detector(frames):  # batched: (n, 8, 8) -> (n, 2)
        with torch.no_grad():
            return net(torch.as_tensor(np.asarray(frames, dtype=np.float32))).numpy()

    rng = np.random.default_rng(2)
    labels = rng.integers(0, 2, size=(300, 2))
    frames = _frames(labels, rng, contrast=0.3, noise=1.0)
    p = calibrate(detector, frames, labels, batched=True)
    # the same read-out as the numpy quadrant detector, so the same fitted model
    p_np = calibrate(quadrant_detector, frames, labels)
    for field in ("mean_present", "mean_absent", "sd_present", "sd_absent"):
        np.testing.assert_allclose(getattr(p, field), getattr(p_np, field), rtol=1e-5)
    for person in ((0, 1), (1, 0)):
        session = _fuse_frames(detector, p, person, rng, batched=True)
        truth = person[0] | person[1] << 1
        assert session.estimate == truth and session.probabilities[truth] > 0.9


def test_vision_passes_the_evidence_kit():
    from capframe.experiment import pretrain
    from capframe.plugins import get_registry
    from capframe.testing import check_evidence_source

    reg = get_registry()
    cfg = config_from_mapping({"task": {"name": "navigation"}, "pretrain": {"episodes": 20}},
                              reg)
    report = check_evidence_source(reg.get("evidence", "vision"), reg.get("task", "navigation"),
                                   pretrain(cfg, workers=1))
    assert len(report) == 5
    assert "with the task's cues" in report[0]  # scored on what a detector saw


class Unseeded(VisionEvidence):  # draws its detector noise from a fresh generator
    def bind(self, context):
        import attrs

        super().bind(attrs.evolve(context, rng=np.random.default_rng()))


def make_unseeded(params):  # module level: the kit pickles the factory
    return Unseeded(params)


def test_the_evidence_kit_catches_a_cue_source_that_is_not_seeded():
    import attrs as _attrs

    from capframe.experiment import pretrain
    from capframe.plugins import get_registry
    from capframe.testing import ConformanceError, check_evidence_source

    reg = get_registry()
    cfg = config_from_mapping({"task": {"name": "navigation"}, "pretrain": {"episodes": 20}},
                              reg)
    spec = _attrs.evolve(reg.get("evidence", "vision"), factory=make_unseeded)
    with pytest.raises(ConformanceError, match="same seeded context gave different values") \
            as exc:
        check_evidence_source(spec, reg.get("task", "navigation"), pretrain(cfg, workers=1))
    failed = [r.name for r in exc.value.results if not r.passed]
    assert failed == ["deterministic"]


def test_frame_by_frame_add_evidence_equals_the_batch():
    """The per-step path the module docstring gives a robot moves the posterior exactly as
    the same frames scored in one batch (Bayes does not care how evidence is grouped)."""
    rng = np.random.default_rng(4)
    frames = _frames([(1, 0)] * 10, rng, contrast=0.3, noise=1.0)
    p = VisionParams(mean_present=0.3, mean_absent=0.0, sd_present=0.25, sd_absent=0.25)

    def fresh():
        src = VisionEvidence(p, detector=quadrant_detector)
        model = JointCapabilityModel(SPACE, SPACE.independent_log_prior(0.8))
        return src, Session(SPACE, SPACE.requirement_matrix([()]), model, [src],
                            batch_length=10)

    _, batched = fresh()
    for f in frames:
        batched.observe(0, 0, False, extra=f)
    src, stepwise = fresh()
    for f in frames:
        stepwise.add_evidence(src.log_likelihood_of_scores(src.score_extras([f])), "vision")
    assert batched.n_updates == 1 and stepwise.n_updates == 10
    np.testing.assert_allclose(stepwise.probabilities, batched.probabilities, rtol=1e-9)
