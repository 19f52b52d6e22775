"""Conformance checks that plugin authors run on their components (like gymnasium's
``check_env``): one kit per kind. A kit runs every check and returns the names of those
passed, or raises :class:`ConformanceError` (an ``AssertionError``) whose message lists
every check, ``ok`` or ``FAIL`` with what is wrong, and whose ``results`` hold them."""

from __future__ import annotations

from capframe.testing.evidence_kit import check_evidence_source
from capframe.testing.learner_kit import ChainTask, check_learner
from capframe.testing.model_kit import check_capability_model
from capframe.testing.report import CheckResult, ConformanceError, render
from capframe.testing.task_kit import check_task

__all__ = [
    "ChainTask",
    "CheckResult",
    "ConformanceError",
    "check_capability_model",
    "check_evidence_source",
    "check_learner",
    "check_task",
    "render",
]
