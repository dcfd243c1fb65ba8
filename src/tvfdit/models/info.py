"""Parameters per component and weight memory of a preset, beside the paper's Table I (``tvfdit info``)."""

from __future__ import annotations

# The paper's Table I (millions). SigLIP2's 375M is its vision and text towers together.
PAPER_TABLE_I = {"dinov3": 21, "siglip2": 375, "adapter": 33, "action_expert": 45}


def _group(module, rules: list[tuple[str, tuple[str, ...]]]) -> dict[str, int]:
    """Parameters of ``module`` per named group: a parameter joins the first group one of whose
    name fragments occurs in its name."""
    out = {name: 0 for name, _ in rules}
    for pname, p in module.named_parameters():
        for group, fragments in rules:
            if any(f in pname for f in fragments):
                out[group] += p.numel()
                break
        else:
            raise KeyError(f"parameter {pname!r} is in no group of the breakdown; add it to one")
    return out


def part_breakdown(policy) -> dict[str, dict[str, int]]:
    """Where the adapter's and the action expert's parameters are (Table I's rows)."""
    out = {}
    if policy.adapter is not None:
        out["adapter"] = _group(
            policy.adapter,
            [
                ("decoder_blocks", ("blocks.",)),
                ("projections", ("img_proj.", "txt_proj.")),
                ("gated_rms", ("img_norm.", "txt_norm.")),
                ("readout", ("readout",)),
                ("embeddings_and_final_norm", ("camera_emb", "frame_emb", "norm.")),
            ],
        )
    out["action_expert"] = _group(
        policy.expert,
        [
            ("projections", ("action_in.", "pos_emb", "time_mlp.", "final.")),
            ("cross_attention", ("cross_attn.", "cross_norm.")),
            ("blocks_adaln", ("modulation.",)),
            ("blocks_self_attention_ffn", ("blocks.",)),
        ],
    )
    return out


def preset_info(name: str) -> dict:
    """Parameter counts of the preset, built on the meta device (no memory, no download)."""
    import torch

    from tvfdit.config import get_preset
    from tvfdit.models import TVFDiTPolicy

    cfg = get_preset(name, weights="random")
    with torch.device("meta"):
        policy = TVFDiTPolicy(cfg)
    counts = policy.parameter_counts()
    total = counts["total"]["total"]
    info = {
        "preset": name,
        "parameters": counts,
        "breakdown": part_breakdown(policy),
        "weight_memory_bytes": {"fp32": total * 4, "bf16": total * 2},
        "note": "counts are of the architecture; weights are 'pretrained' or 'random' by --weights at build time",
    }
    if name == "paper":
        info["paper_table_i_millions"] = PAPER_TABLE_I
    return info
