"""``tvfdit info``: parameters per component and weight memory of a preset."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="parameters per component and weight memory of a preset")
    p.add_argument("--preset", default="paper", help="paper | tiny | smolvlm2 | dinov3-smollm2")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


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
    return {
        "preset": name,
        "parameters": counts,
        "weight_memory_bytes": {"fp32": total * 4, "bf16": total * 2},
        "note": "counts are of the architecture; weights are 'pretrained' or 'random' by --weights at build time",
    }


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
    return 0
