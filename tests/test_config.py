import pytest

from tvfdit.config import (
    ActionExpertConfig,
    AdapterConfig,
    ConfigError,
    EncoderConfig,
    PolicyConfig,
    Siglip2Config,
    get_preset,
)


@pytest.mark.parametrize("name", ["paper", "tiny", "smolvlm2", "dinov3-smollm2"])
def test_presets_round_trip_through_dict(name):
    cfg = get_preset(name)
    assert PolicyConfig.from_dict(cfg.to_dict()) == cfg


def test_paper_preset_is_the_paper():
    cfg = get_preset("paper")
    assert cfg.chunk_size == 32 and cfg.n_frames == 3 and cfg.action_dim == 14
    assert cfg.expert.cross_blocks == (0, 2, 4, 6)
    assert (cfg.adapter.width, cfg.adapter.heads, cfg.adapter.ffn, cfg.adapter.layers) == (512, 8, 2048, 8)
    assert cfg.encoder.siglip2.text_length == 64 and cfg.flow.num_steps == 10


def test_unknown_preset_suggests():
    with pytest.raises(ConfigError, match="Did you mean 'paper'"):
        get_preset("papr")


def test_bad_values_are_named():
    with pytest.raises(ConfigError, match="activation='relu'"):
        AdapterConfig(activation="relu")
    with pytest.raises(ConfigError, match="divisible"):
        ActionExpertConfig(width=100, heads=8)
    with pytest.raises(ConfigError, match="exactly one text tower"):
        EncoderConfig(siglip2=Siglip2Config(use_text=False))
    with pytest.raises(ConfigError, match="patch grid"):
        EncoderConfig(siglip2=Siglip2Config(image_size=112))
    with pytest.raises(ConfigError, match="weights='pretrianed'"):
        EncoderConfig(weights="pretrianed")


def test_unknown_field_in_saved_config():
    data = get_preset("tiny").to_dict()
    data["chunk_sise"] = 16
    with pytest.raises(ConfigError, match="Did you mean 'chunk_size'"):
        PolicyConfig.from_dict(data)
