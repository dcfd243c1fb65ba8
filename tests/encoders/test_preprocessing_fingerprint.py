"""Changing how images or prompts are prepared changes the feature cache's fingerprint."""

from __future__ import annotations

import dataclasses

import pytest

from tvfdit.config import get_preset
from tvfdit.data.feature_cache import encoder_fingerprint, fingerprint_key
from tvfdit.encoders import ByteTokenizer
from tvfdit.models import TVFDiTPolicy


@pytest.fixture(scope="module")
def policy():
    return TVFDiTPolicy(get_preset("tiny")).eval()


def _key(policy) -> str:
    return fingerprint_key(encoder_fingerprint(policy.encoders, policy.config, "fp32"))


def test_text_function_is_in_the_fingerprint(policy):
    text = policy.encoders.siglip2_text
    before, tok = _key(policy), text.tokenizer
    assert encoder_fingerprint(policy.encoders, policy.config, "fp32")["preprocessing"]["text"]["lowercase"]
    try:
        text.tokenizer = ByteTokenizer(tok.max_length, lowercase=False)  # the pre-parity text function
        assert _key(policy) != before
    finally:
        text.tokenizer = tok
    assert _key(policy) == before


def test_image_transform_is_in_the_fingerprint(policy):
    tower = policy.encoders.dinov3
    before, transform = _key(policy), tower.transform
    try:
        tower.transform = dataclasses.replace(transform, filter="bilinear", fit="squash")
        assert _key(policy) != before
    finally:
        tower.transform = transform
