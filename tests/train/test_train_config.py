"""Training recipes and the learning-rate schedule."""

from __future__ import annotations

import math

import pytest

from tvfdit.config import ConfigError
from tvfdit.train.config import TrainConfig, get_train_preset, lr_at


def test_paper_recipe_is_the_papers():
    c = get_train_preset("paper")
    assert (c.batch_size, c.grad_accum, c.lr, c.weight_decay, c.grad_clip, c.ema_decay, c.steps) == (
        16, 8, 1e-4, 1e-8, 1.0, 0.999, 400_000,
    )  # fmt: skip
    assert c.updates == 50_000
    assert get_train_preset("dinov3-smollm2").lr == 1e-4  # baselines share the paper's recipe
    tiny = get_train_preset("tiny")  # and the CPU-sized baselines tiny's
    assert get_train_preset("smolvlm2-tiny") == get_train_preset("dinov3-smollm2-tiny") == tiny


def test_bad_values_are_named():
    with pytest.raises(ConfigError, match="multiple of grad_accum"):
        TrainConfig(steps=10, grad_accum=8)
    with pytest.raises(ConfigError, match="checkpoint_every"):
        TrainConfig(checkpoint_every=12, grad_accum=8)
    with pytest.raises(ConfigError, match="Did you mean 'cosine'"):
        TrainConfig(schedule="cosin")
    with pytest.raises(ConfigError, match="Did you mean 'tiny'"):
        get_train_preset("tinny")
    assert TrainConfig.from_dict(TrainConfig().to_dict()) == TrainConfig()


def test_warmup_then_cosine():
    c = TrainConfig(steps=110, grad_accum=1, lr=1.0, warmup=10, schedule="cosine", min_lr_ratio=0.1)
    assert [lr_at(u, c) for u in (0, 4, 9)] == pytest.approx([0.1, 0.5, 1.0])
    assert lr_at(10, c) == pytest.approx(1.0)
    assert lr_at(60, c) == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 0.5)))
    assert lr_at(110, c) == pytest.approx(0.1)
    assert lr_at(50, TrainConfig(lr=3e-4)) == 3e-4  # constant, no warm-up


def test_from_dict_is_the_configs_one_mechanism_and_names_a_typo():
    with pytest.raises(ConfigError, match=r"unknown field 'stpes' in TrainConfig\. Did you mean 'steps'\?"):
        TrainConfig.from_dict({"stpes": 3})


def test_every_config_raises_a_config_error_that_is_a_value_error():
    from tvfdit.eval.evaluate import EvalConfig
    from tvfdit.runtime.control_loop import ControlConfig
    from tvfdit.runtime.server import ServerConfig

    assert issubclass(ConfigError, ValueError)
    for bad in (
        lambda: EvalConfig(episodes=0),
        lambda: ControlConfig(rate_hz=0),
        lambda: ServerConfig(port=-1),
    ):
        with pytest.raises(ConfigError):
            bad()
