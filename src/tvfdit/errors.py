"""Errors of a user's input that more than one floor raises; the bottom floor (no torch, no numpy)."""

from __future__ import annotations


class ObservationError(ValueError):
    """An observation does not match the policy; the message names the field and the fix.

    Raised by the runtime's numpy checks (:mod:`tvfdit.runtime.spec`) and by the model's own input
    checks (:mod:`tvfdit.models.inputs`): one class, so a caller such as the policy server tells the
    sender's mistakes (``bad_request``) from the model's failures by it.
    """
