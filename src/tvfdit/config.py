"""Configs and presets.

One frozen dataclass per component; each module is built from its own config. ``__post_init__``
rejects bad values and names them. Presets are plain Python objects (:data:`PRESETS`).

Glossary of shape letters used across the package: B batch, T frames, C cameras, P patches per
image, L text tokens, N condition tokens, H chunk length, A action dim, D width.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

Weights = Literal["random", "pretrained"]
Activation = Literal["leaky_gelu", "gelu", "silu"]

_ACTIVATIONS = ("leaky_gelu", "gelu", "silu")
TOWERS = ("dinov3", "siglip2", "smollm2", "smolvlm2")  # the encoder towers, by EncoderConfig field
_WEIGHTS = ("random", "pretrained")


class ConfigError(ValueError):
    """A config value is invalid; the message names the field and the fix."""


def check(cond: bool, msg: str) -> None:
    if not cond:
        raise ConfigError(msg)


def did_you_mean(word: str, choices: Sequence[str]) -> str:
    """`` Did you mean 'x'?`` for the nearest of ``choices`` to ``word``, or '' if none is near."""
    hint = difflib.get_close_matches(word, list(choices), n=1)
    return f" Did you mean {hint[0]!r}?" if hint else ""


def check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(
            f"{name}={value!r} is not one of {list(choices)}.{did_you_mean(str(value), choices)}"
        )


def _check_heads(name: str, width: int, heads: int) -> None:
    check(width > 0 and heads > 0, f"{name}: width and heads must be positive, got {width}, {heads}")
    check(width % heads == 0, f"{name}: width {width} is not divisible by {heads} heads")


# --------------------------------------------------------------------------------------------
# Encoders (frozen)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DinoV3Config:
    """DINOv3 ViT through timm. ``model_kwargs`` override the timm architecture (``tiny`` preset)."""

    model_name: str = "vit_small_patch16_dinov3"
    hub_id: str = "timm/vit_small_patch16_dinov3.lvd1689m"
    image_size: int = 224
    model_kwargs: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        check(
            self.image_size % 16 == 0, f"DinoV3Config.image_size={self.image_size} must be a multiple of 16"
        )


@dataclass(frozen=True)
class Siglip2Config:
    """SigLIP2 through transformers ``SiglipModel``.

    The architecture fields describe ``google/siglip2-base-patch16-224`` and are used to build the
    model for ``weights="random"``; pretrained weights bring their own config. ``use_vision`` /
    ``use_text`` select which towers the policy keeps.
    """

    hub_id: str = "google/siglip2-base-patch16-224"
    use_vision: bool = True
    use_text: bool = True
    image_size: int = 224
    patch_size: int = 16
    vision_width: int = 768
    vision_layers: int = 12
    vision_heads: int = 12
    vision_ffn: int = 3072
    text_width: int = 768
    text_layers: int = 12
    text_heads: int = 12
    text_ffn: int = 3072
    vocab_size: int = 256000
    text_length: int = 64

    def __post_init__(self) -> None:
        check(self.use_vision or self.use_text, "Siglip2Config: use_vision and use_text are both False")
        check(
            self.image_size % self.patch_size == 0,
            f"Siglip2Config.image_size={self.image_size} must be a multiple of patch_size={self.patch_size}",
        )
        _check_heads("Siglip2Config vision", self.vision_width, self.vision_heads)
        _check_heads("Siglip2Config text", self.text_width, self.text_heads)
        check(
            self.vocab_size >= 512, "Siglip2Config.vocab_size must be >= 512 (byte tokenizer needs 259 ids)"
        )


@dataclass(frozen=True)
class SmolLM2Config:
    """SmolLM2 (``LlamaForCausalLM``) hidden states as the text tower (baseline ii)."""

    hub_id: str = "HuggingFaceTB/SmolLM2-135M"
    width: int = 576
    layers: int = 30
    heads: int = 9
    kv_heads: int = 3
    ffn: int = 1536
    vocab_size: int = 49152
    text_length: int = 64

    def __post_init__(self) -> None:
        _check_heads("SmolLM2Config", self.width, self.heads)
        check(self.heads % self.kv_heads == 0, "SmolLM2Config: heads must be a multiple of kv_heads")
        check(self.vocab_size >= 512, "SmolLM2Config.vocab_size must be >= 512")


@dataclass(frozen=True)
class SmolVLM2Config:
    """SmolVLM2 (``SmolVLMForConditionalGeneration``) as the whole VL encoder (baseline i)."""

    hub_id: str = "HuggingFaceTB/SmolVLM2-256M-Video-Instruct"
    image_size: int = 512
    patch_size: int = 16
    scale_factor: int = 4
    vision_width: int = 768
    vision_layers: int = 12
    vision_heads: int = 12
    vision_ffn: int = 3072
    text_width: int = 576
    text_layers: int = 30
    text_heads: int = 9
    text_kv_heads: int = 3
    text_ffn: int = 1536
    vocab_size: int = 49280
    image_token_id: int = 49190
    text_length: int = 64

    def __post_init__(self) -> None:
        grid = self.image_size // self.patch_size
        check(
            self.image_size % self.patch_size == 0,
            "SmolVLM2Config.image_size must be a multiple of patch_size",
        )
        check(grid % self.scale_factor == 0, "SmolVLM2Config: patch grid must be divisible by scale_factor")
        check(self.image_token_id < self.vocab_size, "SmolVLM2Config.image_token_id must be < vocab_size")


@dataclass(frozen=True)
class EncoderConfig:
    """The frozen vision-language encoders.

    TVF-DiT: ``dinov3`` + ``siglip2`` (vision and text). Baseline (ii): ``dinov3`` + ``smollm2``.
    Baseline (i): ``smolvlm2`` alone (replaces encoders and adapter).
    """

    weights: Weights = "random"
    dinov3: DinoV3Config | None = field(default_factory=DinoV3Config)
    siglip2: Siglip2Config | None = field(default_factory=Siglip2Config)
    smollm2: SmolLM2Config | None = None
    smolvlm2: SmolVLM2Config | None = None
    # towers built with random weights whatever ``weights`` says, named explicitly (a weights folder
    # that holds some towers only: :meth:`PolicyConfig.with_weights_dir`)
    random_towers: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        check_choice("EncoderConfig.weights", self.weights, _WEIGHTS)
        object.__setattr__(self, "random_towers", tuple(self.random_towers))
        for name in self.random_towers:
            check_choice("EncoderConfig.random_towers entry", name, TOWERS)
            check(
                getattr(self, name) is not None,
                f"EncoderConfig.random_towers names {name!r}, which this config does not build",
            )
        if self.smolvlm2 is not None:
            check(
                self.dinov3 is None and self.siglip2 is None and self.smollm2 is None,
                "EncoderConfig: smolvlm2 replaces the whole VL encoder; set dinov3, siglip2 and smollm2 to None",
            )
            return
        has_vision = self.dinov3 is not None or (self.siglip2 is not None and self.siglip2.use_vision)
        check(has_vision, "EncoderConfig: no vision tower (set dinov3 or siglip2 with use_vision=True)")
        siglip_text = self.siglip2 is not None and self.siglip2.use_text
        check(
            siglip_text != (self.smollm2 is not None),
            "EncoderConfig: exactly one text tower is needed (siglip2 with use_text=True, or smollm2)",
        )
        if self.dinov3 is not None and self.siglip2 is not None and self.siglip2.use_vision:
            p_dino = self.dinov3.image_size // 16
            p_sig = self.siglip2.image_size // self.siglip2.patch_size
            check(
                p_dino == p_sig,
                f"EncoderConfig: DINOv3 gives a {p_dino}x{p_dino} patch grid and SigLIP2 {p_sig}x{p_sig}; "
                "their tokens are concatenated per patch, so the grids must match",
            )

    def tower_weights(self, name: str) -> str:
        """The weights tower ``name`` is built with: ``random`` if in :attr:`random_towers`, else ``weights``."""
        return "random" if name in self.random_towers else self.weights

    @property
    def towers(self) -> tuple[str, ...]:
        """The towers this config builds (of :data:`TOWERS`)."""
        return tuple(n for n in TOWERS if getattr(self, n) is not None)

    @property
    def per_frame_features(self) -> bool:
        """Whether the encoders turn each image into its own tokens (DINOv3 / SigLIP2: an adapter family
        whose features can be cached per frame), rather than images and prompt jointly (SmolVLM2)."""
        return self.smolvlm2 is None

    @property
    def text_length(self) -> int:
        if self.smolvlm2 is not None:
            return self.smolvlm2.text_length
        if self.smollm2 is not None:
            return self.smollm2.text_length
        assert self.siglip2 is not None
        return self.siglip2.text_length


# --------------------------------------------------------------------------------------------
# Trainable parts
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AdapterConfig:
    """Projections + GatedRMS + pre-norm decoder blocks (text queries, image keys/values)."""

    width: int = 512
    heads: int = 8
    ffn: int = 2048
    layers: int = 8
    activation: Activation = "leaky_gelu"
    leaky_slope: float = 0.01
    dropout: float = 0.0
    # add a fixed 2-D sine-cosine embedding of each patch's row and column to the image tokens: for
    # encoders whose tokens carry no usable absolute position (random weights; DINOv3's RoPE)
    patch_position: bool = False

    def __post_init__(self) -> None:
        _check_heads("AdapterConfig", self.width, self.heads)
        check(self.layers >= 0, f"AdapterConfig.layers={self.layers} must be >= 0")
        check_choice("AdapterConfig.activation", self.activation, _ACTIVATIONS)
        check(0.0 <= self.dropout < 1.0, f"AdapterConfig.dropout={self.dropout} must be in [0, 1)")


@dataclass(frozen=True)
class ReadoutConfig:
    """Per camera, ``tokens`` extra condition tokens read out of the current frame by a position-specific
    linear map: each projected patch token reduced to ``rank`` channels, then one Linear over all patches.

    Not in the paper: the random-weight demo's (``tiny-demo``) fix for content-based cross-attention
    over random-weight features, which does not learn where an object lies.
    """

    tokens: int = 4
    rank: int = 32

    def __post_init__(self) -> None:
        check(
            self.tokens >= 1, f"ReadoutConfig.tokens={self.tokens} must be >= 1 (no read-out: readout=None)"
        )
        check(self.rank >= 1, f"ReadoutConfig.rank={self.rank} must be >= 1")


@dataclass(frozen=True)
class ActionExpertConfig:
    """DiT with AdaLN-Zero; blocks ``0, cross_every, 2*cross_every, ...`` also cross-attend."""

    width: int = 512
    heads: int = 8
    ffn: int = 2048
    layers: int = 8
    cross_every: int = 2
    # consecutive actions per expert token: the DiT runs over chunk_size / action_patch tokens, each
    # reading and writing action_patch x action_dim values (1: the paper, a token per action)
    action_patch: int = 1
    time_embed_dim: int = 256
    activation: Activation = "leaky_gelu"
    leaky_slope: float = 0.01
    dropout: float = 0.0

    def __post_init__(self) -> None:
        _check_heads("ActionExpertConfig", self.width, self.heads)
        check(self.layers >= 1, f"ActionExpertConfig.layers={self.layers} must be >= 1")
        check(self.cross_every >= 1, f"ActionExpertConfig.cross_every={self.cross_every} must be >= 1")
        check(self.action_patch >= 1, f"ActionExpertConfig.action_patch={self.action_patch} must be >= 1")
        check(self.time_embed_dim % 2 == 0, "ActionExpertConfig.time_embed_dim must be even")
        check_choice("ActionExpertConfig.activation", self.activation, _ACTIVATIONS)
        check(0.0 <= self.dropout < 1.0, f"ActionExpertConfig.dropout={self.dropout} must be in [0, 1)")

    @property
    def cross_blocks(self) -> tuple[int, ...]:
        return tuple(i for i in range(self.layers) if i % self.cross_every == 0)


@dataclass(frozen=True)
class FlowConfig:
    """Flow matching, pi0 convention (tau=1 noise, tau=0 data)."""

    num_steps: int = 10
    beta_a: float = 1.5
    beta_b: float = 1.0
    time_scale: float = 0.999
    time_offset: float = 0.001

    def __post_init__(self) -> None:
        check(self.num_steps >= 1, f"FlowConfig.num_steps={self.num_steps} must be >= 1")
        check(self.beta_a > 0 and self.beta_b > 0, "FlowConfig: beta_a and beta_b must be positive")
        check(
            self.time_offset >= 0 and self.time_offset + self.time_scale <= 1.0 + 1e-9,
            "FlowConfig: time_offset + time_scale must lie in [0, 1]",
        )


@dataclass(frozen=True)
class PolicyConfig:
    """A whole TVF-DiT policy.

    ``image_size`` is what the cameras deliver (H, W); the encoders resize to their own resolution.
    """

    name: str = "paper"
    cameras: tuple[str, ...] = ("top", "left_wrist", "right_wrist")
    n_frames: int = 3
    frame_stride: int = 1
    image_size: tuple[int, int] = (224, 224)
    action_dim: int = 14
    chunk_size: int = 32
    state_dim: int = 0
    normalization: Literal["soft_minmax", "quantile"] = "soft_minmax"
    norm_margin: float = 0.01
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    adapter: AdapterConfig = field(default_factory=AdapterConfig)
    readout: ReadoutConfig | None = None  # the adapter's optional read-out tokens (not in the paper)
    expert: ActionExpertConfig = field(default_factory=ActionExpertConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)

    def __post_init__(self) -> None:
        check(len(self.cameras) >= 1, "PolicyConfig.cameras is empty")
        check(
            len(set(self.cameras)) == len(self.cameras),
            f"PolicyConfig.cameras has duplicates: {self.cameras}",
        )
        check(self.n_frames >= 1, f"PolicyConfig.n_frames={self.n_frames} must be >= 1")
        check(self.frame_stride >= 1, f"PolicyConfig.frame_stride={self.frame_stride} must be >= 1")
        check(
            len(self.image_size) == 2 and min(self.image_size) > 0, "PolicyConfig.image_size must be (H, W)"
        )
        check(self.action_dim >= 1, f"PolicyConfig.action_dim={self.action_dim} must be >= 1")
        check(self.chunk_size >= 1, f"PolicyConfig.chunk_size={self.chunk_size} must be >= 1")
        check(
            self.chunk_size % self.expert.action_patch == 0,
            f"PolicyConfig.chunk_size={self.chunk_size} is not a multiple of "
            f"expert.action_patch={self.expert.action_patch}; change one of them",
        )
        check(
            self.state_dim >= 0, f"PolicyConfig.state_dim={self.state_dim} must be >= 0 (0 = no state token)"
        )
        check_choice("PolicyConfig.normalization", self.normalization, ("soft_minmax", "quantile"))
        check(0 <= self.norm_margin < 0.5, f"PolicyConfig.norm_margin={self.norm_margin} must be in [0, 0.5)")
        if self.encoder.per_frame_features:  # the adapter's family
            check(
                self.adapter.width == self.expert.width,
                f"adapter.width={self.adapter.width} must equal expert.width={self.expert.width} "
                "(the adapter's tokens are the expert's cross-attention keys/values)",
            )
        else:
            check(
                self.readout is None,
                "PolicyConfig.readout: the read-out tokens read the adapter's image tokens; the SmolVLM2 "
                "baseline has no adapter (set readout=None)",
            )

    @property
    def cond_width(self) -> int:
        """Width D of the condition tokens: the expert's (the adapter's equals it)."""
        return self.expert.width

    def replace(self, **changes: Any) -> PolicyConfig:
        """A copy with some top-level fields changed (``encoder=...``, ``chunk_size=...``)."""
        return dataclasses.replace(self, **changes)

    def with_weights(self, weights: str) -> PolicyConfig:
        return self.replace(encoder=dataclasses.replace(self.encoder, weights=weights))

    def with_weights_dir(self, folder: str) -> PolicyConfig:
        """A copy whose encoders load pretrained weights from the local folder ``folder``: each tower
        from its own subfolder (``folder/dinov3``, ``folder/siglip2``, ...; ``tvfdit pretrain`` writes
        them). A tower with no subfolder there is an error, unless :attr:`EncoderConfig.random_towers`
        names it: nothing falls back to random weights unasked."""
        from pathlib import Path

        root = Path(folder).expanduser()
        check(
            root.is_dir(), f"--weights {folder}: no such folder (give random, pretrained or a weights folder)"
        )
        enc = self.encoder
        changes: dict[str, Any] = {}
        for name in enc.towers:
            if name in enc.random_towers:
                continue
            sub = root / name
            check(
                sub.is_dir(),
                f"--weights {folder}: the folder holds no {name}/ for this preset's {name} tower; pretrain it "
                f"(tvfdit pretrain --preset {self.name}) or keep it random: "
                f'--set encoder.random_towers=["{name}"]',
            )
            changes[name] = dataclasses.replace(getattr(enc, name), hub_id=str(sub.resolve()))
        return self.replace(encoder=dataclasses.replace(enc, weights="pretrained", **changes))

    def with_weights_choice(self, weights: str) -> PolicyConfig:
        """``random`` / ``pretrained`` (:meth:`with_weights`) or a weights folder (:meth:`with_weights_dir`)."""
        return self.with_weights(weights) if weights in _WEIGHTS else self.with_weights_dir(weights)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        return _from_dict(cls, data)

    def with_overrides(self, items: Sequence[str]) -> PolicyConfig:
        """A copy with fields set from ``KEY=VALUE`` strings, nested keys dotted
        (``readout.tokens=4``, ``chunk_size=100``, ``cameras=["top"]``); a value is read as JSON,
        else as a string, and must have the type of the field's current value. An optional group that
        is None gets its defaults when one of its fields is set (``readout.tokens=2``), and is removed
        by ``readout=null``."""
        data = self.to_dict()
        for item in items:
            key, sep, text = item.partition("=")
            if not sep or not key:
                raise ConfigError(f"policy override {item!r}: write KEY=VALUE, e.g. readout.tokens=4")
            parts = key.strip().split(".")
            node, where, tp = data, "PolicyConfig", PolicyConfig
            for i, part in enumerate(parts):
                if not isinstance(node, dict) or part not in node:
                    extra = did_you_mean(part, list(node) if isinstance(node, dict) else [])
                    raise ConfigError(f"policy override {item!r}: {where} has no field {part!r}.{extra}")
                if i < len(parts) - 1:  # descend into a group; the last part is the field to set
                    group = _dataclass_of(typing.get_type_hints(tp)[part])
                    if node[part] is None and group is not None:  # an absent optional group: its defaults
                        node[part] = dataclasses.asdict(group())
                    node, where, tp = node[part], f"{where}.{part}", group
            name = parts[-1]
            try:
                value = json.loads(text)
            except json.JSONDecodeError:
                value = text
            optional = _is_optional(typing.get_type_hints(tp)[name]) if tp is not None else False
            if value is None and optional:
                node[name] = None
            else:
                node[name] = _checked_override(item, node[name], value)
        return PolicyConfig.from_dict(data)


def _dataclass_of(tp: Any) -> type | None:
    """The dataclass in the type ``tp`` (``X`` or ``X | None``), or None."""
    for arg in (tp, *typing.get_args(tp)):
        if dataclasses.is_dataclass(arg):
            return arg
    return None


def _is_optional(tp: Any) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in typing.get_args(tp)


def _checked_override(item: str, old: Any, value: Any) -> Any:
    """``value`` if it fits the type of the field's current value ``old`` (ints pass for floats)."""
    if isinstance(old, dict):
        raise ConfigError(
            f"policy override {item!r}: that is a group of fields; set one of them: {item.partition('=')[0]}.{next(iter(old))}=..."
        )
    if isinstance(old, bool) or isinstance(value, bool):
        ok = isinstance(value, bool) and isinstance(old, bool)
    elif isinstance(old, float):
        ok = isinstance(value, (int, float))
    elif isinstance(old, (list, tuple)):
        ok = isinstance(value, list)
    elif old is None:
        ok = True
    else:
        ok = isinstance(value, type(old))
    if not ok:
        raise ConfigError(
            f"policy override {item!r}: the field takes type {type(old).__name__} (now {old!r}), "
            f"got {type(value).__name__}"
        )
    return float(value) if isinstance(old, float) else value


