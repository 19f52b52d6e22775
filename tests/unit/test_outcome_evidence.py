"""Outcome evidence: the counts a bank records, the Dirichlet predictive, the session's
transition batches, and the paper's navigation numbers read into the model."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from capframe.bank import PolicyBank
from capframe.errors import CheckpointError, ConfigError, EvidenceError
from capframe.interfaces import EvidenceBatch, EvidenceContext, EvidenceSource
from capframe.outcomes import OutcomeCounts, RecordingTask
from capframe.session import Session
from capframe_plugins.evidence.outcome import OutcomeEvidence, OutcomeEvidenceParams, OutcomeTable
from capframe_plugins.evidence.policy import PolicyEvidence, PolicyEvidenceParams
from capframe_plugins.learners.tabular_q import TabularQ
from capframe_plugins.models.joint import JointCapabilityModel
from capframe_plugins.tasks.navigation import NavigationParams, NavigationTask

NONE, FAST, OPEN, BOTH = range(4)


def nav_session(sources, task=None, bank=None, batch_length=10, **kw):
    task = task or NavigationTask(capabilities=BOTH)
    task.reset_index(seed=0)
    space = task.capability_space
    model = JointCapabilityModel(space, space.independent_log_prior(0.8))
    return Session.from_task(task, model, sources, bank=bank, batch_length=batch_length,
                             simulator=lambda c: NavigationTask(capabilities=c), **kw)


def fast_move_from_start(task: NavigationTask) -> tuple[int, int]:
    """A state and the fast east move that covers 2 units there (top row, from the start)."""
    s = task.reset_index(seed=1)
    task.door_bits = 1  # the upper door open: the top row is free
    task.distance = 0
    return task._state_index(), 5  # fast_east


# -- counts -------------------------------------------------------------------------------

def test_counts_round_trip_and_merge():
    a, b = OutcomeCounts(4), OutcomeCounts(4)
    a.record(1, 10, 2, 11, -1.0, False)
    a.record(1, 10, 2, 11, -1.0, False)
    b.record(3, 5, 8, 5, 49.0, True)
    a.merge(b)
    back = OutcomeCounts.from_arrays(a.arrays())
    assert back.counts == {(1, 10, 2, 11, -1.0, False): 2, (3, 5, 8, 5, 49.0, True): 1}
    assert back.total == 3
    with pytest.raises(ValueError, match="merge"):
        a.merge(OutcomeCounts(2))


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.pop("outcomes.counts"), "lack"),
    (lambda d: d.update({"outcomes.counts": d["outcomes.counts"].astype(np.float64)}), "dtype"),
    (lambda d: d.update({"outcomes.keys": d["outcomes.keys"].astype("U5")}), "dtype"),
    (lambda d: d.update({"outcomes.counts": -d["outcomes.counts"]}), "positive"),
    (lambda d: d.update({"outcomes.keys": d["outcomes.keys"][:, :4]}), "shapes"),
    (lambda d: d.update({"outcomes.n_combinations": np.array([1])}), "outside"),
    (lambda d: d.update({"outcomes.rewards": np.array([np.nan])}), "finite"),
])
def test_bad_count_arrays_are_refused_with_what_is_wrong(edit, message):
    c = OutcomeCounts(4)
    c.record(2, 10, 8, 11, -1.0, False)
    arrays = c.arrays()
    edit(arrays)
    with pytest.raises(CheckpointError, match=message):
        OutcomeCounts.from_arrays(arrays)


def test_recording_task_counts_every_step_under_the_episode_person():
    task = NavigationTask(capabilities=None)  # a fresh random person every episode
    counts = OutcomeCounts(4)
    rec = RecordingTask(task, counts)
    rng = random.Random(0)
    rec.reset_index(seed=3)
    steps, persons = 0, set()
    for _ in range(20):
        s = rec.reset_index()
        persons.add(task.combination)
        for _ in range(30):
            a = rng.randrange(9)
            s2, r, term, trunc = rec.step_index(a)
            assert counts.counts[(task.combination, s, a, s2, float(r), bool(term))] >= 1
            steps += 1
            s = s2
            if term or trunc:
                break
    assert counts.total == steps
    assert {k[0] for k in counts.counts} == persons and len(persons) > 1
    assert rec.n_discrete_states == task.n_discrete_states  # everything else forwarded


def test_a_bank_keeps_its_counts_and_an_old_bank_loads_without(tmp_path):
    task = NavigationTask()
    space = task.capability_space
    pols = [TabularQ(task.n_discrete_states, 9) for _ in range(4)]
    counts = OutcomeCounts(4)
    counts.record(2, 7, 8, 7, -1.0, False)
    PolicyBank(space, task.action_names, pols, pols[0], {}, counts).save(tmp_path / "b.npz")
    PolicyBank(space, task.action_names, pols, pols[0], {}).save(tmp_path / "old.npz")

    def load(name):
        return PolicyBank.load(tmp_path / name, space, task.action_names,
                               lambda: TabularQ(task.n_discrete_states, 9))

    assert load("b.npz").outcomes.counts == counts.counts
    assert load("old.npz").outcomes is None
    # an old bank and a source that needs its counts: refused, naming what is missing
    src = OutcomeEvidence(OutcomeEvidenceParams(model="counts"))
    with pytest.raises(ConfigError, match="Pre-train again"):
        nav_session([src], bank=load("old.npz"))


# -- the model: the paper's navigation numbers ---------------------------------------------

def predictive(table, params, c, sa, key):
    """P_c(o | s, a) by the module docstring's formula, no online data."""
    cols, totals, pooled = table.entries[sa]
    col = cols.get(key)
    n, m = (col[0][c], col[1]) if col else (0.0, 0.0)
    pool = (m if col else params.beta) / (pooled + params.beta)
    dm = (n + params.alpha * pool) / (totals[c] + params.alpha)
    return (1 - params.lapse) * dm + params.lapse * pool


