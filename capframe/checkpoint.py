"""Files that run no code when loaded: ``.npz`` (``allow_pickle=False``) or ``.safetensors``
(chosen by the file's suffix; safetensors needs the ``safetensors`` package, e.g. the ``dqn``
extra) plus a JSON manifest.

The manifest holds a SHA-256 of the array file and free metadata (task, spaces, capability
names, parameters). Loading checks the checksum before parsing, refuses object arrays, and
compares the metadata the caller expects against what was saved.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from capframe.errors import CheckpointError

FORMAT = "capframe-arrays/1"
_UMASK = os.umask(0)
os.umask(_UMASK)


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


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write through a temporary file in the same folder and rename: never a half file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the usual file mode
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_arrays(path: str | Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> Path:
    """Save ``arrays`` to ``path`` (``.npz``, or ``.safetensors`` by the suffix) and
    ``path + ".json"`` (manifest)."""
    import io

    path = Path(path)
    for k, v in arrays.items():
        if np.asarray(v).dtype == object:
            raise CheckpointError(f"array {k!r} has dtype object, which cannot be saved safely")
    if _is_safetensors(path):
        try:  # np.require keeps 0-d arrays 0-d (ascontiguousarray would make them 1-d)
            data = _safetensors().save({k: np.require(np.asarray(v), requirements="C")
                                        for k, v in arrays.items()})
        except Exception as exc:  # e.g. a dtype safetensors cannot store
            raise CheckpointError(f"{path}: cannot save as safetensors: "
                                  f"{type(exc).__name__}: {exc}") from exc
    else:
        buf = io.BytesIO()
        np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
        data = buf.getvalue()
    atomic_write_bytes(path, data)
    manifest = {
        "format": FORMAT,
        "file": path.name,
        "sha256": _sha256(path),
        "arrays": {k: {"shape": list(np.shape(v)), "dtype": str(np.asarray(v).dtype)}
                   for k, v in arrays.items()},
        "meta": meta,
    }
    atomic_write_bytes(manifest_path(path), json.dumps(manifest, indent=2, sort_keys=True).encode())
    return path


def load_arrays(
    path: str | Path, expected_meta: dict[str, Any] | None = None
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Load what :func:`save_arrays` wrote, refusing anything altered, truncated, pickled or
    made for something else. ``expected_meta`` keys must equal the saved ones."""
    path = Path(path)
    mpath = manifest_path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such file")
    if not mpath.is_file():
        raise CheckpointError(f"{path}: its manifest {mpath.name} is missing")
    try:
        manifest = json.loads(mpath.read_text())
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{mpath}: not a readable JSON manifest ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise CheckpointError(
            f"{mpath}: format {manifest.get('format') if isinstance(manifest, dict) else None!r}"
            f", expected {FORMAT!r}"
        )
    digest = _sha256(path)
    if digest != manifest.get("sha256"):
        raise CheckpointError(
            f"{path}: checksum mismatch (file {digest[:12]}..., manifest "
            f"{str(manifest.get('sha256'))[:12]}...): the file was altered or truncated"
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
        try:
            arrays = dict(_safetensors().load(path.read_bytes()))
        except Exception as exc:  # safetensors raises its own error types
            raise CheckpointError(f"{path}: not a readable safetensors file ({exc})") from None
    else:
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
            raise CheckpointError(f"{path}: not a plain-array npz file ({exc})") from None
    declared = manifest.get("arrays", {})
    for k, v in arrays.items():
        want = declared.get(k)
        if want is None or list(v.shape) != want.get("shape"):
            raise CheckpointError(
                f"{path}: array {k!r} has shape {list(v.shape)}, manifest says {want}"
            )
    return arrays, meta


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
