"""Trainable parts and their composition: adapter, DiT action expert, the policy."""

from tvfdit.models.action_expert import ActionExpert
from tvfdit.models.adapter import Adapter
from tvfdit.models.inputs import ObservationError
from tvfdit.models.policy import TVFDiTPolicy

__all__ = ["ActionExpert", "Adapter", "ObservationError", "TVFDiTPolicy"]
