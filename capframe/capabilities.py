"""The capability space: names, the ``2**k`` combinations and each action's requirements.

Combination ``i`` has bit ``j`` set when capability ``j`` is present, so with capabilities
``("fast", "open")`` the combinations are ``0 = none``, ``1 = fast``, ``2 = open``,
``3 = fast+open``. A combination is written as its present capabilities joined by ``+``,
or ``none``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import attrs
import numpy as np

from capframe.diagnostics import comma_hint
from capframe.errors import ConfigError

#: Largest number of capabilities the exact joint model accepts (2**16 floats per belief);
#: beyond it the factored model (``capability_model = "factored"``).
MAX_EXACT_CAPABILITIES = 16

#: Largest number of capabilities a space holds (a combination index is a 64-bit integer).
MAX_CAPABILITIES = 62

#: Largest ``k`` whose ``2**k`` combinations may be listed (:attr:`CapabilitySpace.bits`,
#: names, a dense prior): ``2**20`` rows.
MAX_LISTED_CAPABILITIES = 20


def _names(value) -> tuple:
    hint = comma_hint(value)
    if hint:
        raise ValueError(f"capability names: {hint}")
    return tuple(value)


def _check_names(instance, attribute, value):
    if not value:
        raise ValueError("a capability space needs at least one capability name")
    if len(value) > MAX_CAPABILITIES:
        raise ValueError(
            f"{len(value)} capabilities; a capability space holds at most {MAX_CAPABILITIES} "
            "(a combination is a 64-bit integer)"
        )
    for name in value:
        if not isinstance(name, str) or not name or "+" in name or name == "none":
            raise ValueError(
                f"invalid capability name {name!r}: names are non-empty strings without '+' "
                "and not 'none'"
            )
    if len(set(value)) != len(value):
        raise ValueError(f"duplicate capability names in {value!r}")


@attrs.frozen
class CapabilitySpace:
    """``k`` named binary capabilities and the actions that require them."""

    names: tuple[str, ...] = attrs.field(converter=_names, validator=_check_names)
    """Capability names, in bit order."""

    @property
    def k(self) -> int:
        """Number of capabilities."""
        return len(self.names)

    @property
    def n_combinations(self) -> int:
        """``2**k``."""
        return 1 << len(self.names)

    @property
    def bits(self) -> np.ndarray:
        """``(2**k, k)`` array of 0/1: ``bits[i, j] = 1`` when combination ``i`` has capability ``j``."""
        self._listable("bits")
        idx = np.arange(self.n_combinations)[:, None]
        return ((idx >> np.arange(self.k)[None, :]) & 1).astype(np.float64)

    def combination_name(self, index: int) -> str:
        """``"fast+open"`` for index 3 with names ``(fast, open)``; ``"none"`` for 0."""
        self._check_index(index)
        present = [n for j, n in enumerate(self.names) if index >> j & 1]
        return "+".join(present) if present else "none"

    @property
    def combination_names(self) -> tuple[str, ...]:
        """Names of all combinations, by index."""
        self._listable("combination_names")
        return tuple(self.combination_name(i) for i in range(self.n_combinations))

    def combination_index(self, spec: str | int | Iterable[str] | Sequence[bool]) -> int:
        """Index of a combination given as a name (``"fast+open"``/``"none"``), index,
        iterable of capability names, or one bool per capability."""
        if isinstance(spec, (bool, np.bool_)):
            raise ConfigError(f"a capability combination cannot be the bool {spec!r}")
        if isinstance(spec, (int, np.integer)):
            self._check_index(int(spec))
            return int(spec)
        if isinstance(spec, str):
            names = [] if spec == "none" else spec.split("+")
        else:
            items = list(spec)
            if items and all(isinstance(x, (bool, np.bool_)) for x in items):
                if len(items) != self.k:
                    raise ConfigError(
                        f"{len(items)} flags given for {self.k} capabilities {list(self.names)}"
                    )
                return sum(1 << j for j, x in enumerate(items) if x)
            names = items
        index = 0
        for n in names:
            if n not in self.names:
                raise ConfigError(
                    f"unknown capability {n!r} in combination {spec!r}; "
                    f"capabilities are {list(self.names)} (write 'none' for no capability)"
                )
            index |= 1 << self.names.index(n)
        return index

    def has(self, index: int, name: str) -> bool:
        """Whether combination ``index`` includes capability ``name``."""
        try:
            return bool(index >> self.names.index(name) & 1)
        except ValueError:
            raise ConfigError(f"unknown capability {name!r}; capabilities are "
                              f"{list(self.names)}") from None

    def requirement_matrix(self, requirements: Sequence[Iterable[str]]) -> np.ndarray:
        """``(n_actions, k)`` bool matrix from each action's required capability names ``C(a)``."""
        out = np.zeros((len(requirements), self.k), dtype=bool)
        for a, req in enumerate(requirements):
            hint = comma_hint(req)
            if hint:
                raise ConfigError(f"the requirements of action {a}: {hint}")
            for n in req:
                if n not in self.names:
                    raise ConfigError(
                        f"action {a} requires unknown capability {n!r}; known: {list(self.names)}"
                    )
                out[a, self.names.index(n)] = True
        return out

    def independent_log_prior(self, p_present: float | Sequence[float]) -> np.ndarray:
        """Log prior over combinations with each capability present independently with
        probability ``p_present`` (one value, or one per capability)."""
        p = np.broadcast_to(np.asarray(p_present, dtype=np.float64), (self.k,))
        if np.any(~np.isfinite(p)) or np.any(p <= 0) or np.any(p >= 1):
            raise ConfigError(
                f"prior probabilities must lie strictly between 0 and 1, got {p.tolist()}"
            )
        b = self.bits
        return b @ np.log(p) + (1 - b) @ np.log1p(-p)

    def _listable(self, what: str) -> None:
        if self.k > MAX_LISTED_CAPABILITIES:
            raise ConfigError(f"{what}: k = {self.k} capabilities give 2**{self.k} "
                              f"combinations, too many to list (at most k = "
                              f"{MAX_LISTED_CAPABILITIES}); use per-capability marginals")

    def _check_index(self, index: int) -> None:
        if not 0 <= index < self.n_combinations:
            raise ConfigError(
                f"combination index {index} out of range 0..{self.n_combinations - 1}"
            )


def enabled_from_marginals(
    marginals: Sequence[float], requirements: np.ndarray, threshold: float
) -> np.ndarray:
    """Paper §III: action ``a`` is enabled when every ``c in C(a)`` has ``P(c=1) >= d``.

    ``requirements`` is the ``(n_actions, k)`` bool matrix from
    :meth:`CapabilitySpace.requirement_matrix`. Returns a bool vector over actions.
    """
    missing = np.asarray(marginals, dtype=np.float64) < threshold
    return ~(requirements & missing).any(axis=1)
