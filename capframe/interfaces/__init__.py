"""The four plugin interfaces."""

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
