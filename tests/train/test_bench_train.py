import torch

from tvfdit.train.bench import measure


class _FakeTrainer:
    """Records the order of its steps; each 'step' returns a loss like the real trainer."""

    device = torch.device("cpu")

    def __init__(self, name: str, log: list[str]) -> None:
        self.name, self.log = name, log

    def _loader(self):
        while True:
            yield {"x": torch.zeros(1)}

    def _micro_step(self, batch):
        self.log.append(self.name)
        return torch.zeros(())


def test_modes_are_timed_in_alternating_blocks_after_their_warm_up():
    log: list[str] = []
    trainers = {"online": _FakeTrainer("online", log), "cached": _FakeTrainer("cached", log)}
    out = measure(trainers, warmup=2, steps=5, rounds=2)
    assert set(out) == {"online", "cached"} and all(v > 0 for v in out.values())
    warm, timed = log[:4], log[4:]
    assert warm == ["online", "online", "cached", "cached"]
    # 5 timed steps per mode in 2 rounds: 3 + 2
    assert timed == ["online"] * 3 + ["cached"] * 3 + ["online"] * 2 + ["cached"] * 2


def test_bench_applies_policy_overrides():
    import pytest

    from tvfdit.config import ConfigError
    from tvfdit.train.bench import bench

    out = bench("tiny", batch=2, warmup=1, steps=2, device="cpu",
                overrides=["chunk_size=8", "expert.action_patch=4"])  # fmt: skip
    assert out["overrides"] == ["chunk_size=8", "expert.action_patch=4"]
    assert out["cached_samples_per_s"] > 0 and out["online_samples_per_s"] > 0
    with pytest.raises(ConfigError, match=r"not a multiple of expert\.action_patch=4"):
        bench(
            "tiny",
            batch=2,
            warmup=1,
            steps=1,
            device="cpu",
            overrides=["chunk_size=30", "expert.action_patch=4"],
        )


def test_the_smolvlm2_baseline_is_timed_online_only():
    from tvfdit.train.bench import bench

    out = bench("smolvlm2-tiny", batch=2, warmup=1, steps=1, device="cpu")
    assert out["online_samples_per_s"] > 0
    assert out["cached_samples_per_s"] is None and out["speedup"] is None and out["cache_build_s"] is None
