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
    assert manifest["arrays"]["q"] == {"shape": [3, 4], "dtype": "float64", "finite": True}
    assert manifest["arrays"]["flags"]["finite"] is True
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


# ---------------------------------------------------------------------------------------
# Typed checkpoints (issue 13, item 3): dtype, shape and finiteness declared and checked
# ---------------------------------------------------------------------------------------

from capframe.checkpoint import ArraySpec, check_arrays  # noqa: E402


def _forge(path, arrays, manifest_too=True):
    """Rewrite ``path`` with ``arrays`` (safetensors or npz by the suffix), fix the SHA and,
    with ``manifest_too``, declare the new arrays in the manifest: a forger who knows the
    format. Returns the manifest."""
    if str(path).endswith(".safetensors"):
        import safetensors.numpy

        path.write_bytes(safetensors.numpy.save(arrays))
    else:
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        path.write_bytes(buf.getvalue())
    manifest = json.loads(manifest_path(path).read_text())
    manifest["sha256"] = _sha256(path)
    if manifest_too:
        manifest["arrays"] = {k: {"shape": list(v.shape), "dtype": str(v.dtype)}
                              for k, v in arrays.items()}
    manifest_path(path).write_text(json.dumps(manifest))
    return manifest


def _bank(tmp_path, suffix=".npz"):
    space = CapabilitySpace(("fast", "open"))
    bank = PolicyBank(space, ("a", "b"), [_learner(offset=10 * c) for c in range(4)],
                      _learner(offset=-1), meta={"task": "navigation"})
    path = bank.save(tmp_path / f"bank{suffix}")
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    return space, path, arrays


def _load_bank(space, path):
    return PolicyBank.load(path, space, ("a", "b"), lambda: TabularQ(3, 2))


@pytest.mark.parametrize("dtype", ["U5", "S8", np.int8, np.int64, np.complex128, bool,
                                   "datetime64[s]"])
def test_a_q_table_of_another_type_is_refused_even_with_matching_sha_and_manifest(
        tmp_path, dtype):
    """Today a string, int8 or complex Q-table is converted (np.asarray(..., float64)) and
    changes results without a word."""
    space, path, arrays = _bank(tmp_path)
    arrays["combination2.q"] = arrays["combination2.q"].astype(dtype)
    _forge(path, arrays)
    with pytest.raises(CheckpointError) as exc:
        _load_bank(space, path)
    msg = str(exc.value)
    assert "combination2.q" in msg and "dtype" in msg and "float" in msg


def test_a_learner_file_of_another_type_is_refused(tmp_path):
    path = tmp_path / "q.npz"
    _learner().save(path)
    _forge(path, {"q": _learner().table.astype("U5")})
    with pytest.raises(CheckpointError, match="'q'.*dtype <U5.*float"):
        TabularQ(3, 2).load(path)


def test_load_state_dict_refuses_other_types_in_memory():
    for bad in (np.zeros((3, 2), dtype="U5"), np.zeros((3, 2), dtype=np.int8),
                np.zeros((3, 2), dtype=complex)):
        with pytest.raises(CheckpointError, match="dtype"):
            TabularQ(3, 2).load_state_dict({"q": bad})
    for visits in (np.array([0.5, 1.0, 2.0]), np.array([0, -1, 3]), np.array(["1", "2", "3"])):
        with pytest.raises(CheckpointError, match="visits"):
            TabularQ(3, 2).load_state_dict({"q": np.zeros((3, 2)), "visits": visits})


def test_a_dtype_other_than_the_manifest_declares_is_refused(tmp_path):
    """The file's dtype must equal the manifest's, with no schema at all."""
    path = save_arrays(tmp_path / "a.npz", ARRAYS, META)
    changed = dict(ARRAYS, counts=ARRAYS["counts"].astype(np.int8))
    _forge(path, changed, manifest_too=False)
    with pytest.raises(CheckpointError, match=r"'counts'.*dtype int8.*manifest.*int32"):
        load_arrays(path)


def test_safetensors_header_saying_i32_instead_of_f32_is_refused(tmp_path):
    pytest.importorskip("safetensors")
    arrays = {"w": np.linspace(0, 1, 6, dtype=np.float32).reshape(2, 3)}
    path = save_arrays(tmp_path / "a.safetensors", arrays, META)
    data = path.read_bytes()
    n = int.from_bytes(data[:8], "little")
    header = data[8:8 + n]
    assert b'"F32"' in header
    path.write_bytes(data[:8] + header.replace(b'"F32"', b'"I32"') + data[8 + n:])
    _rewrite_manifest(path, sha256=_sha256(path))
    with pytest.raises(CheckpointError, match=r"'w'.*dtype int32.*manifest.*float32"):
        load_arrays(path)
    # and with the manifest forged too, the caller's schema refuses it
    manifest = json.loads(manifest_path(path).read_text())
    manifest["arrays"]["w"]["dtype"] = "int32"
    manifest_path(path).write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError, match=r"'w'.*dtype int32.*float"):
        load_arrays(path, schema={"w": ArraySpec(kind="f", ndim=2)})


