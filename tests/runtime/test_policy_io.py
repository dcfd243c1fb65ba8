import numpy as np
import pytest
import torch

from tvfdit.runtime.policy_io import PolicyInference
from tvfdit.runtime.spec import ObservationError

from .helpers import small_spec
from .torch_fakes import FakeTorchPolicy


def model_input(spec, seed=0):
    rng = np.random.default_rng(seed)
    images = {
        c: rng.integers(0, 256, (spec.n_frames, *spec.image_size, 3), dtype=np.uint8) for c in spec.cameras
    }
    return {"images": images, "prompt": "pick up the pipette"}


def test_adapter_builds_the_policy_observation_and_returns_a_numpy_chunk():
    spec = small_spec(n_frames=2)
    policy = FakeTorchPolicy(spec)
    policy.train()
    infer = PolicyInference(policy, seed=0)
    assert not policy.training  # deployed in eval mode
    obs = model_input(spec)
    obs["images"]["top"].flags.writeable = False  # as decoded from the wire
    out = infer(obs)
    assert isinstance(out, np.ndarray) and out.dtype == np.float32 and out.shape == (32, 14)
    seen = policy.seen[-1]
    assert seen["prompt"] == ["pick up the pipette"] and "state" not in seen
    assert seen["images"]["left_wrist"].shape == (1, 2, 3, 16, 16)  # (B, T, 3, H, W)
    np.testing.assert_array_equal(seen["images"]["top"][0].permute(0, 2, 3, 1).numpy(), obs["images"]["top"])
    # the same seed gives the same chunks; the next call draws new noise
    again = PolicyInference(policy, seed=0)
    np.testing.assert_array_equal(again(obs), out)
    assert not np.array_equal(again(obs), out)


def test_adapter_passes_state_and_checks_inputs_and_outputs():
    spec = small_spec(state_dim=14)
    policy = FakeTorchPolicy(spec)
    infer = PolicyInference(policy)
    with pytest.raises(ObservationError, match="state_dim > 0"):
        infer(model_input(spec))
    infer({**model_input(spec), "state": np.ones(14, np.float32)})
    assert policy.seen[-1]["state"].shape == (1, 14)
    policy.sample_actions = lambda obs, generator=None: torch.zeros(1, 31, 14)
    with pytest.raises(RuntimeError, match=r"returned \(1, 31, 14\), expected \(B, H, A\) = \(1, 32, 14\)"):
        infer({**model_input(spec), "state": np.ones(14, np.float32)})
