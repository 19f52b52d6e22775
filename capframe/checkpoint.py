"""Files that run no code when loaded: ``.npz`` (``allow_pickle=False``) or ``.safetensors``
(chosen by the file's suffix; safetensors needs the ``safetensors`` package, e.g. the ``dqn``
extra) plus a JSON manifest.

The manifest holds a SHA-256 of the array file, every array's ``shape``, ``dtype`` and (for
numbers) whether all its values are ``finite``, and free metadata (task, spaces, capability
names, parameters). Loading refuses anything that is not a regular file (a FIFO, a
directory, ``/dev/zero``) before opening it, checks the manifest's structure and the checksum
before parsing, refuses object arrays, checks that the file holds exactly the arrays the
manifest declares with the declared dtype and shape (for ``.npz`` before any array's data is
read) and finiteness, compares the metadata the caller expects against what was saved, and
checks the arrays against the caller's ``schema`` (:class:`ArraySpec` per name): what the
caller will use them as. Every refusal is a :class:`~capframe.errors.CheckpointError`
naming the file, the array and what was expected.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import secrets
import stat
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from capframe.errors import CheckpointError

FORMAT = "capframe-arrays/1"

_KINDS = {"b": "bool", "i": "signed integer", "u": "unsigned integer", "f": "float",
          "c": "complex", "U": "unicode string", "S": "byte string", "M": "datetime",
          "m": "timedelta", "V": "void/structured"}
"""numpy dtype kinds an :class:`ArraySpec` may allow (never ``O``, object: it needs
pickle)."""
_NUMERIC = "biufc"
_DEFLATE_RATIO = 1100
"""Bound on a zip member's uncompressed/compressed size (deflate's limit is about 1032)."""


@dataclass(frozen=True)
class ArraySpec:
    """What a caller will use a checkpoint array as; :func:`check_arrays` refuses the rest.

    ``kind``: the numpy dtype kinds allowed (``"f"`` float, ``"i"`` signed and ``"u"``
    unsigned integer, ``"b"`` bool, ``"c"`` complex, ...; default ``"biuf"``, real numbers of
    any width). ``shape``: the exact shape, ``None`` for an axis of any length; ``ndim``: the
    number of axes (implied by ``shape``); ``min_length``: the least length of the first
    axis (e.g. 1 for an array read as ``a[0]``). ``finite``: no NaN or infinity.
    ``minimum`` / ``maximum``: bounds on every value (numbers only). ``required``: False for
    an array that may be absent."""

    kind: str = "biuf"
    shape: tuple[int | None, ...] | None = None
    ndim: int | None = None
    min_length: int = 0
    finite: bool = False
    minimum: float | None = None
    maximum: float | None = None
    required: bool = True

    def __post_init__(self):
        if not self.kind or any(k not in _KINDS for k in self.kind):
            raise ValueError(f"ArraySpec kind {self.kind!r}: use dtype kinds from "
                             f"{''.join(_KINDS)} (b bool, i/u integer, f float, c complex)")
        if self.shape is not None:
            object.__setattr__(self, "shape", tuple(self.shape))
            if self.ndim is not None and self.ndim != len(self.shape):
                raise ValueError(f"ArraySpec ndim {self.ndim} contradicts shape {self.shape}")
        if (self.minimum is not None or self.maximum is not None or self.finite) and \
                any(k not in _NUMERIC for k in self.kind):
            raise ValueError("ArraySpec finite, minimum and maximum apply to numbers only "
                             f"(kinds {_NUMERIC}), not kind {self.kind!r}")

    def describe_kind(self) -> str:
        if set(self.kind) == {"i", "u"}:
            return "an integer type"
        return " or ".join(f"a {_KINDS[k]}" for k in self.kind) + " type"


def prefixed(schema: Mapping[str, ArraySpec], prefix: str) -> dict[str, ArraySpec]:
    """``schema`` for the arrays stored under ``prefix`` (e.g. ``"combination3."``)."""
    return {prefix + k: v for k, v in schema.items()}


def _shape_text(shape) -> str:
    dims = ["*" if d is None else str(d) for d in shape]
    return "(" + ", ".join(dims) + ("," if len(dims) == 1 else "") + ")"


def check_arrays(arrays: Mapping[str, Any], schema: Mapping[str, ArraySpec],
                 where: str = "checkpoint") -> None:
    """Raise :class:`CheckpointError` unless every array of ``schema`` is present (unless
    not ``required``) and meets its :class:`ArraySpec`. Arrays ``schema`` does not name are
    not checked. Nothing is converted: a float table stored as strings is refused, not
    parsed."""
    missing = [k for k, spec in schema.items() if spec.required and k not in arrays]
    if missing:
        raise CheckpointError(f"{where}: lacks array(s) {missing}; has {sorted(arrays)}")
    for name, spec in schema.items():
        if name in arrays:
            _check_one(np.asarray(arrays[name]), name, spec, where)


def _check_one(arr: np.ndarray, name: str, spec: ArraySpec, where: str) -> None:
    def refuse(what: str):
        raise CheckpointError(f"{where}: array {name!r} {what}")

    if arr.dtype.kind not in spec.kind:
        refuse(f"has dtype {arr.dtype}; expected {spec.describe_kind()}")
    if spec.shape is not None:
        if arr.ndim != len(spec.shape) or any(w is not None and w != d
                                              for d, w in zip(arr.shape, spec.shape)):
            refuse(f"shape: saved {_shape_text(arr.shape)}, expected "
                   f"{_shape_text(spec.shape)}")
    elif spec.ndim is not None and arr.ndim != spec.ndim:
        refuse(f"has {arr.ndim} dimension(s) (shape {_shape_text(arr.shape)}); expected "
               f"{spec.ndim} dimension(s)")
    if spec.min_length:
        n = len(arr) if arr.ndim else 0
        if n < spec.min_length:
            refuse(f"has length {n} (shape {_shape_text(arr.shape)}); expected at least "
                   f"{spec.min_length} entries")
    if arr.size == 0:
        return
    if spec.finite and arr.dtype.kind in "fc" and not np.isfinite(arr).all():
        refuse("contains non-finite values (NaN or infinity); expected finite values")
    if spec.minimum is not None:
        low = arr.min() if arr.dtype.kind != "c" else None
        if low is not None and low < spec.minimum:
            refuse(f"has value {low.item()!r} below the minimum; expected values at least "
                   f"{spec.minimum}")
    if spec.maximum is not None:
        high = arr.max() if arr.dtype.kind != "c" else None
        if high is not None and high > spec.maximum:
            refuse(f"has value {high.item()!r} above the maximum; expected values at most "
                   f"{spec.maximum}")


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    return _sha256(Path(path))


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def manifest_path(path: str | Path) -> Path:
    path = Path(path)
    return path.with_name(path.name + ".json")


def atomic_write_bytes(path: Path, data) -> None:
    """Write through a temporary file in the same folder and rename: never a half file.
    ``data``: bytes, or an iterable of bytes written one after another (never joined). The
    file is created with mode 0666 less the process's umask (as ``open`` would), and the
    umask is never read or changed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
        try:
            fd = os.open(tmp, flags, 0o666)  # the kernel applies the umask
            break
        except FileExistsError:
            continue
    else:
        raise FileExistsError(f"{path.parent}: cannot create a temporary file")
    try:
        with os.fdopen(fd, "wb") as f:
            if isinstance(data, (bytes, bytearray, memoryview)):
                f.write(data)
            else:
                for chunk in data:
                    f.write(chunk)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.lexists(tmp):
            os.unlink(tmp)
        raise


