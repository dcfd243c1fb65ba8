"""Shared fixtures: small policies and observations."""

from __future__ import annotations

import pytest
import torch

from helpers import unit_stats
from tvfdit.config import PolicyConfig, get_preset


@pytest.fixture(scope="session")
def tiny_cfg() -> PolicyConfig:
    return get_preset("tiny")


@pytest.fixture()
def tiny_policy(tiny_cfg):
    from tvfdit.models import TVFDiTPolicy

    torch.manual_seed(0)
    policy = TVFDiTPolicy(tiny_cfg)
    policy.set_normalization(unit_stats(tiny_cfg.action_dim))
    return policy.eval()