def _from_dict(cls: type, data: Any) -> Any:
    """Rebuild a (nested) frozen dataclass from ``dataclasses.asdict`` output; unknown keys are errors."""
    if not isinstance(data, dict):
        raise ConfigError(f"expected a mapping for {cls.__name__}, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs = {}
    for key, value in data.items():
        if key not in names:
            raise ConfigError(f"unknown field {key!r} in {cls.__name__}.{did_you_mean(key, names)}")
        kwargs[key] = _convert(hints[key], value)
    return cls(**kwargs)


def _convert(tp: Any, value: Any) -> Any:
    if value is None:
        return None
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(tp):
            if arg is type(None):
                continue
            return _convert(arg, value)
    if dataclasses.is_dataclass(tp):
        return _from_dict(tp, value)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v) for v in value)
        return tuple(_convert(a, v) for a, v in zip(args, value)) if args else tuple(value)
    return value


# --------------------------------------------------------------------------------------------
# Presets
# --------------------------------------------------------------------------------------------


def _paper() -> PolicyConfig:
    return PolicyConfig(name="paper")


def _tiny() -> PolicyConfig:
    """Same classes as ``paper`` at small width/depth and 112 px: for tests and CPU runs."""
    return PolicyConfig(
        name="tiny",
        image_size=(112, 112),
        encoder=EncoderConfig(
            dinov3=DinoV3Config(
                image_size=112, model_kwargs=(("embed_dim", 192), ("depth", 4), ("num_heads", 3))
            ),
            siglip2=Siglip2Config(
                image_size=112,
                vision_width=128,
                vision_layers=2,
                vision_heads=2,
                vision_ffn=256,
                text_width=128,
                text_layers=2,
                text_heads=2,
                text_ffn=256,
                vocab_size=1024,
                text_length=16,
            ),
        ),
        adapter=AdapterConfig(width=128, heads=4, ffn=512, layers=2),
        expert=ActionExpertConfig(width=128, heads=4, ffn=512, layers=4, time_embed_dim=64),
    )