def test_safetensors_typed_round_trip(tmp_path):
    pytest.importorskip("safetensors")
    arrays = {"w": np.ones((2, 3), np.float32), "steps": np.array([7], np.int64)}
    path = save_arrays(tmp_path / "a.safetensors", arrays, META)
    got, _ = load_arrays(path, schema={"w": ArraySpec(kind="f", shape=(2, 3), finite=True),
                                       "steps": ArraySpec(kind="i", ndim=1, min_length=1)})
    assert got["w"].dtype == np.float32 and got["steps"].tolist() == [7]


def test_non_finite_values_are_refused_where_finite_is_required(tmp_path):
    arrays = {"q": np.array([[0.0, np.nan], [1.0, 2.0]]), "x": np.array([np.inf])}
    path = save_arrays(tmp_path / "a.npz", arrays, META)
    manifest = json.loads(manifest_path(path).read_text())
    assert manifest["arrays"]["q"]["finite"] is False
    load_arrays(path)  # nothing requires finite values: loads as saved
    with pytest.raises(CheckpointError, match=r"'q'.*non-finite"):
        load_arrays(path, schema={"q": ArraySpec(kind="f", finite=True)})


def test_non_finite_values_where_the_manifest_declares_finite_are_refused(tmp_path):
    path = save_arrays(tmp_path / "a.npz", {"q": np.zeros((2, 2))}, META)
    assert json.loads(manifest_path(path).read_text())["arrays"]["q"]["finite"] is True
    _forge(path, {"q": np.array([[0.0, np.inf], [0.0, 0.0]])}, manifest_too=False)
    with pytest.raises(CheckpointError, match=r"'q'.*non-finite.*manifest"):
        load_arrays(path)


def test_a_bank_with_a_non_finite_q_table_is_refused(tmp_path):
    space, path, arrays = _bank(tmp_path)
    arrays["random.q"] = arrays["random.q"].copy()
    arrays["random.q"][1, 1] = np.nan
    _forge(path, arrays)
    with pytest.raises(CheckpointError, match=r"random\.q.*non-finite"):
        _load_bank(space, path)


def test_bank_outcome_counts_are_typed(tmp_path):
    from capframe.outcomes import OutcomeCounts

    space = CapabilitySpace(("fast", "open"))
    counts = OutcomeCounts(4)
    counts.record(1, 2, 1, 0, -1.0, False)
    bank = PolicyBank(space, ("a", "b"), [_learner() for _ in range(4)], _learner(),
                      outcomes=counts)
    path = bank.save(tmp_path / "bank.npz")
    assert _load_bank(space, path).outcomes.counts == counts.counts
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["outcomes.counts"] = arrays["outcomes.counts"].astype(np.float64)
    _forge(path, arrays)
    with pytest.raises(CheckpointError, match=r"outcomes\.counts.*dtype float64"):
        _load_bank(space, path)


def test_schema_length_catches_an_empty_steps_array(tmp_path):
    """What the DQN load path needs: ``steps`` 1-d with at least one entry (an empty one is
    an IndexError in dqn.py today)."""
    path = save_arrays(tmp_path / "a.npz", {"steps": np.array([], dtype=np.int64)}, META)
    with pytest.raises(CheckpointError, match=r"'steps'.*length 0.*at least 1"):
        load_arrays(path, schema={"steps": ArraySpec(kind="i", ndim=1, min_length=1)})


def test_schema_names_missing_arrays_and_checks_bounds():
    arrays = {"counts": np.array([1, 0, -2])}
    with pytest.raises(CheckpointError, match=r"lacks array\(s\) \['q'\]"):
        check_arrays(arrays, {"q": ArraySpec(kind="f")}, where="x")
    check_arrays(arrays, {"q": ArraySpec(kind="f", required=False)}, where="x")
    with pytest.raises(CheckpointError, match=r"'counts'.*-2.*at least 0"):
        check_arrays(arrays, {"counts": ArraySpec(kind="iu", minimum=0)}, where="x")
    with pytest.raises(CheckpointError, match=r"'counts'.*shape: saved \(3,\), expected \(2,\)"):
        check_arrays(arrays, {"counts": ArraySpec(shape=(2,))}, where="x")
    with pytest.raises(CheckpointError, match=r"'counts'.*2 dimension"):
        check_arrays(arrays, {"counts": ArraySpec(ndim=2)}, where="x")
    check_arrays(arrays, {"counts": ArraySpec(kind="i", shape=(None,), minimum=-2)}, where="x")
    with pytest.raises(ValueError, match="kind"):
        ArraySpec(kind="x")


