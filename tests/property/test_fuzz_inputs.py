"""Fuzzed inputs at the command line's doors: config files (mutated bytes and random tables),
``--set`` expressions, part files and their manifests (truncation, bit flips, foreign
files, edited JSON). Each example must give a named error (:class:`CapframeError`) or a
correct result: never another exception, never a silently different result.

The default hypothesis profile keeps these fast; ``HYPOTHESIS_PROFILE=fuzz`` (or ``-m fuzz``
with that profile) runs thousands of examples each (docs/reliability.md counts them).
"""

from __future__ import annotations

import json
import shutil
import tomllib
from pathlib import Path

import hypothesis.strategies as st
import pytest
from hypothesis import HealthCheck, given, settings

from capframe.cli import parse_overrides
from capframe.config import load_config
from capframe.errors import CapframeError
from capframe.experiment import run_experiment
from capframe.rundir import PartExpectation, read_part

pytestmark = pytest.mark.fuzz

REPO = Path(__file__).resolve().parents[2]
BASE_BYTES = (REPO / "configs" / "navigation-quick.toml").read_bytes()
FIXTURE_OK = settings(suppress_health_check=[HealthCheck.function_scoped_fixture,
                                             HealthCheck.too_slow], deadline=None)


def _loads_or_named_error(path: Path, overrides=None):
    try:
        return load_config(path, overrides=overrides)
    except CapframeError:
        return None


# -- config files ------------------------------------------------------------------------------

SECTIONS = ["experiment", "agent", "pretrain", "task", "learner", "capability_model",
            "person", "seed", "evidence", "nonsense"]
KEYS = ["trials", "episodes", "agents", "name", "epsilon", "threshold", "prior",
        "batch_length", "episodes", "alpha", "gamma", "weight", "enabled", "variant",
        "changes", "combinations", "init", "workers", "lose", "gain", "episode", "x"]
scalars = st.one_of(st.integers(-10**15, 10**15), st.floats(allow_nan=True),
                    st.booleans(), st.text(max_size=12), st.none())
values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=3), st.dictionaries(st.sampled_from(KEYS), inner, max_size=3)),
    max_leaves=6)


