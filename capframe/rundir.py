"""The run directory: one writer at a time, nothing of the user's overwritten, parts that
verify themselves, and final results moved into place only once every part has verified.

Layout of ``DIR``::

    .capframe.lock            exclusive lock (fcntl) held for the whole run, holder's pid
    parts/config.sha256       the effective config's digest (what --resume compares)
    parts/bank.sha256         the policy bank's digest
    parts/trialTTTT_cCCCCC.{returns,estimates[,contributions]}.csv
    parts/trialTTTT_cCCCCC.part.json   written last: digest, seed, trial, combination, and
                              per file its row count and SHA-256
    returns.csv estimates.csv [contributions.csv] summary.json manifest.json *.png bank.npz

A part whose manifest is missing or does not match its files, the run or its own trial is
not trusted: ``--resume`` says why and runs that trial again.
"""

from __future__ import annotations

import csv
import errno
import hashlib
import io
import json
import math
import os
import re
import shutil
import stat
from pathlib import Path
from typing import NamedTuple

from capframe.checkpoint import atomic_write_bytes
from capframe.errors import ConfigError
from capframe.trace import Trace

LOCK_NAME = ".capframe.lock"
PART_FORMAT = "capframe-part/1"
RESULT_FILES = ("returns.csv", "estimates.csv", "contributions.csv", "summary.json",
                "manifest.json", "returns.png", "estimates.png", "convergence.png")
"""What a finished run writes at the top of its directory (besides ``parts/`` and a bank)."""

RETURNS_HEADER = ("agent", "trial", "combination", "episode", "return")
ESTIMATES_HEADER = ("agent", "trial", "combination", "step", "capability", "probability")
CONTRIBUTIONS_HEADER = ("agent", "trial", "combination", "step", "source", "capability",
                        "before", "alone", "after")
HEADERS = {"returns": RETURNS_HEADER, "estimates": ESTIMATES_HEADER,
           "contributions": CONTRIBUTIONS_HEADER}
DEFAULT_BANK = "bank.npz"
"""The bank a run pre-trains into its folder (unless ``--bank`` or ``pretrain.bank``)."""
MIN_FREE_BYTES = 16 << 20
"""Free space ``--out`` must have beyond a run's estimated output."""


