"""Fuzzing the checkpoint loader (issue 13): bank files and manifests truncated, bit-flipped,
overwritten, replaced by foreign files, their JSON mutated. Every input must give a
:class:`CheckpointError` or a correct load, never another exception, and never a changed
result: with the manifest's checksum left as it was, any change to the array file is refused;
a load after a change to the manifest alone gives exactly the saved arrays; with the
checksum forged to match (the one thing a checksum cannot catch), what loads is still typed
as the learner reads it (float, finite, of its shape; counts non-negative integers).

Examples per test: ``CAPFRAME_FUZZ_EXAMPLES`` when set, else the hypothesis profile's with
``HYPOTHESIS_PROFILE=fuzz`` (2,000, tests/conftest.py), else 25 (a few seconds in all); e.g.
``HYPOTHESIS_PROFILE=fuzz pytest -m fuzz tests/unit/test_checkpoint_fuzz.py
--hypothesis-show-statistics``.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from capframe.bank import PolicyBank
from capframe.capabilities import CapabilitySpace
from capframe.checkpoint import ArraySpec, load_arrays, manifest_path, save_arrays
from capframe.errors import CheckpointError
from capframe.outcomes import OutcomeCounts
from capframe_plugins.learners.tabular_q import TabularQ

pytestmark = pytest.mark.fuzz

EXAMPLES = int(os.environ.get("CAPFRAME_FUZZ_EXAMPLES") or (
    settings.default.max_examples if os.environ.get("HYPOTHESIS_PROFILE") == "fuzz" else 25))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

SPACE = CapabilitySpace(("fast", "open"))
ACTIONS = ("a", "b")
N_STATES, N_ACTIONS = 3, 2
META = {"task": "navigation"}


def _learner(offset: float) -> TabularQ:
    t = TabularQ(N_STATES, N_ACTIONS)
    t.q = [[offset + s * N_ACTIONS + a + 0.25 for a in range(N_ACTIONS)]
           for s in range(N_STATES)]
    t.visits = [s + 1 for s in range(N_STATES)]
    return t


def _saved(suffix: str) -> tuple[bytes, bytes, dict[str, np.ndarray]]:
    """A small bank (so flips often hit headers) as ``(file bytes, manifest bytes,
    arrays)``."""
    counts = OutcomeCounts(4)
    counts.record(1, 2, 1, 0, -1.0, False)
    counts.record(3, 0, 0, 1, -2.5, True)
    bank = PolicyBank(SPACE, ACTIONS, [_learner(10 * c) for c in range(4)], _learner(-1),
                      meta=dict(META), outcomes=counts)
    with tempfile.TemporaryDirectory() as d:
        path = bank.save(Path(d) / f"bank{suffix}")
        arrays, _ = load_arrays(path)
        return path.read_bytes(), manifest_path(path).read_bytes(), arrays


BASES = {".npz": _saved(".npz")}
try:
    import safetensors  # noqa: F401

    BASES[".safetensors"] = _saved(".safetensors")
except ImportError:  # the test extra installs it; without it only .npz is fuzzed
    pass


def _foreign() -> st.SearchStrategy[bytes]:
    """Files that are not a capframe bank."""
    def npz(arrays):
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return buf.getvalue()

    def zip_of(name, text):
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as zf:
            zf.writestr(name, text)
        return buf.getvalue()

    small = st.lists(st.floats(allow_nan=True), max_size=6).map(np.array)
    return st.one_of(
        st.binary(max_size=600),
        st.just(b""),
        st.builds(npz, st.dictionaries(st.sampled_from(["q", "random.q", "combination0.q",
                                                        "outcomes.keys"]), small,
                                       max_size=3)),
        st.builds(zip_of, st.sampled_from(["random.q.npy", "x.txt", "../evil.npy"]),
                  st.binary(max_size=200)),
        st.just(json.dumps({"format": "capframe-arrays/1"}).encode()),
    )


@st.composite
def _mutated(draw, data: bytes) -> bytes:
    """``data`` truncated, bit-flipped, overwritten, extended, or replaced by a foreign
    file."""
    kind = draw(st.sampled_from(["truncate", "flip", "overwrite", "insert", "append",
                                 "foreign"]))
    n = len(data)
    if kind == "foreign":
        return draw(_foreign())
    if kind == "truncate":
        return data[:draw(st.integers(0, max(0, n - 1)))]
    buf = bytearray(data)
    if kind == "flip":
        for _ in range(draw(st.integers(1, 4))):
            # half the flips in the first and last 512 bytes: headers, central directory
            i = draw(st.one_of(st.integers(0, min(n, 512) - 1),
                               st.integers(max(0, n - 512), n - 1), st.integers(0, n - 1)))
            buf[i] ^= 1 << draw(st.integers(0, 7))
        return bytes(buf)
    if kind == "overwrite":
        i = draw(st.integers(0, n - 1))
        chunk = draw(st.binary(min_size=1, max_size=16))
        buf[i:i + len(chunk)] = chunk
        return bytes(buf[:max(n, i + len(chunk))])
    if kind == "insert":
        i = draw(st.integers(0, n))
        return bytes(buf[:i]) + draw(st.binary(min_size=1, max_size=16)) + bytes(buf[i:])
    return data + draw(st.binary(min_size=1, max_size=64))


def _forge_sha(manifest: bytes, data: bytes) -> bytes:
    m = json.loads(manifest)
    m["sha256"] = hashlib.sha256(data).hexdigest()
    return json.dumps(m).encode()


class _Files:
    """A fresh folder per example holding ``bank<suffix>`` and its manifest."""

    def __init__(self, suffix: str, data: bytes, manifest: bytes):
        self.dir = Path(tempfile.mkdtemp(prefix="capframe-fuzz-"))
        self.path = self.dir / f"bank{suffix}"
        self.path.write_bytes(data)
        manifest_path(self.path).write_bytes(manifest)

    def __enter__(self) -> Path:
        return self.path

    def __exit__(self, *exc) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


def _load_bank(path: Path) -> PolicyBank:
    return PolicyBank.load(path, SPACE, ACTIONS, lambda: TabularQ(N_STATES, N_ACTIONS),
                           expected_meta=META)


def _assert_typed(bank: PolicyBank) -> None:
    """What loaded is what the learner and the outcome source read."""
    for p in [*bank.policies, bank.random_policy]:
        table = p.table
        assert table.shape == (N_STATES, N_ACTIONS) and np.isfinite(table).all()
        assert all(type(row) is list and all(type(v) is float for v in row) for row in p.q)
        assert len(p.visits) == N_STATES and all(type(v) is int and v >= 0 for v in p.visits)
    if bank.outcomes is not None:
        for (c, s, a, s2, r, t), n in bank.outcomes.counts.items():
            assert 0 <= c < 4 and min(s, a, s2) >= 0 and np.isfinite(r) and n >= 1


def _assert_original(bank: PolicyBank, arrays: dict[str, np.ndarray]) -> None:
    for i, p in enumerate(bank.policies):
        np.testing.assert_array_equal(p.table, arrays[f"combination{i}.q"])
    np.testing.assert_array_equal(bank.random_policy.table, arrays["random.q"])
    assert bank.outcomes is not None and bank.outcomes.total == 2


SUFFIXES = sorted(BASES)


@pytest.mark.parametrize("suffix", SUFFIXES)
@FUZZ
@given(data=st.data())
def test_a_changed_bank_file_is_refused(suffix, data):
    """The manifest as saved: every change to the array file is a CheckpointError."""
    original, manifest, arrays = BASES[suffix]
    changed = data.draw(_mutated(original), label="bank bytes")
    with _Files(suffix, changed, manifest) as path:
        if changed == original:
            _assert_original(_load_bank(path), arrays)
        else:
            with pytest.raises(CheckpointError):
                _load_bank(path)


@pytest.mark.parametrize("suffix", SUFFIXES)
@FUZZ
@given(data=st.data())
def test_a_changed_bank_file_with_a_forged_checksum_loads_typed_or_is_refused(suffix, data):
    original, manifest, arrays = BASES[suffix]
    changed = data.draw(_mutated(original), label="bank bytes")
    with _Files(suffix, changed, _forge_sha(manifest, changed)) as path:
        try:
            bank = _load_bank(path)
        except CheckpointError:
            return
        _assert_typed(bank)
        if changed == original:
            _assert_original(bank, arrays)


def _json_values() -> st.SearchStrategy:
    leaf = (st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats() |
            st.text(max_size=12) | st.sampled_from(["float64", "<U5", "int8", "object", "O",
                                                    "complex128", "f8,i4", "(3,)f8"]))
    return st.recursive(leaf, lambda c: st.lists(c, max_size=3) |
                        st.dictionaries(st.text(max_size=6), c, max_size=3), max_leaves=8)


@st.composite
def _mutated_manifest(draw, manifest: dict) -> dict:
    """One to three edits of the manifest's JSON tree: a key deleted, renamed or added, a
    value replaced (by any JSON value, or one of another type), a list resized."""
    m = json.loads(json.dumps(manifest))
    for _ in range(draw(st.integers(1, 3))):
        node, depth = m, draw(st.integers(0, 3))
        for _ in range(depth):  # walk down to a random container
            children = list(node.values()) if isinstance(node, dict) else \
                node if isinstance(node, list) else []
            containers = [c for c in children if isinstance(c, (dict, list)) and c]
            if not containers:
                break
            node = draw(st.sampled_from(containers))
        op = draw(st.sampled_from(["delete", "replace", "rename", "add"]))
        if isinstance(node, dict) and node:
            key = draw(st.sampled_from(sorted(node)))
            if op == "delete":
                del node[key]
            elif op == "replace":
                node[key] = draw(_json_values())
            elif op == "rename":
                node[draw(st.text(max_size=8))] = node.pop(key)
            else:
                node[draw(st.text(max_size=8))] = draw(_json_values())
        elif isinstance(node, list) and node:
            i = draw(st.integers(0, len(node) - 1))
            if op == "delete":
                del node[i]
            elif op in ("replace", "rename"):
                node[i] = draw(_json_values())
            else:
                node.append(draw(_json_values()))
    if draw(st.booleans()):  # and sometimes the whole thing replaced by another type
        return m
    return m if draw(st.integers(0, 9)) else draw(_json_values())


@pytest.mark.parametrize("suffix", SUFFIXES)
@FUZZ
@given(data=st.data())
def test_a_mutated_manifest_is_refused_or_gives_exactly_the_saved_arrays(suffix, data):
    """The manifest's JSON tree edited, or its bytes truncated, flipped or replaced."""
    original, manifest, arrays = BASES[suffix]
    if data.draw(st.booleans(), label="edit the JSON tree"):
        changed = json.dumps(data.draw(_mutated_manifest(json.loads(manifest)),
                                       label="manifest")).encode()
    else:
        changed = data.draw(_mutated(manifest), label="manifest bytes")
    with _Files(suffix, original, changed) as path:
        try:
            bank = _load_bank(path)
        except CheckpointError:
            return
        _assert_original(bank, arrays)


