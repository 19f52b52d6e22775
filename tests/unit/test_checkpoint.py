"""Checkpoints: .npz without pickle plus a JSON manifest with a checksum."""

from __future__ import annotations

import hashlib
import io
import json
import re

import numpy as np
import pytest

from capframe.bank import PolicyBank
from capframe.capabilities import CapabilitySpace
from capframe.checkpoint import FORMAT, load_arrays, manifest_path, save_arrays
from capframe.errors import CheckpointError
from capframe_plugins.learners.tabular_q import TabularQ

ARRAYS = {
    "q": np.arange(12, dtype=np.float64).reshape(3, 4) / 7,
    "counts": np.array([1, 2, 3], dtype=np.int32),
    "flags": np.array([True, False]),
    "scalar": np.array(2.5),
}
META = {"task": "navigation", "capabilities": ["fast", "open"], "k": 2}


def _rewrite_manifest(path, **changes):
    mpath = manifest_path(path)
    manifest = json.loads(mpath.read_text())
    manifest.update(changes)
    mpath.write_text(json.dumps(manifest))


def _sha256(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_round_trip(tmp_path):
    path = save_arrays(tmp_path / "bank.npz", ARRAYS, META)
    assert path == tmp_path / "bank.npz"
    manifest = json.loads(manifest_path(path).read_text())
    assert manifest["format"] == FORMAT and manifest["sha256"] == _sha256(path)
    assert manifest["arrays"]["q"] == {"shape": [3, 4], "dtype": "float64"}
    arrays, meta = load_arrays(path, expected_meta={"task": "navigation"})
    assert set(arrays) == set(ARRAYS)
    for k, v in ARRAYS.items():
        np.testing.assert_array_equal(arrays[k], v)
        assert arrays[k].dtype == v.dtype
    assert meta == META


def test_expected_meta_compares_json_normal_forms(tmp_path):
    path = save_arrays(tmp_path / "a.npz", ARRAYS, META)
    load_arrays(path, expected_meta={"capabilities": ("fast", "open")})  # tuple == list


def test_wrong_expected_meta_says_saved_and_expected(tmp_path):
    path = save_arrays(tmp_path / "a.npz", ARRAYS, META)
    with pytest.raises(CheckpointError) as exc:
        load_arrays(path, expected_meta={"task": "manipulation", "k": 2,
                                         "capabilities": ["fast"]})
    msg = str(exc.value)
    assert "task: saved 'navigation', expected 'manipulation'" in msg
    assert "capabilities: saved ['fast', 'open'], expected ['fast']" in msg
    assert re.search(r"\bk: saved", msg) is None  # the matching key is not reported


def test_truncated_file_is_refused(tmp_path):
    path = save_arrays(tmp_path / "a.npz", ARRAYS, META)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_arrays(path)


def test_truncated_file_with_matching_checksum_is_still_refused(tmp_path):
    path = save_arrays(tmp_path / "a.npz", ARRAYS, META)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    _rewrite_manifest(path, sha256=_sha256(path))
    with pytest.raises(CheckpointError, match="not a plain-array npz"):
        load_arrays(path)


@pytest.mark.parametrize("where", [0.1, 0.5, 0.9])
def test_altered_byte_is_refused_with_checksum_message(tmp_path, where):
    path = save_arrays(tmp_path / "a.npz", ARRAYS, META)
    data = bytearray(path.read_bytes())
    i = int(len(data) * where)
    data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError) as exc:
        load_arrays(path)
    assert "checksum mismatch" in str(exc.value) and "altered" in str(exc.value)


def test_missing_file_or_manifest(tmp_path):
    with pytest.raises(CheckpointError, match="no such file"):
        load_arrays(tmp_path / "nothing.npz")
    path = save_arrays(tmp_path / "a.npz", ARRAYS, META)
    manifest_path(path).unlink()
    with pytest.raises(CheckpointError, match="manifest"):
        load_arrays(path)


def test_wrong_format_or_unreadable_manifest(tmp_path):
    path = save_arrays(tmp_path / "a.npz", ARRAYS, META)
    _rewrite_manifest(path, format="other/9")
    with pytest.raises(CheckpointError, match="other/9"):
        load_arrays(path)
    manifest_path(path).write_text("{not json")
    with pytest.raises(CheckpointError, match="JSON"):
        load_arrays(path)