def _toml_value(v) -> str:
    if v is None:
        return '"none"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if v != v else ("inf" if v == float("inf") else
                                     "-inf" if v == float("-inf") else repr(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"


tables = st.dictionaries(st.sampled_from(SECTIONS),
                         st.dictionaries(st.sampled_from(KEYS), values, max_size=4),
                         max_size=5)


@FIXTURE_OK
@given(tables)
def test_random_config_tables(tmp_path, data):
    lines = [f"{section} = {_toml_value(table)}" for section, table in data.items()]
    path = tmp_path / "c.toml"
    path.write_text("\n".join(lines) + "\n")
    _loads_or_named_error(path)


@FIXTURE_OK
@given(st.data())
def test_mutated_config_bytes(tmp_path, data):
    text = bytearray(BASE_BYTES)
    for _ in range(data.draw(st.integers(1, 8))):
        op = data.draw(st.sampled_from(["flip", "cut", "insert"]))
        at = data.draw(st.integers(0, max(0, len(text) - 1)))
        if op == "flip" and text:
            text[at] ^= 1 << data.draw(st.integers(0, 7))
        elif op == "cut":
            del text[at:at + data.draw(st.integers(1, 40))]
        else:
            text[at:at] = data.draw(st.binary(min_size=1, max_size=8))
    path = tmp_path / "c.toml"
    path.write_bytes(bytes(text))
    _loads_or_named_error(path)


# -- --set expressions -------------------------------------------------------------------------

dotted = st.lists(st.one_of(st.sampled_from(SECTIONS + KEYS + ["0", "1", "-1", "\u00b2", ""]),
                            st.text(max_size=6)), min_size=1, max_size=4).map(".".join)
set_values = st.one_of(st.sampled_from(["3", "0.5", "true", "{threshold=0.3}", "[1,2]",
                                        "\"rl\"", "nan", "inf", "-1", "=", "{", "x=y"]),
                       st.text(max_size=12))


@pytest.fixture(scope="module")
def base_config(tmp_path_factory):
    path = tmp_path_factory.mktemp("base") / "navigation-quick.toml"
    path.write_bytes(BASE_BYTES)
    return path


@FIXTURE_OK
@given(st.lists(st.tuples(dotted, set_values), min_size=1, max_size=3))
def test_set_expressions(base_config, items):
    expressions = [f"{k}={v}" for k, v in items]
    try:
        overrides = parse_overrides(expressions)
    except CapframeError:
        return
    cfg = _loads_or_named_error(base_config, overrides)
    if cfg is not None:  # accepted: what was set is what the config holds
        for key, value in overrides.items():
            if key == "experiment.trials" and isinstance(value, int):
                assert cfg.experiment.trials == value


def test_set_of_a_valid_key_is_applied(base_config):
    cfg = load_config(base_config, overrides=parse_overrides(["experiment.trials=3",
                                                       "agent={threshold=0.3}"]))
    assert cfg.experiment.trials == 3 and cfg.agent.threshold == 0.3


# -- part files --------------------------------------------------------------------------------

TINY = """\
seed = 2
[experiment]
trials = 1
episodes = 12
workers = 1
early_episodes = 5
combinations = ["fast"]
[task]
name = "navigation"
[pretrain]
episodes = 60
"""


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzzed-run")
    config = root / "c.toml"
    config.write_text(TINY)
    out = root / "out"
    cfg = load_config(config)
    run_experiment(cfg, out, plots=False, log=lambda m: None)
    from capframe.experiment import config_digest

    base = out / "parts" / "trial0000_c00001"
    ident = {"config_sha256": config_digest(cfg), "seed": 2, "trial": 0, "combination": 1}
    kinds = ("returns", "estimates")
    good = read_part(base, ident, _expect(cfg, kinds))
    assert good is not None
    files = {s: base.with_suffix(s).read_bytes()
             for s in (".returns.csv", ".estimates.csv", ".part.json")}
    return base, ident, cfg, kinds, good, files


def _expect(cfg, kinds):
    return PartExpectation(cfg.experiment.agents, cfg.experiment.episodes,
                           ("fast", "open"), "fast", kinds)


def _mutate(data: bytes, draw) -> bytes:
    buf = bytearray(data)
    op = draw(st.sampled_from(["truncate", "flip", "foreign", "splice", "empty"]))
    if op == "truncate":
        return bytes(buf[:draw(st.integers(0, max(0, len(buf) - 1)))])
    if op == "flip" and buf:
        for _ in range(draw(st.integers(1, 4))):
            at = draw(st.integers(0, len(buf) - 1))
            buf[at] ^= 1 << draw(st.integers(0, 7))
        return bytes(buf)
    if op == "foreign":
        return draw(st.sampled_from([b"\x89PNG\r\n\x1a\n", b"PK\x03\x04", b"{}", b"[]",
                                     b"agent,trial\n", (REPO / "README.md").read_bytes()]))
    if op == "splice":
        at = draw(st.integers(0, len(buf)))
        return bytes(buf[:at] + draw(st.binary(max_size=30)) + buf[at:])
    return b""


@FIXTURE_OK
@given(st.data())
def test_damaged_part_files_are_rejected_or_read_exactly(finished, tmp_path_factory, data):
    base, ident, cfg, kinds, good, files = finished
    work = tmp_path_factory.mktemp("part") / base.name
    target = data.draw(st.sampled_from(sorted(files)))
    for suffix, content in files.items():
        work.with_suffix(suffix).write_bytes(
            _mutate(content, data.draw) if suffix == target else content)
    tables = read_part(work, ident, _expect(cfg, kinds))
    assert tables is None or tables == good  # never a silently different result


json_values = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(), st.floats(),
                                     st.text(max_size=8)),
                           lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                   st.dictionaries(st.text(max_size=8), inner,
                                                                   max_size=3)),
                           max_leaves=8)


@FIXTURE_OK
@given(st.data())
def test_edited_part_manifests_are_rejected_or_read_exactly(finished, tmp_path_factory, data):
    base, ident, cfg, kinds, good, files = finished
    manifest = json.loads(files[".part.json"])
    path = data.draw(st.lists(st.sampled_from(
        ["format", "seed", "trial", "combination", "config_sha256", "files", "returns",
         "estimates", "rows", "sha256"]), min_size=1, max_size=3))
    node = manifest
    for key in path[:-1]:
        if not isinstance(node, dict) or not isinstance(node.get(key), dict):
            break
        node = node[key]
    if isinstance(node, dict):
        node[path[-1]] = data.draw(json_values)
    work = tmp_path_factory.mktemp("manifest") / base.name
    for suffix, content in files.items():
        work.with_suffix(suffix).write_bytes(content)
    work.with_suffix(".part.json").write_text(json.dumps(manifest))
    tables = read_part(work, ident, _expect(cfg, kinds))
    assert tables is None or tables == good


def test_a_foreign_part_folder_is_never_trusted(finished, tmp_path):
    base, ident, cfg, kinds, good, files = finished
    other = tmp_path / base.name
    shutil.copy(REPO / "configs" / "navigation-quick.toml", other.with_suffix(".returns.csv"))
    assert read_part(other, ident, _expect(cfg, kinds)) is None
    assert tomllib.loads((REPO / "configs" / "navigation-quick.toml").read_text())