def csv_bytes(header, rows) -> bytes:
    """Rows as CSV, floats by ``repr`` (round-trips exactly)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow([repr(x) if isinstance(x, float) else x for x in r])
    return buf.getvalue().encode()


class RunDir:
    """``--out`` of one run, locked while the run holds it (use as a context manager)."""

    def __init__(self, out: str | Path):
        self.out = Path(out)
        self.parts = self.out / "parts"
        self.config_state = self.parts / "config.sha256"
        self.bank_state = self.parts / "bank.sha256"
        self._lock_fd: int | None = None
        self._created_lock = False

    # -- opening --------------------------------------------------------------------------

    def __enter__(self) -> "RunDir":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> None:
        """Create ``DIR`` if needed, prove it writable, and take its lock; a run already
        holding it is named by pid."""
        import fcntl

        lock = self.out / LOCK_NAME
        try:
            if self.out.exists() and not self.out.is_dir():
                raise ConfigError(f"--out {self.out}: exists and is not a directory")
            self.out.mkdir(parents=True, exist_ok=True)
            self._created_lock = not os.path.lexists(lock)
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o666)
        except OSError as exc:
            if exc.errno == errno.ELOOP:  # never write through a link someone put there
                raise ConfigError(f"--out {self.out}: {LOCK_NAME} is a symbolic link; remove "
                                  "it or choose another --out") from None
            raise ConfigError(f"--out {self.out}: cannot write there ({os_reason(exc)}); "
                              "choose a writable folder") from None
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            raise ConfigError(f"--out {self.out}: {LOCK_NAME} is not a regular file; remove "
                              "it or choose another --out")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise ConfigError(f"--out {self.out}: another capframe run (pid {holder}) is "
                              "writing into it; wait for it to finish or choose another "
                              "--out") from None
        self._lock_fd = fd
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            probe = self.out / f".capframe-probe-{os.getpid()}"
            probe.write_bytes(b"capframe checks that --out is writable\n")
            probe.unlink()
        except OSError as exc:
            self.close()
            raise ConfigError(f"--out {self.out}: cannot write there ({os_reason(exc)}); "
                              "choose a writable folder") from None

    def close(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # releases the lock
            self._lock_fd = None

    # -- what the folder holds ------------------------------------------------------------

    def is_run(self) -> bool:
        """Whether a capframe run was started here (its config digest is on disk)."""
        return self.config_state.is_file()

    def foreign_files(self, keep=()) -> list[str]:
        """Names at the top of ``DIR`` that capframe did not write. Before a run started
        here (no ``parts/config.sha256``), everything is foreign but the lock and ``keep``
        (e.g. the bank the user passed)."""
        keep = {os.path.realpath(k) for k in keep}  # realpath: no error on a link loop
        own = {LOCK_NAME}
        if self.is_run():
            own |= set(RESULT_FILES) | {"parts"}
        if _is_own_bank(self.out / DEFAULT_BANK):  # pre-training finished, the run did not
            own |= {DEFAULT_BANK, DEFAULT_BANK + ".json"}
        found = []
        for entry in sorted(self.out.iterdir()):
            if entry.name in own or os.path.realpath(entry) in keep:
                continue
            if _is_own_temporary(entry):
                continue  # a temporary file of an interrupted write
            found.append(entry.name + ("/" if entry.is_dir() else ""))
        return found

    def check_start(self, *, resume: bool, force: bool, keep=()) -> None:
        """Refuse to start where a run or the user's files would be overwritten."""
        if resume:
            if not self.is_run():
                raise ConfigError(f"--resume: {self.out} holds no interrupted run "
                                  f"(no {self.config_state})")
            return
        if self.is_run() and self.parts.is_dir() and any(self.parts.iterdir()):
            raise ConfigError(f"{self.out} already holds a run; pass --resume to finish it or "
                              "choose another --out")
        foreign = self.foreign_files(keep)
        if foreign and not force:
            if self._created_lock:  # leave the user's folder as it was
                (self.out / LOCK_NAME).unlink(missing_ok=True)
            shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more"
                                              if len(foreign) > 5 else "")
            raise ConfigError(f"--out {self.out} holds files capframe did not write ({shown}); "
                              "choose an empty or new folder, or pass --force to write into "
                              "it (capframe's own file names would be replaced)")

    def check_space(self, estimated_bytes: int) -> None:
        free = shutil.disk_usage(self.out).free
        need = estimated_bytes + MIN_FREE_BYTES
        if free < need:
            raise ConfigError(f"--out {self.out}: {free / 2**20:.0f} MiB free, the run needs "
                              f"about {need / 2**20:.0f} MiB; free space or choose another "
                              "--out")

    def check_same_run(self, digest: str, bank_digest: str | None) -> None:
        """For ``--resume``: the folder was started with this effective config and bank."""
        if self.config_state.read_text().strip() != digest:
            raise ConfigError(f"--resume: {self.out} was started with a different config or "
                              "seed; use another --out or drop --resume")
        if bank_digest is not None and self.bank_state.is_file() and \
                self.bank_state.read_text().strip() != bank_digest:
            raise ConfigError(f"--resume: {self.out} was started with another policy bank; "
                              "pass the same --bank (or none) as the first run")

    def start(self, digest: str, bank_digest: str) -> None:
        """The folder becomes a run (only once config and bank are known good)."""
        self.parts.mkdir(parents=True, exist_ok=True)
        for folder in (self.out, self.parts):  # half-written files of a killed run
            for tmp in folder.glob(".*.tmp"):
                if _is_own_temporary(tmp):
                    tmp.unlink()
        atomic_write_bytes(self.config_state, digest.encode())
        atomic_write_bytes(self.bank_state, bank_digest.encode())

    # -- parts ----------------------------------------------------------------------------

    def part(self, trial: int, combo: int) -> Path:
        return self.parts / f"trial{trial:04d}_c{combo:05d}"

    def assemble(self, files: dict) -> None:
        """Move the final results into place together: every file (bytes, or an iterable
        of bytes written as it comes: :class:`MergedCsv`) is written in full under a
        temporary name first, then each is renamed over its final name."""
        staged = []
        try:
            for name, data in files.items():
                tmp = self.out / f".{name}.assemble.tmp"
                atomic_write_bytes(tmp, data)
                staged.append((tmp, self.out / name))
            for tmp, final in staged:
                os.replace(tmp, final)
        finally:
            for tmp, _ in staged:
                if tmp.exists():
                    tmp.unlink()


class MergedCsv:
    """The final CSV from the parts' own bytes (each part's rows grouped by agent, as
    :func:`write_part` writes them): header, then per agent in ``agents`` order each part's
    block of that agent, parts in the order given. The same bytes as formatting every row
    again, without formatting them twice. Iterating gives them one block at a time, which
    :meth:`RunDir.assemble` writes as they come: a run's CSV is never held whole (at k = 24
    the estimates are 1.75 GB); ``bytes(...)`` joins them."""

    def __init__(self, header, parts, agents):
        self.header, self.parts, self.agents = header, list(parts), list(agents)

    def _spans(self, path: Path) -> dict[str, tuple[int, int]]:
        """Where each agent's block of one part starts and ends."""
        text = path.read_bytes()
        starts = sorted((i + 1, a) for a in self.agents
                        if (i := text.find(b"\n" + a.encode() + b",")) >= 0)
        ends = [s for s, _ in starts[1:]] + [len(text)]
        return {agent: (start, end) for (start, agent), end in zip(starts, ends)}

    def __iter__(self):
        spans = [self._spans(p) for p in self.parts]  # one part in memory at a time
        yield csv_bytes(self.header, [])
        for agent in self.agents:
            for path, where in zip(self.parts, spans):
                if agent in where:
                    start, end = where[agent]
                    with open(path, "rb") as f:
                        f.seek(start)
                        yield f.read(end - start)

    def __bytes__(self) -> bytes:
        return b"".join(self)