@pytest.mark.parametrize("key, value", [("meta", "navigation"), ("arrays", "q"),
                                        ("meta", [1, 2]), ("arrays", None),
                                        ("sha256", 12)])
def test_a_malformed_manifest_is_a_named_error(tmp_path, key, value):
    """Today a string ``meta`` or ``arrays`` gives an AttributeError."""
    path = save_arrays(tmp_path / "a.npz", ARRAYS, META)
    _rewrite_manifest(path, **{key: value})
    with pytest.raises(CheckpointError, match=key):
        load_arrays(path, expected_meta={"task": "navigation"})


@pytest.mark.parametrize("entry", ["q", {"shape": "3x4", "dtype": "float64"},
                                   {"shape": [3, -4], "dtype": "float64"},
                                   {"shape": [3, True], "dtype": "float64"},
                                   {"shape": [3, 4], "dtype": "not-a-dtype"},
                                   {"shape": [3, 4], "dtype": 8},
                                   {"shape": [3, 4], "dtype": "float64", "finite": "yes"}])
def test_a_malformed_array_entry_is_a_named_error(tmp_path, entry):
    path = save_arrays(tmp_path / "a.npz", ARRAYS, META)
    manifest = json.loads(manifest_path(path).read_text())
    manifest["arrays"]["q"] = entry
    manifest_path(path).write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError, match="'q'"):
        load_arrays(path)


def test_an_array_the_manifest_declares_but_the_file_lacks_is_refused(tmp_path):
    path = save_arrays(tmp_path / "a.npz", ARRAYS, META)
    manifest = json.loads(manifest_path(path).read_text())
    manifest["arrays"]["extra"] = {"shape": [1], "dtype": "float64"}
    manifest_path(path).write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError, match="'extra'"):
        load_arrays(path)


def _fifo(path):
    import os

    os.mkfifo(path)
    return path


@pytest.mark.parametrize("make, kind", [
    (lambda p: _fifo(p), "FIFO"),
    (lambda p: (p.mkdir(), p)[1], "directory"),
    (lambda p: __import__("pathlib").Path("/dev/zero"), "character device"),
])
def test_a_bank_path_that_is_not_a_regular_file_is_refused_by_name(tmp_path, make, kind):
    """Today a FIFO or /dev/zero is "no such file". A FIFO is never opened (it would
    block)."""
    path = make(tmp_path / "bank.npz")
    with pytest.raises(CheckpointError) as exc:
        load_arrays(path)
    assert "not a regular file" in str(exc.value) and kind in str(exc.value)


def test_a_manifest_that_is_a_fifo_is_refused_without_blocking(tmp_path):
    import signal

    path = save_arrays(tmp_path / "a.npz", ARRAYS, META)
    manifest_path(path).unlink()
    _fifo(manifest_path(path))
    old = signal.signal(signal.SIGALRM, lambda *a: pytest.fail("blocked on the FIFO"))
    signal.alarm(10)
    try:
        with pytest.raises(CheckpointError, match="manifest.*not a regular file.*FIFO"):
            load_arrays(path)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def test_importing_checkpoint_has_no_process_wide_side_effect():
    """Importing must not call os.umask (it sets the umask of the whole process, if only
    for a moment: a thread creating a file then gets mode 0666)."""
    import subprocess
    import sys

    code = ("import os\n"
            "def boom(*a):\n    raise SystemExit('os.umask called at import')\n"
            "os.umask = boom\n"
            "import capframe.checkpoint\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_saved_files_get_the_usual_mode_under_the_umask(tmp_path, umask, mode):
    import subprocess
    import sys

    code = (f"import os, numpy as np\nos.umask({umask})\n"
            "from capframe.checkpoint import save_arrays\n"
            f"save_arrays({str(tmp_path / 'a.npz')!r}, {{'x': np.zeros(2)}}, {{}})\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    for name in ("a.npz", "a.npz.json"):
        assert (tmp_path / name).stat().st_mode & 0o777 == mode
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz", "a.npz.json"]
