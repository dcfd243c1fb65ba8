"""``tvfdit info``: parameters per component and weight memory of a preset, beside the paper's Table I."""

from __future__ import annotations

import argparse
import json

# The paper's Table I (millions). SigLIP2's 375M is its vision and text towers together.
PAPER_TABLE_I = {"dinov3": 21, "siglip2": 375, "adapter": 33, "action_expert": 45}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="parameters per component and weight memory of a preset")
    p.add_argument("--preset", default="paper", help="paper | tiny | smolvlm2 | dinov3-smollm2")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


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


def _paper_rows(info: dict) -> list[tuple[str, float, int]]:
    p = {k: v["total"] / 1e6 for k, v in info["parameters"].items()}
    ours = {
        "dinov3": p["dinov3"],
        "siglip2": p.get("siglip2_vision", 0.0) + p.get("siglip2_text", 0.0),
        "adapter": p["adapter"],
        "action_expert": p["action_expert"],
    }
    return [(k, ours[k], v) for k, v in info["paper_table_i_millions"].items()]


def run(args: argparse.Namespace) -> int:
    info = preset_info(args.preset)
    if args.json:
        print(json.dumps(info))
        return 0
    print(f"preset {info['preset']}")
    print(f"{'component':<16}{'total':>12}{'trainable':>12}{'frozen':>12}")
    for name, c in info["parameters"].items():
        print(
            f"{name:<16}{c['total'] / 1e6:>11.2f}M{c['trainable'] / 1e6:>11.2f}M{c['frozen'] / 1e6:>11.2f}M"
        )
    mem = info["weight_memory_bytes"]
    print(f"weight memory: fp32 {mem['fp32'] / 2**30:.2f} GiB, bf16 {mem['bf16'] / 2**30:.2f} GiB")
    if "paper_table_i_millions" in info:
        print(f"\n{'paper Table I':<16}{'ours':>12}{'paper':>10}")
        for name, ours, paper in _paper_rows(info):
            print(f"{name:<16}{ours:>11.2f}M{paper:>9}M")
    for part, groups in info["breakdown"].items():
        text = ", ".join(f"{g} {n / 1e6:.2f}M" for g, n in groups.items() if n)
        print(f"{part}: {text}")
    if "paper_table_i_millions" in info:
        print("(docs/model.md explains each difference from the paper's figures)")
    return 0