def _tiny_demo() -> PolicyConfig:
    """``tiny`` as ``tvfdit demo`` trains it with random encoder weights, offline on a CPU.

    Each change from ``tiny`` makes up for random-weight features (measured on ``transfer_cube``):
    100-action chunks (ACT's for this task; with 32, 15-18 of 20 evaluation episodes never touched the
    cube), one frame per camera, 4 actions per expert token (25 tokens), fixed 2-D patch positions in
    the adapter (random encoders carry none) and 4 read-out tokens per camera (where the cube is, which
    attention over random features misses).
    """
    cfg = _tiny()
    return cfg.replace(
        name="tiny-demo",
        n_frames=1,
        chunk_size=100,
        adapter=dataclasses.replace(cfg.adapter, patch_position=True),
        readout=ReadoutConfig(tokens=4, rank=32),
        expert=dataclasses.replace(cfg.expert, action_patch=4),
    )


def _smolvlm2() -> PolicyConfig:
    """Baseline (i): SmolVLM2-256M replaces DINOv3, SigLIP2 and the adapter."""
    return PolicyConfig(
        name="smolvlm2",
        encoder=EncoderConfig(dinov3=None, siglip2=None, smolvlm2=SmolVLM2Config()),
    )


def _dinov3_smollm2() -> PolicyConfig:
    """Baseline (ii): SmolLM2-135M replaces SigLIP2; DINOv3 patch tokens alone are keys/values."""
    return PolicyConfig(
        name="dinov3-smollm2",
        encoder=EncoderConfig(siglip2=None, smollm2=SmolLM2Config()),
    )


