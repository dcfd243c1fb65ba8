"""The hardware probes: which dtype a name means where, and a matmul measurement that fits its budget."""

import pytest
import torch

from tvfdit import hardware
from tvfdit.config import ConfigError
from tvfdit.hardware import cpu_has_bf16_matmul, resolve_dtype


def test_inference_auto_is_bf16_where_the_cpu_has_bf16_units(monkeypatch):
    monkeypatch.setattr(hardware, "cpu_has_bf16_matmul", lambda: False)
    assert resolve_dtype("auto", torch.device("cpu")) == torch.float32
    monkeypatch.setattr(hardware, "cpu_has_bf16_matmul", lambda: True)
    assert resolve_dtype("auto", torch.device("cpu")) == torch.bfloat16
    assert resolve_dtype("auto", torch.device("cuda")) == torch.bfloat16
    assert resolve_dtype("fp16", torch.device("cpu")) == torch.float16


def test_precision_defaults_to_bf16_on_cuda_and_fp32_on_cpu():
    """Training (the trainer's autocast; fp32 = none)."""
    assert resolve_dtype("auto", torch.device("cpu"), training=True) is torch.float32
    assert resolve_dtype("auto", torch.device("cuda"), training=True) is torch.bfloat16
    assert resolve_dtype("fp32", torch.device("cuda"), training=True) is torch.float32
    if cpu_has_bf16_matmul():
        assert resolve_dtype("bf16", torch.device("cpu"), training=True) is torch.bfloat16
    else:
        with pytest.raises(ConfigError, match="native bf16"):
            resolve_dtype("bf16", torch.device("cpu"), training=True)


def test_training_refuses_bf16_on_a_cpu_without_bf16_units(monkeypatch):
    monkeypatch.setattr(hardware, "cpu_has_bf16_matmul", lambda: True)
    assert resolve_dtype("auto", torch.device("cpu"), training=True) is torch.float32  # autocast off
    assert resolve_dtype("bf16", torch.device("cpu"), training=True) is torch.bfloat16
    monkeypatch.setattr(hardware, "cpu_has_bf16_matmul", lambda: False)
    with pytest.raises(ConfigError, match="use --precision fp32"):
        resolve_dtype("bf16", torch.device("cpu"), training=True)
    assert resolve_dtype("bf16", torch.device("cpu")) is torch.bfloat16  # inference: warns, elsewhere


def test_matmul_size_shrinks_to_fit_the_budget():
    rate, size = hardware.matmul_gflops("cpu", torch.float32, n=1024, reps=1, trials=1, budget_s=0.0)
    assert size == 256 and rate > 0  # nothing fits a zero budget: the smallest size
    rate, size = hardware.matmul_gflops("cpu", torch.float32, n=512, reps=1, trials=1, budget_s=60.0)
    assert size == 512 and rate > 0  # a generous budget keeps the size asked for


def test_cpu_name_is_a_name():
    name = hardware.cpu_name()
    assert isinstance(name, str) and name.strip() == name