@FUZZ
@given(arrays=st.dictionaries(
    st.sampled_from(["q", "steps", "visits"]),
    st.one_of(st.lists(st.floats(), max_size=5).map(np.array),
              st.lists(st.integers(-2**31, 2**31 - 1), max_size=5).map(
                  lambda v: np.array(v, dtype=np.int64)),
              st.lists(st.booleans(), max_size=4).map(np.array),
              st.lists(st.text(max_size=3), max_size=3).map(np.array),
              st.lists(st.complex_numbers(), max_size=3).map(np.array)),
    max_size=3))
def test_any_plain_arrays_load_as_saved_or_are_refused_by_the_schema(arrays):
    """Files written by capframe with arbitrary plain arrays: each loads exactly as saved
    without a schema, and with the DQN-style schema either meets it or is refused."""
    schema = {"q": ArraySpec(kind="f", ndim=1, finite=True),
              "steps": ArraySpec(kind="i", ndim=1, min_length=1, minimum=0),
              "visits": ArraySpec(kind="iu", ndim=1, minimum=0, required=False)}
    d = Path(tempfile.mkdtemp(prefix="capframe-fuzz-"))
    try:
        path = save_arrays(d / "a.npz", arrays, META)
        got, meta = load_arrays(path)
        assert meta == META and set(got) == set(arrays)
        for k, v in arrays.items():
            assert got[k].dtype == v.dtype
            np.testing.assert_array_equal(got[k], v)
        try:
            typed, _ = load_arrays(path, schema=schema)
        except CheckpointError:
            return
        q, steps = typed["q"], typed["steps"]
        assert q.dtype.kind == "f" and np.isfinite(q).all()
        assert steps.dtype.kind == "i" and len(steps) >= 1 and (steps >= 0).all()
    finally:
        shutil.rmtree(d, ignore_errors=True)
