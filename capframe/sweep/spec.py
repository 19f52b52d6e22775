"""A sweep file: a base config, overrides in the dotted keys ``--set`` takes (a grid, or a
list of points), and the seeds. Every problem of a sweep file is listed with its path and
nothing starts (:class:`capframe.errors.ConfigError`, exit 2 from the command line)."""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import attrs

from capframe.config import MAX_CONFIG_BYTES
from capframe.errors import ConfigError

SWEEP_KEYS = ("base", "seeds", "set", "grid", "points")
MAX_POINTS = 10_000
"""Runs (points x seeds) a sweep may hold: a bigger product is almost surely a typo in a
grid, and each point is a run directory."""


@attrs.frozen
class Point:
    """One run of the sweep: ``name`` (its run directory under ``DIR/runs``), its index
    among the sweep's points, the seed and every override applied to the base config."""

    name: str
    index: int
    seed: int | None
    swept: dict[str, Any]
    overrides: dict[str, Any]


@attrs.frozen
class Sweep:
    source: str
    base: Path
    base_sha256: str
    keys: tuple[str, ...]
    """The swept keys, in the file's order (the columns of sweep.csv)."""
    points: tuple[Point, ...]

    def digest(self) -> str:
        """What ``--resume`` compares: the base config's bytes and every point."""
        blob = json.dumps({"base": self.base_sha256,
                           "points": [attrs.asdict(p) for p in self.points]},
                          sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()


def flatten(table: Mapping, prefix: str = "", problems: list[str] | None = None
            ) -> dict[str, Any]:
    """``{"agent": {"threshold": [..]}}`` and ``{"agent.threshold": [..]}`` alike ->
    ``{"agent.threshold": [..]}``; a key given both ways is a problem (into ``problems``;
    without it, the later one wins)."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        dotted = f"{prefix}{key}"
        inner = flatten(value, dotted + ".", problems) if isinstance(value, Mapping) else \
            {dotted: value}
        for k, v in inner.items():
            if k in out and problems is not None:
                problems.append(f"{k}: given twice (as a dotted key and in a table); keep one")
            out[k] = v
    return out


def _read(path: Path) -> dict:
    try:
        if not path.is_file():
            raise ConfigError("not a regular file; a sweep file is a TOML text file",
                              source=str(path))
        with open(path, "rb") as f:
            data = f.read(MAX_CONFIG_BYTES + 1)  # never more, whatever the file claims
        if len(data) > MAX_CONFIG_BYTES:
            raise ConfigError(f"the file is over {MAX_CONFIG_BYTES:,} bytes; a sweep file is "
                              "a few lines of TOML", source=str(path))
        return tomllib.loads(data.decode("utf-8-sig"))  # a byte-order mark is harmless
    except OSError as exc:
        raise ConfigError(f"cannot read the sweep file: {exc}", source=str(path)) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"not a text file (byte {exc.start} is not UTF-8)",
                          source=str(path)) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", source=str(path)) from None


def _seeds(data: dict, problems: list[str]) -> list[int | None]:
    if "seeds" not in data:
        return [None]  # the base config's seed
    seeds = data["seeds"]
    if not isinstance(seeds, list) or not seeds or not all(
            isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds):
        problems.append(f"seeds: expected a non-empty list of integers >= 0, e.g. "
                        f"seeds = [0, 1, 2]; got {seeds!r}")
        return [None]
    if len(set(seeds)) != len(seeds):
        problems.append(f"seeds: {seeds!r} repeats a seed; each seed is one run of a point")
    return list(seeds)


def _grid(data: dict, problems: list[str]) -> tuple[tuple[str, ...], list[dict[str, Any]]]:
    """The swept keys and one overrides dict per point."""
    has_grid, has_points = "grid" in data, "points" in data
    if has_grid and has_points:
        problems.append("a sweep file has one of [grid] (a table of lists: their product) "
                        "or [[points]] (a list of tables of overrides); it has both")
        return (), []
    if not has_grid and not has_points:
        return (), [{}]  # the base config alone, once per seed (replicates)
    if has_grid:
        grid = data["grid"]
        if not isinstance(grid, Mapping):
            problems.append(f"grid: expected a table of lists, e.g. [grid] "
                            f"\"agent.threshold\" = [0.3, 0.5]; got {type(grid).__name__}")
            return (), []
        grid = flatten(grid, problems=problems)
        if not grid:
            problems.append("grid: is empty; name at least one key with a list of values")
        for key, values in grid.items():
            if not isinstance(values, list):
                problems.append(f"grid.{key}: expected a list of values, e.g. [{values!r}]; "
                                f"got {type(values).__name__}")
            elif not values:
                problems.append(f"grid.{key}: an empty list sweeps nothing; give at least "
                                "one value")
            elif len({json.dumps(v, sort_keys=True, default=str) for v in values}) < len(values):
                problems.append(f"grid.{key}: {values!r} repeats a value; each value is one "
                                "point (more runs of a point: seeds = [...])")
        if problems:
            return tuple(grid), []
        n = math.prod(len(v) for v in grid.values())
        if n > MAX_POINTS:  # refused before the product is built
            problems.append(f"grid: {' x '.join(str(len(v)) for v in grid.values())} = "
                            f"{n:,} points; at most {MAX_POINTS:,} runs (a smaller grid, or "
                            "several sweeps)")
            return tuple(grid), []
        keys = tuple(grid)
        return keys, [dict(zip(keys, combo)) for combo in itertools.product(*grid.values())]
    points = data["points"]
    if not isinstance(points, list) or not points:
        problems.append("points: expected a non-empty array of tables, e.g. [[points]] "
                        "\"agent.threshold\" = 0.3")
        return (), []
    flat = []
    for i, p in enumerate(points):
        if not isinstance(p, Mapping) or not p:
            problems.append(f"points.{i}: expected a non-empty table of overrides")
            continue
        flat.append(flatten(p, problems=problems))
    keys = tuple(dict.fromkeys(k for p in flat for k in p))
    return keys, flat


def _label(value: Any) -> str:
    if isinstance(value, float) and math.isfinite(value):
        return repr(value)
    return json.dumps(value, sort_keys=True) if not isinstance(value, str) else value


def load_sweep(path: str | Path) -> Sweep:
    """Read and check a sweep file: every problem at once, or a :class:`Sweep`. The points'
    configs are not loaded here (:func:`capframe.sweep.plan.plan`)."""
    path = Path(path)
    data = _read(path)
    problems = [f"{k}: unknown key; valid keys: {', '.join(SWEEP_KEYS)}"
                for k in data if k not in SWEEP_KEYS]
    base = data.get("base")
    base_path = None
    if not isinstance(base, str) or not base:
        problems.append("base: expected the path of the base config (relative to the sweep "
                        "file), e.g. base = \"../configs/navigation-quick.toml\"")
    else:
        base_path = (path.parent / base).resolve()
        if not base_path.is_file():
            problems.append(f"base: {base!r} -> {base_path} is not a file")
        elif base_path == path.resolve():
            problems.append(f"base: {base!r} is this sweep file itself; name the config "
                            "(a capframe run config) the points start from")
    fixed = data.get("set", {})
    if not isinstance(fixed, Mapping):
        problems.append(f"set: expected a table of overrides applied to every point, e.g. "
                        f"[set] \"experiment.trials\" = 3; got {type(fixed).__name__}")
        fixed = {}
    fixed = flatten(fixed, problems=problems)
    seeds = _seeds(data, problems)
    keys, grid = _grid(data, problems)
    for key in [*keys, *fixed]:
        if key == "seed" or key.startswith("seed."):
            where = "[set]" if key in fixed else "a swept key"
            problems.append(f"{key}: the seed is set by seeds = [...], not as {where}")
    for key in keys:
        for other in fixed:
            if key == other or other.startswith(key + ".") or key.startswith(other + "."):
                problems.append(f"{key}: both swept and in [set] ({other}); keep one")
    n = len(grid) * len(seeds)
    if n > MAX_POINTS:
        problems.append(f"{len(grid)} points x {len(seeds)} seeds = {n:,} runs; at most "
                        f"{MAX_POINTS:,} (a smaller grid, or several sweeps)")
    if problems:
        raise ConfigError(problems, source=str(path))
    points = []
    for (i, swept), seed in itertools.product(enumerate(grid), seeds):
        overrides = _relative_to(path.parent, {**fixed, **swept})
        if seed is not None:
            overrides["seed"] = seed
        name = f"p{i:03d}" + (f"-s{seed}" if seed is not None else "")
        points.append(Point(name, i, seed, swept, overrides))
    return Sweep(str(path), base_path, hashlib.sha256(base_path.read_bytes()).hexdigest(),
                 keys, tuple(points))


PATH_KEYS = ("pretrain.bank",)
"""Override keys that name a file: a relative path is the sweep file's, as ``base`` is."""


def _relative_to(folder: Path, overrides: dict[str, Any]) -> dict[str, Any]:
    return {k: str((folder / v).resolve()) if k in PATH_KEYS and isinstance(v, str) and v
            and not Path(v).is_absolute() else v for k, v in overrides.items()}


def describe(point: Point) -> str:
    """``p002-s1 (agent.threshold=0.7)``: how messages name a point."""
    swept = ", ".join(f"{k}={_label(v)}" for k, v in point.swept.items())
    return f"{point.name} ({swept})" if swept else point.name