def _smolvlm2_tiny() -> PolicyConfig:
    """Baseline (i) shrunk as ``tiny`` shrinks ``paper``: the same SmolVLM2 classes (SigLIP vision
    tower, 4x4 pixel-shuffle connector, Llama decoder with grouped-query attention, 64-wide heads) at
    2 + 2 layers and a 192 px tile (12 x 12 patches -> 9 tokens per image); ``tiny``'s expert."""
    tiny = _tiny()
    return PolicyConfig(
        name="smolvlm2-tiny",
        image_size=tiny.image_size,
        encoder=EncoderConfig(
            dinov3=None,
            siglip2=None,
            smolvlm2=SmolVLM2Config(
                image_size=192,
                vision_width=128,
                vision_layers=2,
                vision_heads=2,
                vision_ffn=256,
                text_width=192,
                text_layers=2,
                text_heads=3,
                text_kv_heads=1,
                text_ffn=512,
                vocab_size=1024,
                image_token_id=1000,
                text_length=16,
            ),
        ),
        expert=tiny.expert,
    )


def _dinov3_smollm2_tiny() -> PolicyConfig:
    """Baseline (ii) shrunk as ``tiny`` shrinks ``paper``: ``tiny``'s DINOv3, adapter and expert, and
    SmolLM2's Llama decoder (grouped-query attention, 64-wide heads) at 2 layers for SigLIP2's text."""
    tiny = _tiny()
    return tiny.replace(
        name="dinov3-smollm2-tiny",
        encoder=EncoderConfig(
            dinov3=tiny.encoder.dinov3,
            siglip2=None,
            smollm2=SmolLM2Config(
                width=192, layers=2, heads=3, kv_heads=1, ffn=512, vocab_size=1024, text_length=16
            ),
        ),
    )


