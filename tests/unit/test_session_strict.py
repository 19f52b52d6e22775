"""Strict inputs at the embedding API (issue 13, item 5): ``Session.observe`` and
``add_evidence`` refuse indices, dtypes and masks they cannot use, with an
:class:`EvidenceError` naming the argument, the value and what is valid, and a refused call
leaves the pending batch as it was. Plus a short soak: memory stays bounded."""

from __future__ import annotations

import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from capframe.capabilities import CapabilitySpace
from capframe.errors import EvidenceError
from capframe.interfaces import EvidenceContext, EvidenceSource
from capframe.session import Session
from capframe_plugins.models.joint import JointCapabilityModel

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import bench_session_soak as soak  # noqa: E402

OPEN_DOOR = 8  # navigation's last action
N_STATES = 504


_BANK = []


def _nav(seed=0):
    """The navigation task and a Session with the recommended estimator (one bank for all,
    so the sources' tables are built once)."""
    if not _BANK:
        from capframe_plugins.tasks.navigation import NavigationTask

        _BANK.append(soak.make_bank(NavigationTask(capabilities="fast+open")))
    task, _, session = soak.build(seed, bank=_BANK[0])
    return task, session


def _steps(task, n, seed=0):
    """``n`` valid (s, a, s2, r, terminated, truncated) steps of the navigation task."""
    rng = np.random.default_rng(seed)
    s = task.reset_index(seed=seed)
    out = []
    for _ in range(n):
        a = int(rng.integers(task.action_space.n))
        s2, r, term, trunc = task.step_index(a)
        out.append((s, a, s2, r, term, trunc))
        s = task.reset_index() if term or trunc else s2
    return out


def _feed(session, steps):
    for s, a, s2, r, term, trunc in steps:
        session.observe(s, a, False, next_observation=s2, reward=r, terminated=term,
                        truncated=trunc)


def _call(session, s=10, a=0, s2=11, r=-1.0, **kw):
    return session.observe(s, a, kw.pop("exploratory", False), next_observation=s2, reward=r,
                           **kw)


# -- indices ------------------------------------------------------------------------------

@pytest.mark.parametrize("action", [-1, -9, 9, 10**6])
def test_an_action_out_of_range_is_refused_by_name(action):
    """Today action -1 wraps to the last action (open_door) and gives its posterior."""
    _, s = _nav()
    with pytest.raises(EvidenceError) as exc:
        _call(s, a=action)
    msg = str(exc.value)
    assert "action" in msg and repr(action) in msg and "0..8" in msg


@pytest.mark.parametrize("state", [-1, -504, 504, 10**9])
@pytest.mark.parametrize("where", ["observation", "next_observation"])
def test_a_state_out_of_range_is_refused_by_name(state, where):
    _, s = _nav()
    kw = {"s": state} if where == "observation" else {"s2": state}
    with pytest.raises(EvidenceError) as exc:
        _call(s, **kw)
    msg = str(exc.value)
    assert where in msg and repr(state) in msg and "0..503" in msg


@pytest.mark.parametrize("value", [1.0, 2.5, np.float64(3.0), np.float32(1.0), "3", None,
                                   True, False, np.bool_(True), (1,), np.array([2])])
@pytest.mark.parametrize("where", ["action", "observation", "next_observation"])
def test_a_non_integer_index_is_refused(value, where):
    """Floats are truncated, bools are 0/1 and a 1-element array passes today."""
    _, s = _nav()
    kw = {"action": {"a": value}, "observation": {"s": value},
          "next_observation": {"s2": value}}[where]
    with pytest.raises(EvidenceError) as exc:
        _call(s, **kw)
    if value is None and where == "next_observation":  # missing: what the source needs
        assert "next_observation=..." in str(exc.value)
    else:
        assert where in str(exc.value) and "integer" in str(exc.value)


def test_numpy_integers_are_accepted_and_give_the_same_posterior():
    task, a = _nav()
    _, b = _nav()
    steps = _steps(task, 30)
    _feed(a, steps)
    for st, act, s2, r, term, trunc in steps:
        b.observe(np.int64(st), np.int32(act), np.bool_(False), next_observation=np.intp(s2),
                  reward=np.float64(r), terminated=np.bool_(term), truncated=trunc)
    assert b.n_updates == a.n_updates == 3
    np.testing.assert_array_equal(a.probabilities, b.probabilities)


def test_a_bad_call_keeps_the_nine_pending_pairs():
    """Today an out-of-range action raises a raw IndexError at the flush and the 9 valid
    pairs pending are lost."""
    task, s = _nav()
    _, ref = _nav()
    steps = _steps(task, 10)
    _feed(s, steps[:9])
    _feed(ref, steps)
    for bad in ({"a": 9}, {"a": -1}, {"s": 2.5}, {"s2": -504}, {"enabled": [True] * 8},
                {"enabled": [0, 9]}, {"r": float("nan")}):
        with pytest.raises(EvidenceError):
            _call(s, **bad)
        assert len(s._actions) == 9 and s.n_evidence == 9 and s.n_updates == 0
    _feed(s, steps[9:])
    assert s.n_updates == ref.n_updates == 1
    np.testing.assert_array_equal(s.probabilities, ref.probabilities)


