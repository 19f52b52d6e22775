"""Shared test configuration: hypothesis profiles.

Pick a profile with the environment variable ``HYPOTHESIS_PROFILE`` (``ci``, the default, or
``dev`` for a longer search, ``fuzz`` for thousands of fuzzed inputs per test)::

    HYPOTHESIS_PROFILE=dev python -m pytest tests -q
"""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci", max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile(
    "dev", max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile(
    "fuzz", max_examples=2000, deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