class CsvRows(NamedTuple):
    """Rows already formatted: a whole CSV file (header included) and its row count."""

    data: bytes
    rows: int


def _fields(*fields) -> str:
    """``fields`` as the csv writer writes them (quoted where needed), comma-joined."""
    buf = io.StringIO()
    csv.writer(buf, lineterminator="").writerow(fields)
    return buf.getvalue()


def job_tables(results, trial: int, cname: str, names) -> dict[str, CsvRows]:
    """One trial's ``returns`` and ``estimates`` (``results``: agent -> (returns,
    estimates)) formatted as :func:`csv_bytes` formats their rows, byte for byte: the
    fields that repeat (agent, trial, combination, capability) once, the numbers by
    ``repr`` per row (several times faster than a csv writer over row tuples)."""
    ret, est, n_ret, n_est = [], [], 0, 0
    quoted = [_fields(n) for n in names]
    for agent, (returns, estimates) in results.items():
        pre = _fields(agent, trial, cname)
        ret.append("".join([f"{pre},{ep},{g!r}\n" for ep, g in enumerate(returns)]))
        n_ret += len(returns)
        pairs = zip(estimates.steps.tolist(), estimates.marginals.tolist()) \
            if isinstance(estimates, Trace) else estimates
        est.append("".join([f"{pre},{step},{q},{m!r}\n" for step, marg in pairs
                            for q, m in zip(quoted, marg)]))
        n_est += len(estimates) * len(names)
    return {"returns": CsvRows(csv_bytes(RETURNS_HEADER, []) + "".join(ret).encode(), n_ret),
            "estimates": CsvRows(csv_bytes(ESTIMATES_HEADER, []) + "".join(est).encode(),
                                 n_est)}


def write_part(base: Path, ident: dict, tables: dict) -> None:
    """Write one finished trial's CSVs, then its manifest (which marks it complete):
    ``ident`` (config digest, seed, trial, combination) and per file its rows and SHA-256.
    A table is a list of row tuples or :class:`CsvRows` already formatted."""
    files = {}
    for kind, rows in tables.items():
        if isinstance(rows, CsvRows):
            data, n = rows
        else:
            data, n = csv_bytes(HEADERS[kind], rows), len(rows)
        atomic_write_bytes(base.with_suffix(f".{kind}.csv"), data)
        files[kind] = {"rows": n, "sha256": hashlib.sha256(data).hexdigest()}
    manifest = {"format": PART_FORMAT, **ident, "files": files}
    atomic_write_bytes(base.with_suffix(".part.json"),
                       json.dumps(manifest, sort_keys=True).encode())


def read_part(base: Path, ident: dict, expect: "PartExpectation") -> dict | None:
    """A verified part's tables (``kind -> rows`` of strings), or None with the reason in
    ``expect.reason``."""
    try:
        return _verified_part(base, ident, expect)
    except _Reject as why:
        expect.reason = str(why)
        return None


class PartExpectation:
    """What one trial's part must hold: its agents, episodes per agent, the capability
    names, the combination's name and which tables."""

    def __init__(self, agents, episodes: int, capabilities, combination: str, kinds):
        self.agents = tuple(agents)
        self.episodes = episodes
        self.capabilities = set(capabilities)
        self.combination = combination
        self.kinds = tuple(kinds)
        self.reason = ""


class _Reject(Exception):
    pass


