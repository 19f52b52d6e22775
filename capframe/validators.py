"""Field validators for parameter records: ``attrs.validators`` (``ge``, ``gt``, ``le``,
``lt``, ``in_``, ``and_``) with the one thing they lack, a message that names the field, the
valid values and the bad value (``k must lie in [0, 1], got -1``), which a config error
prefixes with the key's path."""

from __future__ import annotations

from attrs import validators as v


def described(validator, valid: str):
    """``validator`` (any attrs validator) raising ``ValueError("NAME must VALID, got
    VALUE")`` instead of its own message."""

    def check(instance, attribute, value):
        try:
            validator(instance, attribute, value)
        except (TypeError, ValueError):
            raise ValueError(f"{attribute.name} must {valid}, got {value!r}") from None

    check.__doc__ = f"Must {valid}."
    return check


unit_interval = described(v.and_(v.ge(0.0), v.le(1.0)), "lie in [0, 1]")
"""A probability or rate in [0, 1]."""
open_unit_interval = described(v.and_(v.gt(0.0), v.lt(1.0)), "lie strictly between 0 and 1")
"""Strictly between 0 and 1."""
positive = described(v.gt(0), "be > 0")
"""Greater than zero."""
at_least_one = described(v.ge(1), "be >= 1")
"""A count of one or more."""
non_negative = described(v.ge(0), "be >= 0")
"""Zero or more."""


def one_of(choices):
    """A validator accepting only the given values; the message lists them."""
    choices = tuple(choices)
    return described(v.in_(choices), f"be one of {list(choices)}")
