"""attrs validators for parameter records; each message names the field, the bad value and
what is valid."""

from __future__ import annotations


def unit_interval(instance, attribute, value):
    """A probability or rate in [0, 1]."""
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{attribute.name} must lie in [0, 1], got {value!r}")


def open_unit_interval(instance, attribute, value):
    """Strictly between 0 and 1."""
    if not 0.0 < value < 1.0:
        raise ValueError(f"{attribute.name} must lie strictly between 0 and 1, got {value!r}")


def positive(instance, attribute, value):
    """Greater than zero."""
    if not value > 0:
        raise ValueError(f"{attribute.name} must be > 0, got {value!r}")


def at_least_one(instance, attribute, value):
    """A count of one or more."""
    if value < 1:
        raise ValueError(f"{attribute.name} must be >= 1, got {value!r}")


def non_negative(instance, attribute, value):
    """Zero or more."""
    if value < 0:
        raise ValueError(f"{attribute.name} must be >= 0, got {value!r}")


def one_of(choices):
    """A validator accepting only the given values; the message lists them."""
    choices = tuple(choices)

    def check(instance, attribute, value):
        if value not in choices:
            raise ValueError(f"{attribute.name} must be one of {list(choices)}, got {value!r}")

    return check
