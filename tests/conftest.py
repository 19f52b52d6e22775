"""Shared test configuration: hypothesis profiles.

Pick a profile with the environment variable ``HYPOTHESIS_PROFILE`` (``ci``, the default, or
``dev`` for a longer search)::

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
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
