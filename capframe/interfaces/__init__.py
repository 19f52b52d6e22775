"""The four plugin interfaces."""

from capframe.diagnostics import shadowing_problem as _shadowing_problem

if _shadowing_problem():  # a plugin's first capframe import: say why capframe.hookimpl is missing
    raise ImportError(_shadowing_problem())

from capframe.interfaces.capability_model import CapabilityModel
from capframe.interfaces.evidence import EvidenceBatch, EvidenceContext, EvidenceSource
from capframe.interfaces.learner import Learner
from capframe.interfaces.task import Task

__all__ = [
    "CapabilityModel",
    "EvidenceBatch",
    "EvidenceContext",
    "EvidenceSource",
    "Learner",
    "Task",
]