PRESETS: dict[str, typing.Callable[[], PolicyConfig]] = {
    "paper": _paper,
    "tiny": _tiny,
    "tiny-demo": _tiny_demo,
    "smolvlm2": _smolvlm2,
    "dinov3-smollm2": _dinov3_smollm2,
    "smolvlm2-tiny": _smolvlm2_tiny,
    "dinov3-smollm2-tiny": _dinov3_smollm2_tiny,
}
# the presets whose encoders are shrunk: no pretrained weights exist for them
SMALL_PRESETS = ("tiny", "tiny-demo", "smolvlm2-tiny", "dinov3-smollm2-tiny")


def get_preset(name: str, weights: str | None = None) -> PolicyConfig:
    """The preset ``name`` (``paper``, ``tiny``, ``tiny-demo``, ``smolvlm2``, ``dinov3-smollm2``,
    ``smolvlm2-tiny``, ``dinov3-smollm2-tiny``)."""
    if name not in PRESETS:
        raise ConfigError(
            f"unknown preset {name!r}; known presets: {list(PRESETS)}.{did_you_mean(name, PRESETS)}"
        )
    cfg = PRESETS[name]()
    return cfg.with_weights(weights) if weights is not None else cfg


def preset_with_weights(name: str, weights: str, overrides: Sequence[str] = ()) -> PolicyConfig:
    """The preset ``name`` with ``overrides`` (:meth:`PolicyConfig.with_overrides`) and encoder
    ``weights``: ``random``, ``pretrained``, or a weights folder (:meth:`PolicyConfig.with_weights_dir`,
    applied after the overrides, so that ``encoder.random_towers`` can name the towers it lacks)."""
    if weights in _WEIGHTS:
        return get_preset(name, weights=weights).with_overrides(overrides)
    return get_preset(name).with_overrides(overrides).with_weights_dir(weights)


def default_weights(preset: str) -> str:
    """The encoder weights a preset is built with when none are named: the shrunk presets
    (:data:`SMALL_PRESETS`) have no pretrained weights, every other preset uses them."""
    return "random" if preset in SMALL_PRESETS else "pretrained"
