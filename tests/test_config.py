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


@pytest.mark.parametrize(
    "name", ["paper", "tiny", "smolvlm2", "dinov3-smollm2", "smolvlm2-tiny", "dinov3-smollm2-tiny"]
)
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


def test_policy_overrides_set_nested_fields_by_type():
    cfg = get_preset("tiny").with_overrides(
        ["readout.tokens=2", "chunk_size=100", 'cameras=["top"]', "norm_margin=0", "flow.num_steps=5"]
    )
    assert cfg.readout.tokens == 2 and cfg.chunk_size == 100 and cfg.cameras == ("top",)
    assert cfg.readout.rank == 32  # an absent optional group gets its defaults when a field is set
    assert cfg.norm_margin == 0.0 and isinstance(cfg.norm_margin, float) and cfg.flow.num_steps == 5
    assert cfg.adapter.width == get_preset("tiny").adapter.width  # the rest is the preset's
    assert cfg.with_overrides(["readout=null"]).readout is None  # and is removed by null


@pytest.mark.parametrize(
    ("item", "message"),
    [
        (
            "adapter.patch_positon=true",
            "PolicyConfig.adapter has no field 'patch_positon'. Did you mean 'patch_position'",
        ),
        ("chunk_size=abc", r"the field takes type int \(now 32\), got str"),
        ("adapter.patch_position=1", "the field takes type bool"),
        ("chunk_size", "write KEY=VALUE"),
        ("adapter.adapter=1", "PolicyConfig.adapter has no field 'adapter'"),  # a leaf named like its group
        ("adapter=3", "a group of fields; set one of them: adapter.width="),
        ("readout.tokens=-2", "ReadoutConfig.tokens=-2 must be >= 1"),  # the config's own checks run
        ("adapter=null", "a group of fields"),  # a group that is not optional cannot be removed
    ],
)
def test_policy_overrides_name_the_problem(item, message):
    with pytest.raises(ConfigError, match=message):
        get_preset("tiny").with_overrides([item])


def test_default_weights_are_random_only_for_the_shrunk_presets():
    from tvfdit.config import default_weights

    assert default_weights("tiny") == default_weights("tiny-demo") == "random"
    assert default_weights("smolvlm2-tiny") == default_weights("dinov3-smollm2-tiny") == "random"
    assert {default_weights(p) for p in ("paper", "smolvlm2", "dinov3-smollm2")} == {"pretrained"}