def _verified_part(base: Path, ident: dict, expect: PartExpectation) -> dict:
    mpath = base.with_suffix(".part.json")
    if not mpath.is_file():
        raise _Reject("its manifest is missing (an unfinished or older part)")
    try:
        manifest = json.loads(mpath.read_bytes())
    except (OSError, ValueError) as exc:
        raise _Reject(f"its manifest is unreadable ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != PART_FORMAT:
        raise _Reject("its manifest is not a capframe part manifest")
    order = ("seed", "trial", "combination")  # the plainest reason first
    for key, want in sorted(ident.items(), key=lambda kv: (kv[0] not in order, kv[0])):
        if manifest.get(key) != want:
            raise _Reject(f"its manifest says {key} = {manifest.get(key)!r}, this run "
                          f"{want!r}")
    files = manifest.get("files")
    if not isinstance(files, dict) or set(files) != set(expect.kinds):
        raise _Reject(f"its manifest lists files {sorted(files) if isinstance(files, dict) else files!r}, "
                      f"expected {sorted(expect.kinds)}")
    tables = {}
    for kind in expect.kinds:
        path = base.with_suffix(f".{kind}.csv")
        try:
            data = path.read_bytes() if path.is_file() else None
        except OSError as exc:
            raise _Reject(f"{path.name} is unreadable ({exc})") from None
        if data is None:
            raise _Reject(f"{path.name} is missing")
        entry = files[kind]
        if not isinstance(entry, dict) or hashlib.sha256(data).hexdigest() != entry.get("sha256"):
            raise _Reject(f"{path.name} does not match its checksum (altered or truncated)")
        try:
            rows = list(csv.reader(io.StringIO(data.decode())))
        except (UnicodeDecodeError, csv.Error) as exc:
            raise _Reject(f"{path.name} is not CSV ({exc})") from None
        if not rows or tuple(rows[0]) != HEADERS[kind] or len(rows) - 1 != entry.get("rows"):
            raise _Reject(f"{path.name}: header or row count differs from its manifest")
        tables[kind] = rows[1:]
    _check_rows(tables, ident, expect)
    return tables


def _check_rows(tables: dict, ident: dict, expect: PartExpectation) -> None:
    """The rows belong to this trial and hold what a trial writes (finite returns, one per
    episode and agent; probabilities in [0, 1] of known capabilities)."""
    trial, cname = str(ident["trial"]), expect.combination
    per_agent: dict[str, int] = {}
    for row in tables["returns"]:
        if len(row) != 5 or row[1] != trial or row[2] != cname or row[0] not in expect.agents:
            raise _Reject(f"returns row {row!r} is not of agent/trial {trial}/{cname}")
        if not math.isfinite(_float(row[4])) or row[3] != str(per_agent.get(row[0], 0)):
            raise _Reject(f"returns row {row!r}: episode out of order or return not finite")
        per_agent[row[0]] = per_agent.get(row[0], 0) + 1
    if per_agent != {a: expect.episodes for a in expect.agents}:
        raise _Reject(f"returns hold {per_agent} episodes per agent, expected "
                      f"{expect.episodes} for each of {list(expect.agents)}")
    for row in tables["estimates"]:
        if len(row) != 6 or row[1] != trial or row[2] != cname or row[0] not in expect.agents \
                or row[4] not in expect.capabilities or not 0.0 <= _float(row[5]) <= 1.0:
            raise _Reject(f"estimates row {row!r} is not a probability of this trial")
        _int(row[3])
    for row in tables.get("contributions", ()):
        if len(row) != 9 or row[1] != trial or row[2] != cname or row[0] not in expect.agents:
            raise _Reject(f"contributions row {row!r} is not of this trial")


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise _Reject(f"{text!r} is not a number") from None


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise _Reject(f"{text!r} is not an integer") from None


_TEMPORARY = re.compile(r"^\..+\.([0-9a-f]{12}|assemble)\.tmp$")
"""The names of capframe's temporary files (checkpoint.atomic_write_bytes, assemble)."""


def _is_own_temporary(path: Path) -> bool:
    return bool(_TEMPORARY.match(path.name)) and path.is_file() and not path.is_symlink()


def _is_own_bank(path: Path) -> bool:
    """A bank with a capframe manifest (what a run killed after pre-training leaves)."""
    from capframe.checkpoint import FORMAT, manifest_path

    try:
        manifest = json.loads(manifest_path(path).read_bytes())
    except (OSError, ValueError):
        return False
    return isinstance(manifest, dict) and manifest.get("format") == FORMAT and path.is_file()


def os_reason(exc: OSError) -> str:
    """A short, plain reason for an OS error (for a one-line message)."""
    if exc.errno == errno.ENAMETOOLONG:
        return "the path is too long"
    if exc.errno in (errno.ENOTDIR, errno.EEXIST):
        return "a parent of it is a file"
    if exc.errno == errno.ENOSPC:
        return "the disk is full"
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return "permission denied"
    return exc.strerror or str(exc)


def check_writable(path: str | Path) -> None:
    """Refuse, before any work, a file path that cannot be written (a parent that is a
    file, no permission, a name too long, a full disk)."""
    path = Path(path)
    probe = path.with_name(f".{path.name}.capframe-probe-{os.getpid()}")
    try:
        if path.exists() and not path.is_file():
            raise ConfigError(f"{path}: exists and is not a regular file")
        path.parent.mkdir(parents=True, exist_ok=True)
        probe.write_bytes(b"capframe checks that this folder is writable\n")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot write there ({os_reason(exc)}); choose a "
                          "writable path") from None
