"""Trainable parts and their composition: adapter, read-out, conditioners, DiT action expert, the policy."""

from tvfdit.models.action_expert import ActionExpert
from tvfdit.models.adapter import Adapter
from tvfdit.models.inputs import ObservationError
from tvfdit.models.policy import TVFDiTPolicy
from tvfdit.models.readout import Readout

__all__ = ["ActionExpert", "Adapter", "ObservationError", "Readout", "TVFDiTPolicy"]