def test_manifest_shape_mismatch_is_refused(tmp_path):
    path = save_arrays(tmp_path / "a.npz", ARRAYS, META)
    manifest = json.loads(manifest_path(path).read_text())
    manifest["arrays"]["q"]["shape"] = [4, 3]
    manifest_path(path).write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError, match="'q' has shape \\[3, 4\\]"):
        load_arrays(path)


def test_saving_an_object_array_is_refused(tmp_path):
    with pytest.raises(CheckpointError, match="dtype object"):
        save_arrays(tmp_path / "a.npz", {"x": np.array([{"a": 1}], dtype=object)}, {})
    assert not (tmp_path / "a.npz").exists()


class _Trap:
    """Unpickling this creates ``marker`` (``open(marker, "w")``): proof that code ran."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _craft_pickle_npz(path, marker) -> None:
    arr = np.empty(1, dtype=object)
    arr[0] = _Trap(marker)
    buf = io.BytesIO()
    np.savez(buf, q=arr)  # np.savez pickles object arrays
    path.write_bytes(buf.getvalue())


def test_crafted_pickle_would_run_code_if_unpickled(tmp_path):
    """Control: the crafted file really runs code when loaded with pickle allowed."""
    marker = tmp_path / "control-marker"
    path = tmp_path / "control.npz"
    _craft_pickle_npz(path, marker)
    with np.load(path, allow_pickle=True) as data:
        f = data["q"][0]
    f.close()
    assert marker.exists()


def test_pickled_object_array_is_refused_and_its_code_never_runs(tmp_path):
    marker = tmp_path / "pwned-marker"
    path = save_arrays(tmp_path / "bank.npz", {"q": np.zeros(1)}, META)
    _craft_pickle_npz(path, marker)
    # a forger who also rewrites the manifest: only the pickle guard stands in the way
    manifest = json.loads(manifest_path(path).read_text())
    manifest["sha256"] = _sha256(path)
    manifest["arrays"] = {"q": {"shape": [1], "dtype": "object"}}
    manifest_path(path).write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError) as exc:
        load_arrays(path, expected_meta={"task": "navigation"})
    assert "not a plain-array npz" in str(exc.value)
    assert "checksum" not in str(exc.value)
    assert not marker.exists()


# ---------------------------------------------------------------------------------------
# Learner and bank files
# ---------------------------------------------------------------------------------------


def _learner(n_states=3, n_actions=2, offset=0.0) -> TabularQ:
    t = TabularQ(n_states, n_actions)
    t.q = [[offset + s * n_actions + a for a in range(n_actions)] for s in range(n_states)]
    return t


def test_tabular_learner_round_trip_and_shape_mismatch(tmp_path):
    src = _learner()
    src.save(tmp_path / "q.npz")
    dst = TabularQ(3, 2)
    dst.load(tmp_path / "q.npz")
    assert dst.q == src.q
    wrong = TabularQ(4, 2)
    with pytest.raises(CheckpointError, match=r"saved \(3, 2\), expected \(4, 2\)"):
        wrong.load(tmp_path / "q.npz")


def test_policy_bank_round_trip_and_refusal_for_other_capabilities(tmp_path):
    space = CapabilitySpace(("fast", "open"))
    bank = PolicyBank(space, ("a", "b"), [_learner(offset=10 * c) for c in range(4)],
                      _learner(offset=-1), meta={"task": "navigation"})
    path = bank.save(tmp_path / "bank.npz")
    loaded = PolicyBank.load(path, space, ("a", "b"), lambda: TabularQ(3, 2),
                             expected_meta={"task": "navigation"})
    np.testing.assert_array_equal(loaded.tabular, bank.tabular)
    assert loaded.random_policy.q == bank.random_policy.q
    assert loaded.meta["task"] == "navigation"
    other = CapabilitySpace(("fast", "strong"))
    with pytest.raises(CheckpointError) as exc:
        PolicyBank.load(path, other, ("a", "b"), lambda: TabularQ(3, 2))
    assert "capabilities: saved ['fast', 'open'], expected ['fast', 'strong']" in str(exc.value)
    with pytest.raises(CheckpointError, match="actions: saved"):
        PolicyBank.load(path, space, ("a", "c"), lambda: TabularQ(3, 2))
