"""Policy evidence, vision, both: the vision experiment at a small size, and the
contribution records an experiment writes."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import experiment_scripts
import pytest

from capframe.config import config_from_mapping
from capframe.experiment import run_experiment

REPO = Path(__file__).resolve().parents[2]

TINY = {
    "seed": 5,
    "experiment": {"trials": 2, "episodes": 25, "agents": ["rlc", "rlc-kexp"], "workers": 1,
                   "record_contributions": True, "combinations": ["none", "fast+open"]},
    "task": {"name": "navigation"},
    "pretrain": {"episodes": 200},
    "evidence": [{"name": "policy", "temperature": 3.0},
                 {"name": "vision", "weight": 0.5}],
}


def _read(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("contrib") / "out"
    run_experiment(config_from_mapping(TINY), out, workers=1, plots=False, log=lambda m: None)
    return out


def test_contributions_csv_matches_the_estimates(tiny_run):
    rows = _read(tiny_run / "contributions.csv")
    assert rows[0] == ["agent", "trial", "combination", "step", "source", "capability",
                       "before", "alone", "after"]
    body = rows[1:]
    assert {r[4] for r in body} == {"policy", "vision"}
    assert {r[0] for r in body} == {"rlc", "rlc-kexp"}
    estimates = {tuple(r[:5]): float(r[5]) for r in _read(tiny_run / "estimates.csv")[1:]}
    for agent, trial, combo, step, _source, cap, before, alone, after in body:
        # "after" is the marginal estimates.csv records after the same update
        assert float(after) == estimates[(agent, trial, combo, step, cap)]
        assert 0.0 <= float(alone) <= 1.0 and 0.0 <= float(before) <= 1.0
    first = [r for r in body if r[3] == body[0][3] and r[:3] == body[0][:3]]
    assert all(float(r[6]) == 0.8 for r in first)  # the prior, p0 = 0.8 (paper)
    manifest = (tiny_run / "manifest.json").read_text()
    assert '"weight": 0.5' in manifest


def test_resume_keeps_the_contributions_of_finished_jobs(tiny_run, tmp_path):
    again = tmp_path / "again"
    shutil.copytree(tiny_run, again)
    (again / "parts" / "trial0000_c00000.returns.csv").unlink()  # that job did not finish
    for name in ("contributions.csv", "estimates.csv", "returns.csv"):
        (again / name).unlink()
    run_experiment(config_from_mapping(TINY), again, workers=1, plots=False, resume=True,
                   log=lambda m: None)
    assert (again / "contributions.csv").read_bytes() == \
        (tiny_run / "contributions.csv").read_bytes()


def test_variants_switch_the_sources_by_config():
    mod = experiment_scripts.load("vision_fusion")
    import tomllib

    raw = tomllib.loads((REPO / "configs" / "vision-quick.toml").read_text())
    for name, (policy_weight, detector) in mod.VARIANTS.items():
        cfg = config_from_mapping(mod.variant_config(raw, name))
        if name.startswith("capframe"):  # the recommended estimator, vision added or not
            names = [c.name for c in cfg.evidence]
            assert names == ["outcome", "policy"] + (["vision"] if detector else [])
            assert cfg.agent.probe > 0 and cfg.capability_model.params.change_rate > 0
            if detector is not None:
                assert cfg.evidence[2].params.sd_present == (detector["sd_present"],)
            continue
        assert cfg.agent.probe == 0.0 and cfg.capability_model.params.change_rate == 0.0
        policy, vision = cfg.evidence
        assert policy.enabled == (policy_weight > 0)
        assert vision.enabled == (detector is not None)
        if policy_weight > 0:
            assert policy.weight == policy_weight
        if detector is not None:
            assert vision.params.sd_present == (detector["sd_present"],)
    with pytest.raises(ValueError, match="named 'policy' and one named 'vision'"):
        mod.variant_config({"evidence": [{"name": "policy"}]}, "policy")


def test_small_vision_experiment(tmp_path):
    """A good detector is right sooner than policy evidence alone; a near-chance one,
    fused with the policy, is not worse than the policy alone by more than the margin."""
    import tomllib

    mod = experiment_scripts.load("vision_fusion")
    raw = tomllib.loads((REPO / "configs" / "vision-quick.toml").read_text())
    raw["experiment"].update(trials=2, episodes=40)
    raw["pretrain"]["episodes"] = 1000
    res = mod.run_variants(raw, tmp_path / "out", workers=1, plots=True,
                           variants=("policy", "vision-good", "both-good", "both-poor"),
                           log=lambda m: None)
    v = res["variants"]
    assert v["vision-good"]["accuracy_area"] > v["policy"]["accuracy_area"]
    assert v["both-good"]["accuracy_area"] >= v["policy"]["accuracy_area"]
    assert v["both-poor"]["accuracy_area"] >= v["policy"]["accuracy_area"] - mod.MARGIN
    # which source moved which capability: the good detector moves `fast` the right way,
    # for persons with it and without it
    shifts = v["both-good"]["shift_towards_truth"]["vision"]
    assert shifts["fast=1"] > 0 and shifts["fast=0"] > 0
    assert all(Path(p).stat().st_size > 0 for p in res["figures"])


def test_contributions_follow_record_every(tmp_path):
    import copy

    data = copy.deepcopy(TINY)
    data["experiment"].update(trials=1, agents=["rlc"], record_every=3)
    out = tmp_path / "out"
    run_experiment(config_from_mapping(data), out, workers=1, plots=False, log=lambda m: None)
    body = _read(out / "contributions.csv")[1:]
    est = _read(out / "estimates.csv")[1:]
    # the same updates as estimates.csv, which also has the prior (step 0) and each run's
    # final estimate when the last update was not a recorded one
    runs = {}
    for r in est:
        runs.setdefault(r[2], set()).add(int(r[3]))
    for combo, steps in runs.items():
        got = {int(r[3]) for r in body if r[2] == combo}
        assert got and got <= steps
        assert steps - got <= {0, max(steps)}
        assert all(s % (3 * 10) == 0 for s in got)  # every 3rd batch of l = 10