def test_task_model_predictive_sums_to_one_and_carries_the_paper_rates():
    params = OutcomeEvidenceParams(model="task")
    src = OutcomeEvidence(params)
    nav_session([src])
    table = src.table
    task = NavigationTask(capabilities=BOTH)
    s, a = fast_move_from_start(task)
    sa = s * 9 + a
    cols, totals, pooled = table.entries[sa]
    for c in range(4):  # seen outcomes plus the novel mass: a distribution
        total = sum(predictive(table, params, c, sa, k) for k in cols)
        total += predictive(table, params, c, sa, ("novel",))
        assert total == pytest.approx(1.0)
    # a fast person catches up after a fast move with P = 1 - slow_step_p = 0.95 (paper)
    caught = next(k for k in cols if not k[1] and k[0] % 4 == 1 and (k[0] // 4) % 3 == 0)
    p_fast = cols[caught][0][FAST] / totals[FAST]
    assert p_fast == pytest.approx(1 - NavigationParams().slow_step_p)
    assert cols[caught][0][NONE] == 0.0  # a slow person never does
    # the strength: pseudo-observations per (s, a)
    assert totals == (params.strength,) * 4


def test_a_door_opened_is_strong_evidence_for_open_and_a_refusal_weak_against():
    params = OutcomeEvidenceParams(model="task")
    src = OutcomeEvidence(params)
    nav_session([src])
    task = NavigationTask(capabilities=OPEN)
    s = task.reset_index(seed=0)
    task.cell = 1 + 5 * 7  # (1, 5), next to the upper door (2, 5)
    task.door_bits, task.distance = 0, 0
    s = task._state_index()
    opened, refused = s | 1, s  # door 1 open / still closed (distance 0, robot stays)

    def ll(s2):
        batch = EvidenceBatch.of([s], [8], np.ones((1, 9), bool), next_observations=[s2],
                                 rewards=[-1.0], terminated=[False], exploratory=[True])
        src._online = {}
        return src.log_likelihood(batch)

    yes, no = ll(opened), ll(refused)
    # log-ratio of open vs none for an opened door: P_open ~ 0.95 vs the lapse floor
    assert yes[OPEN] - yes[NONE] > math.log(0.9 / (params.lapse * 0.5)) - 0.1
    assert yes[FAST] == pytest.approx(yes[NONE]) and yes[BOTH] == pytest.approx(yes[OPEN])
    # a refusal (P = refuse_p = 0.05 for a person with open) is evidence against, weaker
    assert -math.log(1 / NavigationParams().refuse_p) - 0.5 < no[OPEN] - no[NONE] < 0
    assert abs(no[OPEN] - no[NONE]) < yes[OPEN] - yes[NONE]


def test_an_outcome_no_person_produces_is_smoothed_never_empties_the_posterior():
    src = OutcomeEvidence(OutcomeEvidenceParams(model="task"))
    sess = nav_session([src], batch_length=1)
    task = NavigationTask(capabilities=BOTH)
    s, a = fast_move_from_start(task)
    impossible = (s + 4 * 3 * 20) % task.n_discrete_states  # teleported far away
    before = sess.model.log_probabilities
    for _ in range(200):
        sess.observe(s, a, True, next_observation=impossible, reward=-1.0)
    after = sess.model.log_probabilities
    assert np.isfinite(after).all()
    # the same probability under every combination: the belief moves only by the small
    # change step, never towards any combination
    assert np.allclose(after, before, atol=0.05)


def test_repeating_an_uninformative_pair_adds_bounded_evidence():
    """Counts that differ only by sampling noise: with adapt the log-ratio levels off, the
    fixed predictive's grows with every visit."""
    counts = OutcomeCounts(4)
    rng = random.Random(0)
    for c in range(4):
        for _ in range(40):  # the same coin for every combination
            counts.record(c, 0, 0, rng.choice((1, 2)), -1.0, False)
    table = OutcomeTable.from_counts(counts, 9, reward=True)

    def total(adapt, visits):
        src = OutcomeEvidence(OutcomeEvidenceParams(model="counts", adapt=adapt))
        src.table, src._online, src._n = table, {}, 4
        outcomes = [rng.choice((1, 2)) for _ in range(visits)]
        batch = EvidenceBatch.of([0] * visits, [0] * visits, np.ones((visits, 9), bool),
                                 next_observations=outcomes, rewards=[-1.0] * visits,
                                 terminated=[False] * visits)
        ll = src.log_likelihood(batch)
        return float(ll.max() - ll.min())

    spread_adapt = [total(True, n) for n in (200, 2000)]
    spread_fixed = [total(False, n) for n in (200, 2000)]
    # with adapt, ten times the visits add well under twice the (few nats of) evidence
    assert spread_adapt[1] < 1.5 * spread_adapt[0] + 0.5 and spread_adapt[1] < 6.0
    # without, the same biased log-ratio is added at every visit: it grows with them
    assert spread_fixed[1] > 5 * spread_fixed[0] > 0 and spread_fixed[1] > 4 * spread_adapt[1]


# -- the session's batches -----------------------------------------------------------------

class Spy(EvidenceSource):
    def __init__(self, reads=frozenset()):
        self.reads = frozenset(reads)
        self.batches = []

    def log_likelihood(self, batch):
        self.batches.append(batch)
        return np.zeros(self.context.capability_space.n_combinations)


def test_exploratory_steps_reach_only_the_sources_that_read_them():
    greedy_only, everything = Spy(), Spy({"outcomes", "exploratory"})
    sess = nav_session([greedy_only, everything], batch_length=4)
    flags = [True, False, True, True]  # 4 steps, one of them greedy: the batch completes
    for i, explore in enumerate(flags):
        done = sess.observe(i, i % 9, explore, next_observation=i + 1, reward=-1.0,
                            terminated=False, truncated=i == 3)
    assert done and sess.n_evidence == 1 and sess.n_steps == 4
    (full,), (view,) = everything.batches, greedy_only.batches
    assert len(full) == 4 and full.exploratory.tolist() == flags
    assert full.next_observations == (1, 2, 3, 4) and full.truncated.tolist()[-1]
    assert len(view) == 1 and view.observations == (1,) and view.rewards.tolist() == [-1.0]
    assert full.step == 0 and view.step == 0


def test_without_a_source_that_reads_them_exploratory_steps_cost_nothing():
    spy = Spy()
    sess = nav_session([spy], batch_length=2)
    assert not sess.wants_outcomes and not sess.wants_exploratory
    assert sess.observe(0, 1, True) is False and sess.n_steps == 0
    sess.observe(0, 1, False)
    sess.observe(2, 1, False)
    assert len(spy.batches) == 1 and spy.batches[0].rewards is None


def test_a_source_that_reads_outcomes_needs_them_from_observe():
    sess = nav_session([Spy({"outcomes"})])
    with pytest.raises(EvidenceError, match="next_observation"):
        sess.observe(0, 1, False)


def test_unknown_reads_are_refused():
    with pytest.raises(ConfigError, match="valid: outcomes, exploratory, extras"):
        nav_session([Spy({"outcome"})])


def test_a_model_the_task_lacks_stops_at_config_time():
    from capframe.config import config_from_mapping

    with pytest.raises(ConfigError, match="transition_model"):
        config_from_mapping({"task": {"name": "manipulation"},
                             "evidence": [{"name": "outcome", "model": "task"}]})
    # auto falls back to the pre-training counts: fine
    config_from_mapping({"task": {"name": "manipulation"},
                         "evidence": [{"name": "outcome", "model": "auto"}]})


# -- policy evidence counted once ----------------------------------------------------------

def tabular_bank(q):
    task = NavigationTask()
    pols = []
    for table in q:
        p = TabularQ(len(table), 9)
        p.q = [list(map(float, row)) for row in table]
        pols.append(p)
    return PolicyBank(task.capability_space, task.action_names, pols, pols[0])


def test_policy_once_counts_a_choice_until_it_changes_learned_only_what_changed():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(4, 3, 9)) * 3
    bank = tabular_bank(q)
    init = TabularQ(3, 9)
    init.q = [[0.0] * 9 for _ in range(3)]
    init.q[0][2] = 1.0  # the initial policy takes action 2 in state 0
    mask = np.ones((1, 9), bool)
    context = EvidenceContext(bank.space, 9, bank=bank, initial_policy=init,
                              requirements=NavigationTask().requirement_matrix)

    def source(repeats):
        src = PolicyEvidence(PolicyEvidenceParams(repeats=repeats, temperature=3.0))
        src.bind(context)
        return src

    def pair(s, a):
        return EvidenceBatch.of([s], [a], mask)

    every, once, learned = source("every"), source("once"), source("learned")
    first = every.log_likelihood(pair(0, 5))
    assert np.allclose(once.log_likelihood(pair(0, 5)), first)
    assert np.allclose(once.log_likelihood(pair(0, 5)), 0.0)  # the same choice again
    assert not np.allclose(once.log_likelihood(pair(0, 3)), 0.0)  # changed: counts
    assert np.allclose(every.log_likelihood(pair(0, 5)), first)  # the paper: every time
    # learned: the inherited choice (2) says nothing; a change to 5 is scored as 5 over 2
    assert np.allclose(learned.log_likelihood(pair(0, 2)), 0.0)
    got = learned.log_likelihood(pair(0, 5))
    diff = (q[:, 0, 5] - q[:, 0, 2]) / 3.0
    want = np.log(0.95 / (1 + np.exp(-diff)) + 0.025)
    assert np.allclose(got, want)
    assert np.allclose(learned.log_likelihood(pair(0, 5)), 0.0)  # once per change


def test_cli_refuses_a_missing_model_and_an_old_bank_with_exit_2(tmp_path):
    from click.testing import CliRunner

    from capframe.cli import main
    from capframe.config import config_from_mapping
    from capframe.experiment import pretrain

    bad = tmp_path / "bad.toml"
    bad.write_text('[task]\nname = "manipulation"\n[[evidence]]\nname = "outcome"\n'
                   'model = "task"\n')
    result = CliRunner().invoke(main, ["run", str(bad), "--out", str(tmp_path / "a")])
    assert result.exit_code == 2 and "transition_model" in result.stderr
    assert not (tmp_path / "a").exists()

    text = ('[experiment]\ntrials = 1\nepisodes = 5\n[task]\nname = "navigation"\n'
            '[pretrain]\nepisodes = 20\n[[evidence]]\nname = "outcome"\nmodel = "counts"\n')
    good = tmp_path / "counts.toml"
    good.write_text(text)
    import tomllib

    bank = pretrain(config_from_mapping(tomllib.loads(text)), workers=1)
    assert bank.outcomes is not None and bank.outcomes.total > 0
    bank.outcomes = None  # a bank from before the counts
    bank.save(tmp_path / "old.npz")
    result = CliRunner().invoke(main, ["run", str(good), "--out", str(tmp_path / "b"),
                                       "--bank", str(tmp_path / "old.npz")])
    assert result.exit_code == 2, result.output
    assert "without outcome counts" in result.stderr and "Pre-train again" in result.stderr
    assert not (tmp_path / "b" / "parts").exists()  # nothing started


# -- properties ----------------------------------------------------------------------------

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

records = st.lists(st.tuples(st.integers(0, 3), st.integers(0, 4), st.integers(0, 2),
                             st.integers(0, 4), st.sampled_from([-1.0, 0.0, 5.0]),
                             st.booleans()), min_size=1, max_size=60)
steps = st.lists(st.tuples(st.integers(0, 5), st.integers(0, 2), st.integers(0, 5),
                           st.sampled_from([-1.0, 0.0, 5.0, 7.5]), st.booleans()),
                 min_size=1, max_size=30)


@settings(max_examples=60, deadline=None)
@given(records, steps, st.floats(0.01, 0.5), st.booleans())
def test_any_counts_give_a_proper_bounded_predictive(recs, batch_steps, lapse, adapt):
    counts = OutcomeCounts(4)
    for r in recs:
        counts.record(*r)
    table = OutcomeTable.from_counts(counts, 3, reward=True)
    params = OutcomeEvidenceParams(model="counts", lapse=lapse, adapt=adapt)
    for sa, (cols, totals, pooled) in table.entries.items():
        for c in range(4):  # seen outcomes plus the novel mass sum to one
            total = sum(predictive(table, params, c, sa, k) for k in cols)
            total += predictive(table, params, c, sa, ("novel",))
            assert total == pytest.approx(1.0)
    src = OutcomeEvidence(params)
    src.table, src._online, src._n, src._info = table, {}, 4, {}
    s, a, s2, r, t = zip(*batch_steps)
    batch = EvidenceBatch.of(list(s), list(a), np.ones((len(s), 3), bool),
                             next_observations=list(s2), rewards=list(r), terminated=list(t))
    ll = src.log_likelihood(batch)
    assert ll.shape == (4,) and np.isfinite(ll).all()
    # one step moves the log-odds of two combinations by at most about log(1 / lapse) plus
    # what the pool allows: every predictive lies in [lapse * pool, 1]
    assert (ll <= 1e-9).all()
    model = JointCapabilityModel(NavigationTask().capability_space)
    model.update(ll)
    assert np.isfinite(model.log_probabilities).all()
    for sa in table.entries:
        assert 0.0 <= src.informativeness(sa // 3, sa % 3) <= 1.0


def test_pool_equal_merges_combinations_that_behave_alike_and_keeps_those_that_differ():
    """Persons 0 and 1 (bit 0 irrelevant, as `color` for a person who cannot swap) flip the
    same coin; persons 2 and 3 differ. pool_equal: 0 and 1 predict alike (no evidence
    between them from any outcome), 2 and 3 still apart."""
    rng = random.Random(3)
    counts = OutcomeCounts(4)
    for c in range(4):
        for _ in range(60):
            if c < 2:
                s2 = rng.choice((1, 2))
            else:
                s2 = 1 if (c == 2) == (rng.random() < 0.9) else 2
            counts.record(c, 0, 0, s2, -1.0, False)
    plain = OutcomeTable.from_counts(counts, 9, reward=True)
    merged = OutcomeTable.from_counts(counts, 9, reward=True, pool_equal=True)
    cols, totals, _ = merged.entries[0]
    for o, (col, _m) in cols.items():
        assert col[0] == col[1]  # one distribution for the two alike
        assert col[2] != col[3]
    assert totals[0] == totals[1] == 120.0
    assert plain.entries[0][0] != cols  # without it they differ by noise
    src = OutcomeEvidence(OutcomeEvidenceParams(model="counts", pool_equal=True))
    src.table, src._online, src._n = merged, {}, 4
    batch = EvidenceBatch.of([0] * 50, [0] * 50, np.ones((50, 9), bool),
                             next_observations=[rng.choice((1, 2)) for _ in range(50)],
                             rewards=[-1.0] * 50, terminated=[False] * 50)
    ll = src.log_likelihood(batch)
    assert ll[0] == pytest.approx(ll[1]) and abs(ll[2] - ll[3]) > 1.0