def test_action_minus_one_is_not_open_door():
    _, s = _nav()
    with pytest.raises(EvidenceError, match="action"):
        for _ in range(10):
            _call(s, a=-1)
    assert s.n_updates == 0 and s.n_evidence == 0


# -- masks --------------------------------------------------------------------------------

@pytest.mark.parametrize("enabled, what", [
    (np.ones(8, dtype=bool), "length"),             # a bool mask one short
    (np.ones(10, dtype=bool), "length"),            # one long
    ([True] * 8, "length"),
    (np.ones((1, 9), dtype=bool), "1-d"),
    ([0, 9], "9"),                                   # index out of range
    ([-1, 3], "-1"),                                 # wraps today
    ([1.0, 2.0], "integer"),                         # floats truncate today
    (np.array([0.5, 2.5]), "integer"),
    ([0, True], "integer"),                          # a bool among indices
    (["0", "1"], "integer"),
    (7, "sequence"),
])
def test_a_bad_enabled_argument_is_refused(enabled, what):
    _, s = _nav()
    with pytest.raises(EvidenceError) as exc:
        _call(s, enabled=enabled)
    assert "enabled" in str(exc.value) and what in str(exc.value)


def test_valid_enabled_forms_give_the_same_batch():
    model = JointCapabilityModel(SPACE, SPACE.independent_log_prior(0.8))
    src = _Recorder()
    s = Session(SPACE, REQ, model, [src], batch_length=5)
    s.observe(0, 0, False)
    s.observe(0, 2, False, enabled=[0, 2])
    s.observe(0, 2, False, enabled=(np.int64(0), np.int64(2)))
    s.observe(0, 2, False, enabled=np.array([0, 2], dtype=np.uint8))
    s.observe(0, 1, False, enabled=[True, True, False, False])
    np.testing.assert_array_equal(src.batches[0].enabled,
                                  [[1, 1, 1, 1], [1, 0, 1, 0], [1, 0, 1, 0], [1, 0, 1, 0],
                                   [1, 1, 0, 0]])


# -- outcomes -----------------------------------------------------------------------------

@pytest.mark.parametrize("reward", [float("nan"), float("inf"), -float("inf"), "1", 1j, [1.0],
                                    True, 10**400, np.float32("nan")])
def test_a_reward_that_is_not_a_finite_number_is_refused(reward):
    _, s = _nav()
    with pytest.raises(EvidenceError) as exc:
        _call(s, r=reward)
    assert "reward" in str(exc.value) and "finite" in str(exc.value)


@pytest.mark.parametrize("flag", ["terminated", "truncated", "exploratory"])
@pytest.mark.parametrize("value", ["no", 2, 0.5, None])
def test_a_flag_that_is_not_a_bool_is_refused(flag, value):
    _, s = _nav()
    with pytest.raises(EvidenceError) as exc:
        _call(s, **{flag: value})
    assert flag in str(exc.value) and "bool" in str(exc.value)


# -- sessions without state indices --------------------------------------------------------

SPACE = CapabilitySpace(("fast", "open"))
REQ = SPACE.requirement_matrix([(), ("fast",), ("open",), ("fast", "open")])


class _Recorder(EvidenceSource):
    name = "recorder"

    def __init__(self):
        self.batches = []

    def log_likelihood(self, batch):
        self.batches.append(batch)
        return np.zeros(4)


def test_observations_are_free_where_the_task_defines_no_state_index():
    """A session without a task with ``n_discrete_states`` checks actions, not states: a
    learner with vector observations passes them as they are."""
    src = _Recorder()
    s = Session(SPACE, REQ, JointCapabilityModel(SPACE), [src], batch_length=3)
    obs = [np.array([0.5, -1.0]), (1, 2), "kitchen"]
    for o in obs:
        s.observe(o, 1, False)
    assert list(src.batches[0].observations) == obs
    with pytest.raises(EvidenceError, match="action"):
        s.observe(obs[0], 4, False)


def test_n_states_can_be_given_or_switched_off():
    ctx = EvidenceContext(capability_space=SPACE, n_actions=4)
    s = Session(SPACE, REQ, JointCapabilityModel(SPACE), [], context=ctx, n_states=5)
    s.observe(4, 0, False)
    with pytest.raises(EvidenceError, match=r"observation 5 .*0\.\.4"):
        s.observe(5, 0, False)
    task, _ = _nav()
    free = Session.from_task(task, JointCapabilityModel(SPACE), [], n_states=0)
    free.observe((0.1, 0.2), 0, False)  # vector observations on a task that has an index


# -- add_evidence -------------------------------------------------------------------------