def _declaration(v: np.ndarray) -> dict[str, Any]:
    out: dict[str, Any] = {"shape": list(v.shape), "dtype": str(v.dtype)}
    if v.dtype.kind in _NUMERIC:
        out["finite"] = bool(v.dtype.kind not in "fc" or np.isfinite(v).all())
    return out


def save_arrays(path: str | Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> Path:
    """Save ``arrays`` to ``path`` (``.npz``, or ``.safetensors`` by the suffix) and
    ``path + ".json"`` (manifest: checksum, each array's shape, dtype and finiteness, and
    ``meta``)."""
    path = Path(path)
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    for k, v in arrays.items():
        if v.dtype.hasobject:
            raise CheckpointError(f"array {k!r} has dtype object, which cannot be saved safely")
    if _is_safetensors(path):
        try:  # np.require keeps 0-d arrays 0-d (ascontiguousarray would make them 1-d)
            data = _safetensors().save({k: np.require(v, requirements="C")
                                        for k, v in arrays.items()})
        except Exception as exc:  # e.g. a dtype safetensors cannot store
            raise CheckpointError(f"{path}: cannot save as safetensors: "
                                  f"{type(exc).__name__}: {exc}") from exc
    else:
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        data = buf.getvalue()
    atomic_write_bytes(path, data)
    manifest = {
        "format": FORMAT,
        "file": path.name,
        "sha256": hashlib.sha256(data).hexdigest(),
        "arrays": {k: _declaration(v) for k, v in arrays.items()},
        "meta": meta,
    }
    atomic_write_bytes(manifest_path(path), json.dumps(manifest, indent=2, sort_keys=True).encode())
    return path


def load_arrays(
    path: str | Path, expected_meta: dict[str, Any] | None = None,
    schema: Mapping[str, ArraySpec] | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Load what :func:`save_arrays` wrote, refusing anything altered, truncated, pickled,
    mistyped or made for something else. ``expected_meta`` keys must equal the saved ones;
    ``schema`` (array name -> :class:`ArraySpec`) says what the caller will use the arrays as
    (see :func:`check_arrays`)."""
    path = Path(path)
    mpath = manifest_path(path)
    _require_regular(path, f"{path}", "no such file")
    _require_regular(mpath, f"{path}: its manifest {mpath.name}", "is missing")
    manifest = _read_manifest(mpath)
    declared = _declared_arrays(manifest, mpath)
    data = _read_bytes(path)
    digest = hashlib.sha256(data).hexdigest()
    if digest != manifest["sha256"]:
        raise CheckpointError(
            f"{path}: checksum mismatch (file {digest[:12]}..., manifest "
            f"{manifest['sha256'][:12]}...): the file was altered or truncated"
        )
    meta = manifest.get("meta", {})
    if expected_meta:
        bad = [
            f"{k}: saved {meta.get(k)!r}, expected {v!r}"
            for k, v in expected_meta.items()
            if _normal(meta.get(k)) != _normal(v)
        ]
        if bad:
            raise CheckpointError(f"{path} was saved for something else: " + "; ".join(bad))
    if _is_safetensors(path):
        arrays = _parse_safetensors(data, path)
    else:
        arrays = _parse_npz(data, path, declared)
    missing = sorted(set(declared) - set(arrays))
    if missing:
        raise CheckpointError(f"{path}: the manifest declares array(s) {missing} that the file "
                              "lacks")
    for k, v in arrays.items():
        want = declared.get(k)
        if want is None:
            raise CheckpointError(f"{path}: array {k!r} is not declared in the manifest")
        shape, dtype, finite = want
        if v.dtype != dtype:
            raise CheckpointError(f"{path}: array {k!r} has dtype {v.dtype}, the manifest "
                                  f"declares {dtype}")
        if tuple(v.shape) != shape:
            raise CheckpointError(f"{path}: array {k!r} has shape {list(v.shape)}, manifest "
                                  f"says {list(shape)}")
        if finite and v.dtype.kind in "fc" and v.size and not np.isfinite(v).all():
            raise CheckpointError(f"{path}: array {k!r} contains non-finite values, the "
                                  "manifest declares them finite")
    if schema:
        check_arrays(arrays, schema, where=str(path))
    return arrays, meta


def _require_regular(path: Path, what: str, absent: str) -> None:
    """Refuse ``path`` unless it is a regular file (after symlinks), without opening it: a
    FIFO would block, ``/dev/zero`` never ends."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise CheckpointError(f"{what}: {absent}") from None
    except OSError as exc:
        raise CheckpointError(f"{what}: cannot be read ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        kind = ("a directory" if stat.S_ISDIR(st.st_mode) else
                "a FIFO (named pipe)" if stat.S_ISFIFO(st.st_mode) else
                "a character device" if stat.S_ISCHR(st.st_mode) else
                "a block device" if stat.S_ISBLK(st.st_mode) else
                "a socket" if stat.S_ISSOCK(st.st_mode) else "another kind of file")
        raise CheckpointError(f"{what}: not a regular file but {kind}; give the path of a "
                              "file written by capframe")


def _read_bytes(path: Path) -> bytes:
    """The bytes of a file :func:`_require_regular` accepted. Opened non-blocking and
    checked again, so a FIFO put in its place meanwhile is refused, not waited on."""
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise CheckpointError(f"{path}: not a regular file (it was replaced while "
                                  "loading)")
        try:
            return f.read()
        except OSError as exc:
            raise CheckpointError(f"{path}: cannot be read ({exc.strerror or exc})") from None


def _read_manifest(mpath: Path) -> dict[str, Any]:
    """The manifest as a dict with a valid ``format``, ``sha256`` and ``meta``."""
    try:
        manifest = json.loads(_read_bytes(mpath))
    except (ValueError, RecursionError) as exc:  # also UnicodeDecodeError
        raise CheckpointError(f"{mpath}: not a readable JSON manifest ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise CheckpointError(
            f"{mpath}: format {manifest.get('format') if isinstance(manifest, dict) else None!r}"
            f", expected {FORMAT!r}"
        )
    sha = manifest.get("sha256")
    if not isinstance(sha, str) or len(sha) != 64 or \
            any(ch not in "0123456789abcdef" for ch in sha):
        raise CheckpointError(f"{mpath}: 'sha256' must be 64 lowercase hex digits, got "
                              f"{_short(sha)}")
    if not isinstance(manifest.get("meta", {}), dict):
        raise CheckpointError(f"{mpath}: 'meta' must be a table (JSON object), got "
                              f"{type(manifest['meta']).__name__} {_short(manifest['meta'])}")
    return manifest


def _declared_arrays(manifest: dict[str, Any], mpath: Path
                     ) -> dict[str, tuple[tuple[int, ...], np.dtype, bool]]:
    """``name -> (shape, dtype, finite)`` from the manifest's ``arrays``, every entry
    checked."""
    declared = manifest.get("arrays")
    if not isinstance(declared, dict):
        raise CheckpointError(f"{mpath}: 'arrays' must be a table of array name -> "
                              f"{{shape, dtype}}, got {type(declared).__name__} "
                              f"{_short(declared)}")
    out = {}
    for name, entry in declared.items():
        def refuse(what: str):
            raise CheckpointError(f"{mpath}: array {name!r}: {what}")

        if not isinstance(entry, dict):
            refuse(f"expected a table {{shape, dtype}}, got {_short(entry)}")
        shape = entry.get("shape")
        if not isinstance(shape, list) or not all(type(d) is int and d >= 0 for d in shape):
            refuse(f"'shape' must be a list of non-negative integers, got {_short(shape)}")
        dtype = entry.get("dtype")
        if not isinstance(dtype, str):
            refuse(f"'dtype' must be a numpy dtype name, got {_short(dtype)}")
        try:
            dt = np.dtype(dtype)
        except Exception:  # numpy raises TypeError, ValueError, SyntaxError...
            refuse(f"'dtype' {_short(dtype)} is not a numpy dtype")
        finite = entry.get("finite", False)
        if not isinstance(finite, bool):
            refuse(f"'finite' must be true or false, got {_short(finite)}")
        out[name] = (tuple(shape), dt, finite)
    return out


def _parse_npz(data: bytes, path: Path, declared) -> dict[str, np.ndarray]:
    """The arrays of an npz, each member's header checked against the manifest before its
    data is read (a forged header cannot make numpy allocate more than the file holds)."""
    from numpy.lib import format as npy

    def refuse(what: str):
        raise CheckpointError(f"{path}: not a plain-array npz file ({what})")

    arrays: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            for info in zf.infolist():
                if not info.filename.endswith(".npy"):
                    refuse(f"member {info.filename!r} is not a .npy array")
                name = info.filename[:-4]
                if name in arrays:
                    refuse(f"array {name!r} appears twice")
                want = declared.get(name)
                if want is None:
                    raise CheckpointError(f"{path}: array {name!r} is not declared in the "
                                          "manifest")
                with zf.open(info) as f:
                    version = npy.read_magic(f)
                    if version == (1, 0):
                        shape, _, dtype = npy.read_array_header_1_0(f)
                    elif version == (2, 0):
                        shape, _, dtype = npy.read_array_header_2_0(f)
                    else:
                        refuse(f"array {name!r}: npy format version {version}")
                if dtype.hasobject:
                    refuse(f"array {name!r} holds Python objects (dtype {dtype}), which "
                           "would need pickle")
                if dtype != want[1]:
                    raise CheckpointError(f"{path}: array {name!r} has dtype {dtype}, the "
                                          f"manifest declares {want[1]}")
                if tuple(shape) != want[0]:
                    raise CheckpointError(f"{path}: array {name!r} has shape {list(shape)}, "
                                          f"manifest says {list(want[0])}")
                nbytes = math.prod(shape) * dtype.itemsize
                bound = info.compress_size * (1 if info.compress_type == zipfile.ZIP_STORED
                                              else _DEFLATE_RATIO)
                if nbytes > info.file_size or info.compress_size > len(data) or \
                        info.file_size > bound:
                    refuse(f"array {name!r} of {nbytes} bytes in a member of "
                           f"{info.file_size}")
                with zf.open(info) as f:
                    arrays[name] = npy.read_array(f, allow_pickle=False)
    except CheckpointError:
        raise
    except Exception as exc:  # zipfile, zlib, numpy: whatever a damaged file raises
        refuse(f"{type(exc).__name__}: {exc}")
    return arrays


def _parse_safetensors(data: bytes, path: Path) -> dict[str, np.ndarray]:
    st = _safetensors()
    try:
        return dict(st.load(data))
    except Exception as exc:  # safetensors raises its own error types
        raise CheckpointError(f"{path}: not a readable safetensors file ({exc})") from None


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _is_safetensors(path: Path) -> bool:
    return path.suffix == ".safetensors"


def _safetensors():
    try:
        import safetensors.numpy
    except ImportError:
        raise CheckpointError("a .safetensors file needs the safetensors package "
                              "(pip install 'capframe[dqn]'); or use a .npz path") from None
    return safetensors.numpy


def _normal(v):
    return json.loads(json.dumps(v))