@pytest.mark.parametrize("ll, what", [
    (np.zeros(3), "(4,)"),
    (np.zeros(5), "(4,)"),
    (np.zeros((1, 4)), "(4,)"),
    ([0.0, np.nan, 0.0, 0.0], "NaN"),
    ([0.0, np.inf, 0.0, 0.0], "+inf"),
    (["0", "0", "-1", "0"], "dtype"),               # parsed from strings today
    ([True, False, True, True], "dtype"),            # bools taken as 1.0 / 0.0 today
    (np.zeros(4, dtype=complex), "dtype"),
    ("0000", "dtype"),
])
def test_add_evidence_refuses_what_it_cannot_use(ll, what):
    s = Session(SPACE, REQ, JointCapabilityModel(SPACE), [_Recorder()], batch_length=3)
    s.observe(0, 0, False)
    before = s.model.log_probabilities
    with pytest.raises(EvidenceError) as exc:
        s.add_evidence(ll, source="camera")
    assert "'camera'" in str(exc.value) and what in str(exc.value)
    np.testing.assert_array_equal(s.model.log_probabilities, before)
    assert len(s._actions) == 1 and s.n_updates == 0


def test_add_evidence_takes_integers_and_minus_infinity():
    s = Session(SPACE, REQ, JointCapabilityModel(SPACE), [])
    s.add_evidence(np.array([0, -1, 0, -1]), source="ints")
    s.add_evidence([0.0, -np.inf, 0.0, 0.0], source="rule-out")
    assert s.probabilities[1] == 0.0 and s.n_updates == 2


# -- soak ---------------------------------------------------------------------------------

class _Cheap(EvidenceSource):
    """Reads outcomes and exploratory steps (so every argument is stored), costs nothing."""

    name = "cheap"
    reads = frozenset({"outcomes", "exploratory"})

    def log_likelihood(self, batch):
        return np.zeros(4) - 1e-3 * batch.actions[0]


def _blocks_growth(run, n):
    """Interpreter memory blocks allocated by ``run(n)`` and still alive (live Python
    objects; ``sys.getallocatedblocks`` costs nothing, unlike tracemalloc)."""
    import gc

    gc.collect()
    before = sys.getallocatedblocks()
    run(n)
    gc.collect()
    return sys.getallocatedblocks() - before


def test_a_session_keeps_nothing_per_observe_call():
    """200k observe calls (with outcomes, masks given as lists, exploratory steps) after a
    warm-up leave no more live objects than before, and nothing pending beyond one batch."""
    ctx = EvidenceContext(capability_space=SPACE, n_actions=4)
    s = Session(SPACE, REQ, JointCapabilityModel(SPACE, change_rate=1e-4), [_Cheap()],
                context=ctx, n_states=50, batch_length=10)
    masks = [[0, 1, 2, 3], [0, 2], [0, 1]]

    def run(n):
        for i in range(n):
            s.observe(i % 50, i % 2 * 2, i % 7 == 0, masks[i % 3], next_observation=(i + 1) % 50,
                      reward=-1.0, terminated=i % 97 == 0, truncated=False)

    run(10_000)
    growth = _blocks_growth(run, 200_000)
    assert s.n_updates == 21_000 and len(s._actions) < 10 and s.contributions == []
    assert growth < 50, growth


def test_the_recommended_estimator_grows_only_by_new_outcomes():
    """The soak benchmark, short: the Session with the recommended estimator on navigation.
    Without online adaptation (and a learner that does not learn: its visit counts and
    values allocate as they change) nothing grows; with it (the default) only the outcome
    source's online counts, a few blocks per transition not seen before (bounded by the
    task)."""
    task = __import__("capframe_plugins.tasks.navigation", fromlist=["x"]).NavigationTask()
    bank = soak.make_bank(task)
    out = soak.soak(20_000, warmup=20_000, samples=1, adapt=False, bank=bank, learn=False)
    assert out["pending"] < 10 and out["contributions"] == 0 and out["updates"] == 2_000
    assert out["blocks_growth"] < 50, out
    task, learner, session = soak.build(bank=bank)
    rng = __import__("random").Random(0)
    soak.drive(task, learner, session, 20_000, rng, False)
    online = session.sources[0]._online  # (s, a) -> [{outcome: count}, total]

    def entries():
        return sum(len(v[0]) + 1 for v in online.values())

    e0 = entries()
    growth = _blocks_growth(lambda n: soak.drive(task, learner, session, n, rng, False),
                            20_000)
    assert growth <= 8 * (entries() - e0) + 50, (growth, entries() - e0)


@pytest.mark.parametrize("n_states", [-1, True, 2.5, "504"])
def test_a_bad_n_states_is_a_config_error(n_states):
    from capframe.errors import ConfigError

    with pytest.raises(ConfigError, match="n_states"):
        Session(SPACE, REQ, JointCapabilityModel(SPACE), [], n_states=n_states)
